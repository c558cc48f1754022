"""client/local.py: the bundle in this process answers as the session's real `yolo3d serve`
does (detections, counts, camera boxes with a calib, how the file was read), and refuses what
the server refuses, with the server's status and sentence."""
from __future__ import annotations

import numpy as np
import pytest

from tests.clouds import kitti_points, on_255, write_pcd, xyzi
from yolo3d.client import Yolo3DClient, Yolo3DHTTPError
from yolo3d.client.local import LocalDetector, LocalRequestError

ATOL = 1e-4  # another thread count sums in another order: float32 noise, not centimetres


@pytest.fixture(scope="module")
def local():
    return LocalDetector(provider="cpu")


@pytest.fixture(scope="module")
def remote(server_url):
    with Yolo3DClient(server_url) as client:
        yield client


def _same(got, want) -> None:
    keys = ("score", "x", "y", "z", "l", "w", "h", "yaw")
    assert [d.cls for d in got.detections] == [d.cls for d in want.detections] != []
    np.testing.assert_allclose([[getattr(d, k) for k in keys] for d in got.detections],
                               [[getattr(d, k) for k in keys] for d in want.detections],
                               rtol=0, atol=ATOL)
    assert got.points == want.points and got.voxels == want.voxels
    assert got.input == want.input and got.model.hash == want.model.hash


def test_the_answer_is_the_servers(local, remote, kitti_root, tmp_path):
    velodyne = kitti_root / "training" / "velodyne" / "000002.bin"
    calib = kitti_root / "training" / "calib" / "000002.txt"
    options = dict(score_threshold=0.1, corners=True, calib=calib, sensor_height=1.8)
    got, want = local.detect(velodyne, **options), remote.detect(velodyne, **options)
    _same(got, want)
    assert [d.camera.kitti_line.split()[0] for d in got.detections] == [
        d.camera.kitti_line.split()[0] for d in want.detections]
    assert got.input.transform == want.input.transform and got.input.sensor_height == 1.8
    assert got.timings_ms.total > 0 and got.model.runtime == "CPUExecutionProvider fp32"
    # A PCD with 0..255 intensity, as bytes: read as the server reads it.
    pcd = write_pcd(xyzi(on_255(kitti_points(velodyne))), tmp_path / "s.pcd", "binary")
    _same(local.detect(pcd.read_bytes(), input_format="pcd", score_threshold=0.1),
          remote.detect(pcd, score_threshold=0.1))
    info = local.model_info()
    assert {k: info[k] for k in ("name", "hash", "runtime", "classes")} == {
        k: remote.model_info()[k] for k in ("name", "hash", "runtime", "classes")}


def test_refusals_carry_the_servers_status_and_sentence(local, remote, kitti_root):
    velodyne = kitti_root / "training" / "velodyne" / "000000.bin"
    truncated = velodyne.read_bytes()[:-3]
    cases = [
        ((truncated,), {}),
        ((velodyne,), {"classes": "Truck"}),
        ((velodyne,), {"nms_iou": 0.0}),
        ((b"\x93NUMPY" + b"\0" * 10,), {}),
        ((velodyne,), {"sensor_height": 1.9, "extrinsic": np.eye(4)}),
    ]
    for args, kwargs in cases:
        with pytest.raises(Yolo3DHTTPError) as served:
            remote.detect(*args, **kwargs)
        with pytest.raises(LocalRequestError) as here:
            local.detect(*args, **kwargs)
        assert here.value.status == served.value.status, kwargs
        assert str(here.value) == served.value.detail, kwargs
    # What cannot be sent at all is refused before either, in the same words.
    with pytest.raises(FileNotFoundError, match="no point cloud file"):
        local.detect(kitti_root / "nope.bin")


def test_the_servers_limits_apply(kitti_root, monkeypatch):
    monkeypatch.setenv("YOLO3D_MAX_POINTS", "1000")
    small = LocalDetector(provider="cpu")
    with pytest.raises(LocalRequestError) as e:
        small.detect(kitti_root / "training" / "velodyne" / "000000.bin")
    assert e.value.status == 413 and "over the limit of 1000" in str(e.value)


def test_a_missing_bundle_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="not a folder"):
        LocalDetector(tmp_path / "none", provider="cpu")
