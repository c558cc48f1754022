"""yolo3d.recording: frames from ROS 2 bags (MCAP and SQLite, written by rosbags from real
KITTI frames with the intensity on 0..255), from folders and from files, and the recordings it
refuses, each with one sentence."""
from __future__ import annotations

import numpy as np
import pytest

from tests.clouds import BAG_FRAME_ID, POINTS_TOPIC, kitti_points, on_255, pointcloud2, write_bag
from yolo3d import pointcloud, recording
from yolo3d.recording import RecordingError

FRAMES = ("000000", "000001", "000002")
STAMP0 = 1_317_000_000_123_456_789  # a real-looking clock: 2011, nanoseconds kept


@pytest.fixture(scope="module")
def real(kitti_root) -> dict[str, np.ndarray]:
    return {f: kitti_points(kitti_root / "training" / "velodyne" / f"{f}.bin") for f in FRAMES}


@pytest.fixture(scope="module", params=["mcap", "sqlite3"])
def bag(request, real, tmp_path_factory):
    """The three real frames as a bag of either storage, 0.1 s apart -> (bag folder, data file)."""
    folder = tmp_path_factory.mktemp(request.param) / "drive"
    msgs = [pointcloud2(on_255(real[f]), STAMP0 + i * 100_000_000) for i, f in enumerate(FRAMES)]
    data = write_bag(msgs, folder, request.param,
                     log_times=[STAMP0 + i * 100_000_000 + 7_000 for i in range(3)])
    return folder, data


def test_a_bag_gives_its_messages_in_order_with_their_clock(bag, real):
    folder, data = bag
    for path in (folder, data):  # the bag's folder, or its .mcap / .db3 file alone
        assert recording.is_bag(path)
        with recording.open_source([path]) as source:
            assert (source.kind, source.total) == ("bag", 3)
            frames = list(source)
        assert [f.name for f in frames] == ["000000", "000001", "000002"]
        assert [f.stamp_ns for f in frames] == [STAMP0 + i * 100_000_000 for i in range(3)]
        assert [f.log_time_ns for f in frames] == [STAMP0 + i * 100_000_000 + 7_000
                                                   for i in range(3)]
        assert {(f.topic, f.frame_id, f.format, f.path) for f in frames} == {
            (POINTS_TOPIC, BAG_FRAME_ID, pointcloud.NPY, None)}
        for f, name in zip(frames, FRAMES):
            points, info = pointcloud.read_cloud(f.data, f.format)
            # x, y, z by name, the 0..255 intensity found and scaled back: the .bin exactly.
            np.testing.assert_array_equal(points, real[name])
            assert (info.fields, info.reflectance_field) == (("x", "y", "z"), "intensity")
            assert (info.reflectance_scale, info.reflectance_scale_auto) == (255.0, True)


def test_pointcloud2_rows_padding_and_wide_fields(real):
    pts = real["000001"][:600]
    msg = pointcloud2(pts, 5, height=3, row_padding=12, extra_field=True)
    cloud = recording.pointcloud2_array(msg)
    assert cloud.shape == (600,) and cloud.dtype.names == ("x", "y", "z", "intensity")
    for i, name in enumerate(cloud.dtype.names):
        np.testing.assert_array_equal(cloud[name], pts[:, i])
    # A big-endian cloud reads the same numbers.
    big = pointcloud2(pts, 5)
    big.is_bigendian = True
    big.data = pts.astype(">f4").view(np.uint8).reshape(-1).copy()
    np.testing.assert_array_equal(recording.pointcloud2_array(big)["z"], pts[:, 2])


def test_pointcloud2_that_does_not_add_up_is_refused(real):
    msg = pointcloud2(real["000001"][:10], 5)
    msg.data = msg.data[:-1]
    with pytest.raises(RecordingError, match="need 160 bytes, it holds 159"):
        recording.pointcloud2_array(msg, "m")
    msg = pointcloud2(real["000001"][:10], 5)
    msg.fields[3].datatype = 9
    with pytest.raises(RecordingError, match="datatype 9"):
        recording.pointcloud2_array(msg)
    msg = pointcloud2(real["000001"][:10], 5)
    msg.fields[3].offset = 14
    with pytest.raises(RecordingError, match="runs past"):
        recording.pointcloud2_array(msg)


def test_an_organised_cloud_keeps_its_valid_points(real, tmp_path):
    pts = real["000002"][:1000].copy()
    pts[::7, :3] = np.nan  # the returns an organised driver leaves as NaN
    data = write_bag([pointcloud2(on_255(pts), STAMP0, height=10)], tmp_path / "org", "mcap")
    with recording.open_source([data]) as source:
        frame = next(iter(source))
    points, info = pointcloud.read_cloud(frame.data, frame.format)
    valid = np.isfinite(pts).all(axis=1)
    assert info.points_dropped == int((~valid).sum()) == 143
    np.testing.assert_array_equal(points, pts[valid])


