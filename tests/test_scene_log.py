"""yolo3d.scene_log: the Foxglove (MCAP) and Rerun (.rrd) writers, read back with the real
readers (mcap + mcap-protobuf-support, rerun's own RrdReader)."""
from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from collections import defaultdict

import numpy as np
import pytest

from tests.conftest import REPO
from yolo3d.drawing import CLASS_COLOURS, OTHER_COLOUR
from yolo3d.scene_log import (
    BOX_ALPHA,
    McapSceneWriter,
    RerunSceneWriter,
    SceneBoxes,
    boxes_from_yaw,
)

FRAME_ID = "velodyne"
BASE_NS = 1_700_000_000_123_456_789  # nanoseconds that a float of seconds would lose


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Quaternion (4,) x, y, z, w applied to vector (3,) -> (3,)."""
    u, w = np.asarray(q[:3], dtype=np.float64), float(q[3])
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def hex_rgb(colour: str) -> tuple[float, float, float]:
    return tuple(int(colour[i:i + 2], 16) / 255.0 for i in (1, 3, 5))


def make_frames() -> list[dict]:
    """Three frames with different stamps: 2 boxes, then 0, then 1."""
    rng = np.random.default_rng(7)
    frames = []
    box_sets = [
        boxes_from_yaw(np.array([[10.0, -2.0, -0.8, 4.0, 1.7, 1.5, 0.0],
                                 [5.0, 3.0, -0.9, 0.8, 0.6, 1.8, math.pi / 2]]),
                       ["Car", "Pedestrian"], np.array([0.87, 0.554])),
        boxes_from_yaw(np.zeros((0, 7)), [], np.zeros(0)),
        boxes_from_yaw(np.array([[-7.5, 1.25, -1.0, 1.8, 0.6, 1.7, -math.pi / 3]]),
                       ["Cyclist"], np.array([0.66])),
    ]
    for k, boxes in enumerate(box_sets):
        n = 50 + 10 * k
        points = np.concatenate([rng.uniform(-40, 40, (n, 3)), rng.uniform(0, 1, (n, 1))],
                                axis=1).astype(np.float32)
        frames.append(dict(log_time_ns=5_000_000_000 + 1000 * k, stamp_ns=BASE_NS + 100_000_000 * k,
                           frame_id=FRAME_ID, points=points, boxes=boxes))
    return frames


def read_mcap(path):
    """-> (summary, [(schema name, topic, log_time, publish_time, decoded proto)] in file order)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        messages = [(schema.name, channel.topic, message.log_time, message.publish_time, decoded)
                    for schema, channel, message, decoded in reader.iter_decoded_messages()]
    return summary, messages


def by_topic(messages) -> dict[str, list]:
    out = defaultdict(list)
    for schema, topic, log_time, publish_time, decoded in messages:
        out[topic].append((schema, log_time, publish_time, decoded))
    return out


def stamp_of(ts) -> int:
    return ts.seconds * 1_000_000_000 + ts.nanos


# --- boxes_from_yaw / SceneBoxes ------------------------------------------------------------


