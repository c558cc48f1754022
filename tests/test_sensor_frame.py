"""yolo3d.sensor_frame: a sensor's height or extrinsic -> the 4x4 into KITTI's LiDAR frame, its
sign, what counts as an extrinsic, and the text forms the query string and files use."""
from __future__ import annotations

import math

import numpy as np
import pytest

from tests.clouds import kitti_points
from yolo3d import sensor_frame
from yolo3d.model.config import Config

KITTI_HEIGHT = Config().sensor_height  # the model's, 1.73 m


def yaw(angle: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = t
    return m


@pytest.fixture(scope="module")
def frame(kitti_root) -> np.ndarray:
    return kitti_points(kitti_root / "training" / "velodyne" / "000001.bin")


def test_a_higher_sensor_has_its_points_moved_up(frame):
    """KITTI's road lies 1.73 m below its sensor. A sensor 2.3 m up sees it 2.3 m below; after
    the shift the road is where the model expects it again."""
    high = frame.copy()
    high[:, 2] -= np.float32(2.3 - KITTI_HEIGHT)  # the same scene, seen from 2.3 m
    t = sensor_frame.sensor_transform(2.3, None, KITTI_HEIGHT)
    assert t[2, 3] == pytest.approx(2.3 - KITTI_HEIGHT) and np.array_equal(t[:3, :3], np.eye(3))
    back = sensor_frame.apply_transform(high, t)
    np.testing.assert_allclose(back, frame, rtol=0, atol=2e-6)
    assert np.array_equal(back[:, 3], frame[:, 3])
    ahead = (frame[:, 0] > 4) & (frame[:, 0] < 12) & (np.abs(frame[:, 1]) < 3)  # the road
    assert np.median(frame[ahead, 2]) == pytest.approx(-KITTI_HEIGHT, abs=0.1)
    assert np.median(high[ahead, 2]) == pytest.approx(-2.3, abs=0.1)
    low = sensor_frame.sensor_transform(1.0, None, KITTI_HEIGHT)
    assert low[2, 3] < 0 and low[2, 3] == pytest.approx(1.0 - KITTI_HEIGHT)  # lower: down


def test_an_extrinsic_is_applied_as_x_prime_equals_r_x_plus_t(frame):
    e = yaw(math.pi / 2, (1.0, -2.0, 0.25))
    got = sensor_frame.apply_transform(frame, e)
    np.testing.assert_allclose(got[:, 0], 1.0 - frame[:, 1], atol=1e-5)
    np.testing.assert_allclose(got[:, 1], -2.0 + frame[:, 0], atol=1e-5)
    np.testing.assert_allclose(got[:, 2], 0.25 + frame[:, 2], atol=1e-6)
    assert got.dtype == np.float32 and np.array_equal(got[:, 3], frame[:, 3])
    assert sensor_frame.apply_transform(frame, None) is frame
    bad = np.float32([[np.nan, 1, 1, 0.5], [np.inf, 0, 0, 0.1]])
    assert not np.isfinite(sensor_frame.apply_transform(bad, e)[:, :3]).all(axis=1).any()


def test_what_is_not_a_rigid_transform_is_refused():
    cases = {
        "shape": (np.eye(3), "4x4"),
        "fifteen": (list(range(15)), "4x4"),
        "nan": (np.where(np.eye(4) == 1, np.nan, 0), "NaN or Inf"),
        "bottom row": (np.eye(4) + np.diag([0, 0, 0, 1.0]), "bottom row"),
        "scale": (np.diag([2.0, 2.0, 2.0, 1.0]), "not a rotation"),
        "mirror": (np.diag([1.0, -1.0, 1.0, 1.0]), "not a rotation"),
        "shear": (np.eye(4) + np.eye(4, k=1) * [[1], [0], [0], [0]] * 0.1, "not a rotation"),
        "text": ("not a matrix", "4x4"),
    }
    for name, (matrix, words) in cases.items():
        with pytest.raises(ValueError, match=words):
            sensor_frame.check_extrinsic(matrix)
    # A rotation written with 4 decimals passes.
    rounded = np.round(yaw(0.3, (0.1, 0.0, -0.2)), 4)
    assert np.array_equal(sensor_frame.check_extrinsic(rounded), rounded)


def test_both_at_once_is_refused_and_neither_is_nothing():
    with pytest.raises(ValueError, match="not both"):
        sensor_frame.sensor_transform(2.0, np.eye(4), KITTI_HEIGHT)
    assert sensor_frame.sensor_transform(None, None, KITTI_HEIGHT) is None
    for h in (-0.5, 11.0, float("nan")):
        with pytest.raises(ValueError, match="sensor_height"):
            sensor_frame.sensor_transform(h, None, KITTI_HEIGHT)


def test_the_text_forms_read_back_exactly(tmp_path):
    e = yaw(0.7, (0.3, -0.1, 0.27))
    text = sensor_frame.format_extrinsic(e)
    assert len(text.split(",")) == 16
    assert np.array_equal(sensor_frame.parse_extrinsic(text), e)  # float64 to the bit
    assert np.array_equal(sensor_frame.sensor_transform(None, text, KITTI_HEIGHT), e)
    np.savetxt(tmp_path / "e.txt", e, header="sensor -> KITTI LiDAR")
    np.testing.assert_allclose(sensor_frame.load_extrinsic(tmp_path / "e.txt"), e, atol=1e-15)
    np.save(tmp_path / "e.npy", e)
    assert np.array_equal(sensor_frame.load_extrinsic(tmp_path / "e.npy"), e)
    (tmp_path / "short.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(ValueError, match="short.txt: the extrinsic must be 16 numbers"):
        sensor_frame.load_extrinsic(tmp_path / "short.txt")
    with pytest.raises(FileNotFoundError):
        sensor_frame.load_extrinsic(tmp_path / "missing.txt")
    with pytest.raises(ValueError, match="16 numbers"):
        sensor_frame.parse_extrinsic("1,0,0,zero")


def _matrix(q: np.ndarray) -> np.ndarray:
    """A unit quaternion x, y, z, w -> its rotation matrix (3, 3)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_quaternions_of_any_rotation_half_turns_included():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(300, 3, 3)))
    rot = q * np.sign(np.linalg.det(q))[:, None, None]  # proper rotations only
    half_turns = [np.diag([-1.0, -1.0, 1.0]), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1, -1])]
    rot = np.concatenate([rot, half_turns, [np.eye(3)]])
    quats = sensor_frame.rotation_quaternions(rot)
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-12)
    assert (quats[:, 3] >= 0).all()
    for m, qt in zip(rot, quats):
        np.testing.assert_allclose(_matrix(qt), m, atol=1e-9)


def test_boxes_go_back_into_the_sensors_frame():
    boxes = np.array([[10.0, 2.0, -0.9, 4.0, 1.7, 1.5, np.pi / 2],
                      [5.0, -3.0, -1.0, 0.8, 0.6, 1.7, -3.0]])
    centres, quats = sensor_frame.boxes_to_sensor(boxes, None)
    np.testing.assert_array_equal(centres, boxes[:, :3])
    np.testing.assert_allclose(quats[0], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    # A sensor 0.27 m higher and turned 90 degrees left about z (its x is the car's y).
    extrinsic = np.array([[0.0, -1, 0, 0.5], [1, 0, 0, 0], [0, 0, 1, 0.27], [0, 0, 0, 1]])
    centres, quats = sensor_frame.boxes_to_sensor(boxes, extrinsic)
    # Moving the box back with the extrinsic gives the model's box again.
    back = centres @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    np.testing.assert_allclose(back, boxes[:, :3], atol=1e-12)
    for box, q in zip(boxes, quats):
        heading = extrinsic[:3, :3] @ _matrix(q)[:, 0]  # the box's +x, in the model's frame
        np.testing.assert_allclose(heading, [np.cos(box[6]), np.sin(box[6]), 0], atol=1e-12)