def test_the_topic_is_chosen_or_must_be_named(real, tmp_path):
    msgs = [pointcloud2(on_255(real["000000"][:50]), STAMP0)]
    two = tmp_path / "two"
    write_bag(msgs, two, "mcap", topic="/lidar/front",
              other_topics={"/lidar/rear": "sensor_msgs/msg/PointCloud2",
                            "/chatter": "std_msgs/msg/String"})
    with pytest.raises(RecordingError, match="2 sensor_msgs/msg/PointCloud2 topics: "
                                             "/lidar/front, /lidar/rear; name one with --topic"):
        recording.open_source([two])
    with recording.open_source([two], topic="/lidar/front") as source:
        assert source.total == 1 and next(iter(source)).topic == "/lidar/front"
    with pytest.raises(RecordingError, match="no topic /lidar/top; its .* topics: /lidar/front, "
                                             "/lidar/rear"):
        recording.open_source([two], topic="/lidar/top")
    with pytest.raises(RecordingError, match="carries std_msgs/msg/String"):
        recording.open_source([two], topic="/chatter")
    assert recording.bag_topics(two) == {
        "/lidar/front": ("sensor_msgs/msg/PointCloud2", 1),
        "/lidar/rear": ("sensor_msgs/msg/PointCloud2", 0),
        "/chatter": ("std_msgs/msg/String", 0)}
    with pytest.raises(RecordingError, match="no sensor_msgs/msg/PointCloud2 topics; "
                                             "nothing to detect in"):
        recording.open_source([_strings_only(tmp_path / "strings")])


def _strings_only(path):
    """A bag with one std_msgs/String topic and no point clouds."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        w.add_connection("/chatter", "std_msgs/msg/String",
                         typestore=get_typestore(Stores.ROS2_HUMBLE))
    return path


def test_a_folder_of_files_is_taken_in_name_order_at_10_hz(real, tmp_path):
    from tests.clouds import write_cloud

    folder = tmp_path / "scans"
    folder.mkdir()
    real["000002"].tofile(folder / "b.bin")
    write_cloud(on_255(real["000000"]), folder / "a.pcd", "pcd-binary")
    np.save(folder / "c.npy", real["000001"])
    (folder / "notes.txt").write_text("not a cloud")
    with recording.open_source([folder]) as source:
        assert (source.kind, source.total) == ("files", 3)
        frames = list(source)
    assert [(f.name, f.format, f.stamp_ns, f.frame_id, f.topic) for f in frames] == [
        ("a", "pcd", 0, "lidar", None), ("b", "bin", 100_000_000, "lidar", None),
        ("c", "npy", 200_000_000, "lidar", None)]
    assert frames[1].data == (folder / "b.bin").read_bytes() and frames[1].path == folder / "b.bin"
    # --input-format reads every file as it says, whatever the suffix.
    odd = tmp_path / "scan.dat"
    real["000000"].tofile(odd)
    with recording.open_source([odd], input_format="bin") as source:
        assert next(iter(source)).format == "bin"


def test_what_cannot_be_read_is_one_sentence(bag, tmp_path):
    folder, data = bag
    (tmp_path / "empty").mkdir()
    cases = [
        (([tmp_path / "missing.bin"],), {}, "no such file: "),
        (([tmp_path / "empty"],), {}, "holds no point cloud files"),
        (([folder, tmp_path / "x.bin"],), {}, "is a recording: give it alone"),
        (([folder],), {"input_format": "pcd"}, "--input-format is for point cloud files"),
        (([tmp_path / "empty"],), {"topic": "/points"}, "--topic is for a ROS 2 recording"),
    ]
    for args, kwargs, needle in cases:
        with pytest.raises(RecordingError, match=needle):
            recording.open_source(*args, **kwargs)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(data.read_bytes()[:2000] if data.suffix == ".mcap" else b"\x89MCAP0\r\n")
    with pytest.raises(RecordingError, match="cannot be read as a ROS 2 bag"):
        with recording.open_source([broken]) as source:
            list(source)


def test_leaving_early_closes_the_recording(bag):
    folder, _ = bag
    source = recording.open_source([folder])
    next(iter(source))
    source.close()
    source.close()  # twice is harmless: the frames' end and the caller may both close
    with recording.open_source([folder]) as again:  # and the bag opens again
        assert len(list(again)) == 3