def test_boxes_from_yaw_turns_plus_x_to_the_heading():
    yaws = np.array([0.0, math.pi / 2, -math.pi / 3, math.pi, 2.5])
    raw = np.column_stack([np.arange(5.0), -np.arange(5.0), np.full(5, -1.0),
                           np.full(5, 4.0), np.full(5, 1.7), np.full(5, 1.5), yaws])
    boxes = boxes_from_yaw(raw, ["Car"] * 5, np.linspace(0.1, 0.9, 5))
    assert boxes.quaternions.shape == (5, 4) and boxes.quaternions.dtype == np.float64
    np.testing.assert_allclose(boxes.quaternions[1], [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    np.testing.assert_allclose(np.linalg.norm(boxes.quaternions, axis=1), 1.0)
    for q, yaw in zip(boxes.quaternions, yaws):
        np.testing.assert_allclose(rotate(q, np.array([1.0, 0, 0])), [math.cos(yaw), math.sin(yaw), 0],
                                   atol=1e-12)
        # z stays up: only a turn about z.
        np.testing.assert_allclose(rotate(q, np.array([0, 0, 1.0])), [0, 0, 1], atol=1e-12)
    np.testing.assert_array_equal(boxes.centres, raw[:, :3])
    np.testing.assert_array_equal(boxes.sizes, raw[:, 3:6])
    assert len(boxes) == 5 and boxes.names == ["Car"] * 5
    # Stored copies are read-only: a frozen dataclass whose arrays could change would not be.
    with pytest.raises(ValueError):
        boxes.centres[0, 0] = 99.0
    empty = boxes_from_yaw(np.empty(0), [], [])
    assert len(empty) == 0 and empty.centres.shape == (0, 3) and empty.quaternions.shape == (0, 4)


@pytest.mark.parametrize("bad", [
    dict(names=["Car"]),                              # 2 boxes, 1 name
    dict(scores=np.array([0.5])),                     # 2 boxes, 1 score
    dict(sizes=np.ones((3, 3))),                      # 3 sizes
    dict(quaternions=np.ones((2, 3))),                # not x, y, z, w
    dict(centres=np.ones((2, 2))),                    # not x, y, z
    dict(centres=np.array([[0, 0, np.nan], [0, 0, 0]])),
    dict(names="CarCar"),                             # a string, not a list of names
])
def test_scene_boxes_refuses_mismatched_fields(bad):
    good = dict(centres=np.zeros((2, 3)), sizes=np.ones((2, 3)),
                quaternions=np.tile([0, 0, 0, 1.0], (2, 1)), names=["Car", "Van"],
                scores=np.array([0.5, 0.6]))
    SceneBoxes(**good)
    with pytest.raises(ValueError):
        SceneBoxes(**{**good, **bad})


def test_boxes_from_yaw_refuses_wrong_shapes():
    with pytest.raises(ValueError, match=r"\(M, 7\)"):
        boxes_from_yaw(np.zeros((2, 6)), ["Car", "Car"], [0.5, 0.5])
    with pytest.raises(ValueError):
        boxes_from_yaw(np.zeros((2, 7)), ["Car"], [0.5, 0.5])


# --- MCAP -----------------------------------------------------------------------------------


def test_mcap_round_trip(tmp_path):
    frames = make_frames()
    path = tmp_path / "not" / "yet" / "drive.mcap"  # parents are created
    with McapSceneWriter(path) as writer:
        for f in frames:
            writer.write(**f)

    summary, messages = read_mcap(path)
    assert sorted(s.name for s in summary.schemas.values()) == ["foxglove.PointCloud", "foxglove.SceneUpdate"]
    assert all(s.encoding == "protobuf" for s in summary.schemas.values())
    topics = {c.id: c.topic for c in summary.channels.values()}
    assert sorted(topics.values()) == ["/yolo3d/detections", "/yolo3d/points"]
    counts = {topics[cid]: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert counts == {"/yolo3d/points": 3, "/yolo3d/detections": 3}
    schema_of = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert schema_of == {"/yolo3d/points": "foxglove.PointCloud", "/yolo3d/detections": "foxglove.SceneUpdate"}

    topic = by_topic(messages)
    want_log_times = [f["log_time_ns"] for f in frames]
    assert [m[1] for m in topic["/yolo3d/points"]] == want_log_times
    assert [m[1] for m in topic["/yolo3d/detections"]] == want_log_times

    # Each SceneUpdate clears everything earlier, then holds exactly that frame's boxes.
    updates = [m[3] for m in topic["/yolo3d/detections"]]
    assert [len(u.entities) for u in updates] == [2, 0, 1]
    for u, f in zip(updates, frames):
        assert len(u.deletions) == 1
        deletion = u.deletions[0]
        type_name = deletion.DESCRIPTOR.fields_by_name["type"].enum_type.values_by_number[deletion.type].name
        assert type_name == "ALL"
        assert stamp_of(deletion.timestamp) == f["stamp_ns"]

    first = updates[0]
    assert len({e.id for e in first.entities}) == 2
    ped = first.entities[1]  # yaw pi/2
    assert ped.frame_id == FRAME_ID
    assert stamp_of(ped.timestamp) == frames[0]["stamp_ns"]
    (cube,) = ped.cubes
    p, q = cube.pose.position, cube.pose.orientation
    assert (p.x, p.y, p.z) == (5.0, 3.0, -0.9)
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)],
                               atol=1e-12)
    assert (cube.size.x, cube.size.y, cube.size.z) == (0.8, 0.6, 1.8)
    np.testing.assert_allclose([cube.color.r, cube.color.g, cube.color.b], hex_rgb(CLASS_COLOURS["Pedestrian"]))
    assert cube.color.a == pytest.approx(BOX_ALPHA)
    (text,) = ped.texts
    assert text.text == "Pedestrian 0.55" and text.billboard
    assert text.pose.position.z > p.z + 1.8 / 2  # above the box's top face
    assert (text.pose.position.x, text.pose.position.y) == (5.0, 3.0)
    assert {kv.key: kv.value for kv in ped.metadata} == {"class": "Pedestrian", "score": "0.554"}
    assert first.entities[0].texts[0].text == "Car 0.87"

    (cyclist,) = updates[2].entities
    q = cyclist.cubes[0].pose.orientation
    heading = rotate(np.array([q.x, q.y, q.z, q.w]), np.array([1.0, 0, 0]))
    np.testing.assert_allclose(heading, [math.cos(-math.pi / 3), math.sin(-math.pi / 3), 0], atol=1e-12)
    assert stamp_of(cyclist.timestamp) == frames[2]["stamp_ns"]

    for (_, _, _, cloud), f in zip(topic["/yolo3d/points"], frames):
        assert cloud.frame_id == FRAME_ID and stamp_of(cloud.timestamp) == f["stamp_ns"]
        assert cloud.point_stride == 16
        fields = [(fd.name, fd.offset, fd.DESCRIPTOR.fields_by_name["type"].enum_type
                   .values_by_number[fd.type].name) for fd in cloud.fields]
        assert fields == [("x", 0, "FLOAT32"), ("y", 4, "FLOAT32"), ("z", 8, "FLOAT32"),
                          ("intensity", 12, "FLOAT32")]
        assert len(cloud.data) // cloud.point_stride == len(f["points"])
        k = 17
        assert cloud.data[16 * k:16 * k + 12] == f["points"][k, :3].tobytes()
        np.testing.assert_array_equal(np.frombuffer(cloud.data, np.float32).reshape(-1, 4), f["points"])


