"""`yolo3d detect` over recorded drives and folders, remote (the session's real `yolo3d serve`)
and local (--model, no server): real KITTI frames written as ROS 2 bags (MCAP and SQLite, by
rosbags) and as PCD, PLY and NumPy files (by their libraries), intensity on 0..255, give the
detections of their .bin on every route; --out's MCAP, read back with the mcap library, holds
the clouds and the boxes on the messages' clocks and frames; --rerun's recording opens."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tests.client.test_detect_command import _detect
from tests.clouds import BAG_FRAME_ID, POINTS_TOPIC, kitti_points, on_255, pointcloud2, write_bag
from tests.conftest import REPO
from yolo3d.client import Yolo3DClient

FRAMES = ("000000", "000001", "000002")
STAMP0 = 1_317_000_000_000_000_000
PERIOD = 100_000_000
LOW = "0.05"
BUNDLE = str(REPO / "server" / "bundles" / "default")
# Local and served runs may use different onnxruntime thread counts, which sum in another
# order: boxes agree to float32 noise, far below a centimetre.
ATOL = 1e-4


@pytest.fixture(scope="module")
def bins(kitti_root):
    return [kitti_root / "training" / "velodyne" / f"{f}.bin" for f in FRAMES]


@pytest.fixture(scope="module")
def from_bins(server_url, bins):
    with Yolo3DClient(server_url) as client:
        return [client.detect(b, score_threshold=float(LOW)) for b in bins]


@pytest.fixture(scope="module")
def bags(bins, tmp_path_factory) -> dict[str, object]:
    """The three frames as a drive in each storage: {"mcap": data file, "sqlite3": folder}."""
    msgs = [pointcloud2(on_255(kitti_points(b)), STAMP0 + i * PERIOD) for i, b in enumerate(bins)]
    root = tmp_path_factory.mktemp("bags")
    return {"mcap": write_bag(msgs, root / "drive_mcap", "mcap"),
            "sqlite3": write_bag(msgs, root / "drive_db3", "sqlite3").parent}


def _rows(detections) -> np.ndarray:
    keys = ("score", "x", "y", "z", "l", "w", "h", "yaw")
    return np.array([[d[k] if isinstance(d, dict) else getattr(d, k) for k in keys]
                     for d in detections]).reshape(-1, len(keys))


def _classes(detections) -> list[str]:
    return [d["class"] if isinstance(d, dict) else d.cls for d in detections]


def _same(got, want) -> None:
    assert _classes(got) == _classes(want) != []
    np.testing.assert_allclose(_rows(got), _rows(want), rtol=0, atol=ATOL)


def _jsonl(capsys, *argv) -> list[dict]:
    status, out, err = _detect(capsys, *argv, "--format", "jsonl", "--score-threshold", LOW)
    assert status == 0, err
    return [json.loads(line) for line in out.splitlines()]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("mode", ["remote", "local"])
def test_a_bag_gives_the_detections_of_its_bins(storage, mode, bags, from_bins, server_url,
                                                capsys):
    where = ["--url", server_url] if mode == "remote" else ["--model", BUNDLE]
    lines = _jsonl(capsys, str(bags[storage]), *where)
    assert [(o["topic"], o["index"], o["stamp_ns"], o["log_time_ns"], o["frame_id"])
            for o in lines] == [(POINTS_TOPIC, i, STAMP0 + i * PERIOD,
                                 STAMP0 + i * PERIOD + 1_000_000, BAG_FRAME_ID)
                                for i in range(3)]
    for o, want in zip(lines, from_bins):
        _same(o["detections"], want.detections)
        assert o["points"] == want.points.model_dump()
        assert (o["input"]["format"], o["input"]["reflectance_field"],
                o["input"]["reflectance_scale"]) == ("npy", "intensity", 255.0)
    if mode == "local":
        assert lines[0]["model"]["hash"] == from_bins[0].model.hash


def test_a_folder_of_every_format_gives_the_bins_detections_locally(frame_clouds, from_bins,
                                                                    capsys):
    """The .pcd (3 encodings), .ply (2), .npy and .npz of frame 000001 in one folder, through
    the bundle here: each is read as the server reads it, and detects what the .bin does."""
    folder = next(iter(frame_clouds.values())).parent
    lines = _jsonl(capsys, str(folder), "--model", BUNDLE)
    assert sorted(o["file"] for o in lines) == sorted(str(p) for p in frame_clouds.values())
    assert [o["file"] for o in lines] == sorted(o["file"] for o in lines)  # name order
    for o in lines:
        _same(o["detections"], from_bins[1].detections)


def test_local_and_remote_give_the_same_table(bins, server_url, capsys):
    outputs = []
    for where in (["--url", server_url], ["--model", BUNDLE]):
        status, out, err = _detect(capsys, *map(str, bins), *where, "--score-threshold", "0.3")
        assert status == 0, err
        # Timings and the runtime differ; the rows do not (to the printed digit).
        outputs.append([line for line in out.splitlines() if "received" not in line])
    assert outputs[0] == outputs[1] and len(outputs[0]) > 6


def test_out_writes_an_mcap_foxglove_reads(bags, from_bins, tmp_path, capsys):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out = tmp_path / "drive" / "detections.mcap"
    height = 1.9  # a sensor 17 cm above KITTI's: the boxes come back in its own frame
    status, stdout, err = _detect(capsys, str(bags["mcap"]), "--model", BUNDLE, "--out",
                                  str(out), "--format", "jsonl", "--score-threshold", LOW,
                                  "--sensor-height", str(height))
    assert status == 0, err
    assert f"wrote {out} (3 frames)" in err
    answers = [json.loads(line) for line in stdout.splitlines()]

    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {s.name for s in summary.schemas.values()}
        topics = {c.topic: summary.statistics.channel_message_counts[c.id]
                  for c in summary.channels.values()}
        decoded = [(channel.topic, message.log_time, proto)
                   for _, channel, message, proto in reader.iter_decoded_messages()]
    assert schemas == {"foxglove.PointCloud", "foxglove.SceneUpdate"}
    assert topics == {"/yolo3d/points": 3, "/yolo3d/detections": 3}
    updates = [(t, p) for topic, t, p in decoded if topic == "/yolo3d/detections"]
    clouds = [p for topic, _, p in decoded if topic == "/yolo3d/points"]
    # On the bag's receive times, the header stamps and the frame of the messages.
    assert [t for t, _ in updates] == [STAMP0 + i * PERIOD + 1_000_000 for i in range(3)]
    assert [c.timestamp.ToNanoseconds() for c in clouds] == [STAMP0 + i * PERIOD
                                                            for i in range(3)]
    assert {c.frame_id for c in clouds} == {BAG_FRAME_ID}
    assert [len(c.data) // c.point_stride for c in clouds] == [
        a["points"]["received"] for a in answers]
    for (_, update), answer in zip(updates, answers):
        assert len(update.entities) == len(answer["detections"])
    # One box's pose: the answer's box, moved back down into the sensor's frame.
    box = answers[0]["detections"][0]
    entity = updates[0][1].entities[0]
    cube = entity.cubes[0]
    dz = height - 1.73
    np.testing.assert_allclose([cube.pose.position.x, cube.pose.position.y, cube.pose.position.z],
                               [box["x"], box["y"], box["z"] - dz], atol=1e-9)
    np.testing.assert_allclose([cube.pose.orientation.z, cube.pose.orientation.w],
                               [np.sin(box["yaw"] / 2) * np.sign(np.cos(box["yaw"] / 2)),
                                abs(np.cos(box["yaw"] / 2))], atol=1e-9)
    np.testing.assert_allclose([cube.size.x, cube.size.y, cube.size.z],
                               [box["l"], box["w"], box["h"]], atol=1e-9)
    assert entity.frame_id == BAG_FRAME_ID and entity.texts[0].text.startswith(box["class"])

    # An existing file is kept unless --overwrite.
    status, _, err = _detect(capsys, str(bags["mcap"]), "--model", BUNDLE, "--out", str(out))
    assert status == 2 and "already exists" in err and len(err.strip().splitlines()) == 1
    status, _, err = _detect(capsys, str(bags["mcap"]), "--model", BUNDLE, "--out", str(out),
                             "--overwrite", "--classes", "Car")
    assert status == 0, err


def test_rerun_writes_a_recording_of_the_drive(bags, tmp_path, capsys):
    import rerun as rr

    out = tmp_path / "drive.rrd"
    status, _, err = _detect(capsys, str(bags["sqlite3"]), "--model", BUNDLE, "--rerun",
                             str(out), "--format", "jsonl")
    assert status == 0, err
    recordings = rr.chunk.RrdReader(out).recordings()
    assert len(recordings) == 1


def test_recording_mistakes_are_one_line_and_status_2(bags, server_url, tmp_path, capsys):
    two = tmp_path / "two"
    write_bag([pointcloud2(np.zeros((4, 4), np.float32), STAMP0)], two, "mcap",
              topic="/front", other_topics={"/rear": "sensor_msgs/msg/PointCloud2"})
    cases = [
        ([str(two), "--model", BUNDLE], "name one with --topic"),
        ([str(two), "--model", BUNDLE, "--topic", "/top"], "no topic /top"),
        ([str(bags["mcap"]), "--model", str(tmp_path / "nobundle")], "nobundle"),
        ([str(bags["mcap"]), "--model", BUNDLE, "--url", server_url], "not both"),
        ([str(bags["mcap"]), "--model", BUNDLE, "--calib", str(tmp_path)], "give a calib file"),
        ([str(bags["mcap"]), "--model", BUNDLE, "--point-dims", "5"], "point_dims"),
        ([str(bags["mcap"]), "--model", BUNDLE, "--score-threshold", "2"], "score_threshold"),
    ]
    for argv, needle in cases:
        status, out, err = _detect(capsys, *argv)
        assert status == 2, (argv, err)
        assert err.startswith("yolo3d detect: error: ") and needle in err, (argv, err)
        assert len(err.strip().splitlines()) == 1 and out == ""