def test_mcap_unknown_class_gets_the_other_colour(tmp_path):
    path = tmp_path / "van.mcap"
    with McapSceneWriter(path, points_topic="/p", boxes_topic="/b") as writer:
        writer.write(1, 2, "lidar", np.zeros((1, 4), np.float32),
                     boxes_from_yaw(np.array([[0, 0, 0, 4, 2, 2, 0.0]]), ["Van"], [0.3]))
    _, messages = read_mcap(path)
    topic = by_topic(messages)
    assert sorted(topic) == ["/b", "/p"]
    (entity,) = topic["/b"][0][3].entities
    c = entity.cubes[0].color
    np.testing.assert_allclose([c.r, c.g, c.b], hex_rgb(OTHER_COLOUR))


def test_two_mcap_writers_at_once_write_independent_files(tmp_path):
    frames = make_frames()
    a_path, b_path = tmp_path / "a.mcap", tmp_path / "b.mcap"
    a = McapSceneWriter(a_path)
    b = McapSceneWriter(b_path)
    try:
        # Interleaved, with the same topics: a shared (global) context would mix them.
        a.write(**frames[0])
        b.write(**{**frames[1], "log_time_ns": 42, "frame_id": "b_frame"})
        a.write(**frames[2])
    finally:
        a.close()
        b.close()
    _, a_msgs = read_mcap(a_path)
    _, b_msgs = read_mcap(b_path)
    a_topic, b_topic = by_topic(a_msgs), by_topic(b_msgs)
    assert [m[1] for m in a_topic["/yolo3d/points"]] == [frames[0]["log_time_ns"], frames[2]["log_time_ns"]]
    assert [m[1] for m in a_topic["/yolo3d/detections"]] == [frames[0]["log_time_ns"], frames[2]["log_time_ns"]]
    assert [m[1] for m in b_topic["/yolo3d/points"]] == [42]
    assert [m[1] for m in b_topic["/yolo3d/detections"]] == [42]
    assert {m[3].frame_id for m in a_topic["/yolo3d/points"]} == {FRAME_ID}
    assert b_topic["/yolo3d/points"][0][3].frame_id == "b_frame"
    assert len(b_topic["/yolo3d/points"][0][3].data) == 16 * len(frames[1]["points"])


def test_mcap_refusals(tmp_path):
    path = tmp_path / "taken.mcap"
    path.write_bytes(b"keep me")
    with pytest.raises(FileExistsError, match="already exists.*overwrite=True"):
        McapSceneWriter(path)
    assert path.read_bytes() == b"keep me"

    with McapSceneWriter(path, overwrite=True) as writer:
        f = make_frames()[0]
        writer.write(**f)
        with pytest.raises(ValueError, match=r"\(N, 4\)"):
            writer.write(**{**f, "points": f["points"][:, :3]})
        with pytest.raises(ValueError, match="frame_id"):
            writer.write(**{**f, "frame_id": ""})
        with pytest.raises(ValueError, match="stamp_ns"):
            writer.write(**{**f, "stamp_ns": -1})
        with pytest.raises(ValueError, match="stamp_ns"):
            writer.write(**{**f, "stamp_ns": 2**32 * 10**9})  # past a Timestamp's u32 seconds
        with pytest.raises(ValueError, match="SceneBoxes"):
            writer.write(**{**f, "boxes": np.zeros((1, 7))})
    with pytest.raises(ValueError, match="closed"):
        writer.write(**f)
    writer.close()  # twice is fine
    summary, messages = read_mcap(path)
    assert len(messages) == 2  # only the one good frame, nothing from the refused writes
    with pytest.raises(ValueError, match="differ"):
        McapSceneWriter(tmp_path / "same.mcap", points_topic="/x", boxes_topic="/x")


# --- Rerun ----------------------------------------------------------------------------------


def read_rrd(path):
    """-> (recordings, {entity path: {frame: {column: value}}}) from rerun's own reader."""
    import pyarrow as pa
    import rerun as rr

    reader = rr.chunk.RrdReader(path)
    recordings = reader.recordings()
    reader.store()  # needs the footer/manifest: fails on a file that was not finished
    rows: dict[str, dict] = defaultdict(dict)
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        columns = {}
        for name in batch.schema.names:
            col = batch.column(name)
            if pa.types.is_timestamp(col.type):
                col = col.cast(pa.int64())
            columns[name] = col.to_pylist()
        if chunk.is_static:
            rows[chunk.entity_path]["static"] = {k: v[0] for k, v in columns.items()}
            continue
        for r, frame in enumerate(columns["frame"]):
            rows[chunk.entity_path][frame] = {k: v[r] for k, v in columns.items()}
    return recordings, rows


def test_rerun_round_trip(tmp_path):
    frames = make_frames()
    frames = [frames[0], frames[2]]  # 2 boxes, then 1
    path = tmp_path / "new" / "drive.rrd"
    with RerunSceneWriter(path) as writer:
        for f in frames:
            writer.write(**f)

    recordings, rows = read_rrd(path)
    assert [r.application_id for r in recordings] == ["yolo3d"]
    assert {"/world/velodyne/points", "/world/velodyne/detections"} <= set(rows)
    assert rows["/world"]["static"]["ViewCoordinates:xyz"] is not None  # z-up

    boxes = rows["/world/velodyne/detections"]
    points = rows["/world/velodyne/points"]
    assert sorted(boxes) == [0, 1] and sorted(points) == [0, 1]
    for k, f in enumerate(frames):
        for row in (boxes[k], points[k]):
            assert row["stamp"] == f["stamp_ns"]  # nanoseconds intact
            assert row["log_time"] == f["log_time_ns"]
        b = f["boxes"]
        assert len(boxes[k]["Boxes3D:centers"]) == len(b)
        np.testing.assert_allclose(boxes[k]["Boxes3D:centers"], b.centres, rtol=1e-6)
        np.testing.assert_allclose(boxes[k]["Boxes3D:half_sizes"], b.sizes / 2, rtol=1e-6)
        np.testing.assert_allclose(boxes[k]["Boxes3D:quaternions"], b.quaternions, atol=1e-6)
        np.testing.assert_allclose(points[k]["Points3D:positions"], f["points"][:, :3])
        assert len(points[k]["Points3D:colors"]) == len(f["points"])
    assert boxes[0]["Boxes3D:labels"] == ["Car 0.87", "Pedestrian 0.55"]
    assert boxes[1]["Boxes3D:labels"] == ["Cyclist 0.66"]
    # Packed 0xRRGGBBAA: the Car's colour with alpha 0.4.
    r, g, bl = (round(c * 255) for c in hex_rgb(CLASS_COLOURS["Car"]))
    assert boxes[0]["Boxes3D:colors"][0] == (r << 24) | (g << 16) | (bl << 8) | round(BOX_ALPHA * 255)


def test_rerun_empty_frame_clears_the_boxes_and_refusals(tmp_path):
    frames = make_frames()
    path = tmp_path / "two.rrd"
    with RerunSceneWriter(path, points_entity="lidar/{frame_id}/cloud", boxes_entity="lidar/boxes") as w:
        w.write(**frames[0])
        w.write(**{**frames[1], "frame_id": "/velodyne"})  # 0 boxes; ROS-style leading slash
    _, rows = read_rrd(path)
    assert sorted(rows["/lidar/boxes"]) == [0, 1]
    assert rows["/lidar/boxes"][1]["Boxes3D:centers"] == []  # logged, so the viewer drops frame 0's
    assert sorted(rows["/lidar/velodyne/cloud"]) == [0, 1]

    with pytest.raises(FileExistsError, match="already exists.*overwrite=True"):
        RerunSceneWriter(path)
    with RerunSceneWriter(path, overwrite=True) as w:
        with pytest.raises(ValueError, match="SceneBoxes"):
            w.write(1, 2, "x", np.zeros((1, 4), np.float32), None)
        w.write(1, 2, "x", np.zeros((3, 4), np.float32), frames[2]["boxes"])
    with pytest.raises(ValueError, match="closed"):
        w.write(1, 2, "x", np.zeros((3, 4), np.float32), frames[2]["boxes"])
    _, rows = read_rrd(path)
    assert list(rows["/world/x/detections"]) == [0]
    assert "/lidar/boxes" not in rows  # overwritten, not appended to


# --- imports --------------------------------------------------------------------------------


def test_module_needs_numpy_only_and_names_the_missing_package():
    code = textwrap.dedent(
        """
        import importlib.abc, sys

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("foxglove", "rerun", "mcap", "pyarrow"):
                    raise ImportError(f"{name} is blocked in this test")
                return None

        sys.meta_path.insert(0, Block())
        import numpy as np
        import yolo3d.scene_log as sl
        boxes = sl.boxes_from_yaw(np.zeros((1, 7)), ["Car"], [0.5])
        for cls, package in ((sl.McapSceneWriter, "foxglove-sdk"), (sl.RerunSceneWriter, "rerun-sdk")):
            try:
                cls("never-written.log")
            except ImportError as exc:
                assert f"pip install {package}" in str(exc), exc
            else:
                raise AssertionError(f"{cls.__name__} did not refuse")
        assert not any(m.split(".")[0] in ("foxglove", "rerun") for m in sys.modules)
        print("ok")
        """
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
    assert not (REPO / "never-written.log").exists()
