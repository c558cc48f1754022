"""Augmentation moves points and boxes together: every box keeps exactly its points."""
from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import SAMPLE_IDS
from yolo3d.model import geometry as g
from yolo3d.model import kitti
from yolo3d.model.train import augment as aug


def _real(root, fid):
    p = kitti.FramePaths(root, fid)
    lab = kitti.read_labels(p.label)
    lab = lab[lab.type != "DontCare"]
    cal = kitti.read_calib(p.calib)
    boxes = g.camera_to_lidar_boxes(lab.location, lab.dimensions, lab.rotation_y, cal)
    return kitti.read_velodyne(p.velodyne), boxes


def _membership(points, boxes):
    return g.points_in_boxes(points, boxes)


@pytest.mark.parametrize("fid", SAMPLE_IDS)
def test_each_transform_keeps_points_in_their_boxes(kitti_root, fid):
    pts, boxes = _real(kitti_root, fid)
    before = _membership(pts, boxes)
    rng = np.random.default_rng(0)
    for name, (p2, b2) in {
        "flip": aug.flip_y(pts, boxes),
        "rotate": aug.rotate_z(pts, boxes, 0.6),
        "scale": aug.scale(pts, boxes, 1.04),
        "jitter": aug.jitter_objects(pts, boxes, rng, 0.5, 0.3),
        "all": aug.augment(pts, boxes, np.random.default_rng(1)),
    }.items():
        assert np.array_equal(_membership(p2, b2), before), name
        assert p2.shape == pts.shape and p2.dtype == pts.dtype
        assert np.array_equal(p2[:, 3], pts[:, 3])  # reflectance untouched


def test_transforms_invert_and_leave_inputs_alone(kitti_root):
    pts, boxes = _real(kitti_root, "000001")
    p0, b0 = pts.copy(), boxes.copy()
    p, b = aug.flip_y(*aug.flip_y(pts, boxes))
    assert np.allclose(p, pts) and np.allclose(b[:, :6], boxes[:, :6])
    assert np.allclose(g.wrap_angle(b[:, 6] - boxes[:, 6]), 0)
    p, b = aug.rotate_z(*aug.rotate_z(pts, boxes, 0.5), -0.5)
    assert np.allclose(p, pts, atol=1e-4) and np.allclose(b[:, :6], boxes[:, :6])
    assert np.array_equal(pts, p0) and np.array_equal(boxes, b0)


def test_rotation_turns_box_corners_like_points():
    boxes = np.array([[10.0, 0.0, -1.0, 4.0, 1.6, 1.5, 0.2]])
    corners = g.lidar_box_corners(boxes)[0]
    pts = np.c_[corners, np.zeros(8)]
    p, b = aug.rotate_z(pts, boxes, np.pi / 3)
    assert np.allclose(np.sort(g.lidar_box_corners(b)[0], axis=0), np.sort(p[:, :3], axis=0))
    p, b = aug.flip_y(pts, boxes)
    assert np.allclose(np.sort(g.lidar_box_corners(b)[0], axis=0), np.sort(p[:, :3], axis=0))


def test_jitter_refuses_moves_that_swap_points():
    # Two cars bumper to bumper: any shift towards the other would take in its points.
    boxes = np.array([[10.0, 0.0, -1.0, 4.0, 1.6, 1.5, 0.0], [14.05, 0.0, -1.0, 4.0, 1.6, 1.5, 0.0]])
    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform([8, -0.8, -1.7], [16, 0.8, -0.3], (2000, 3)), np.zeros(2000)]
    before = _membership(pts, boxes)
    for seed in range(20):
        p, b = aug.jitter_objects(pts, boxes, np.random.default_rng(seed), 1.0, 0.5)
        assert np.array_equal(_membership(p, b), before)


def test_empty_boxes():
    pts = np.zeros((5, 4), np.float32)
    p, b = aug.augment(pts, np.zeros((0, 7)), np.random.default_rng(0))
    assert p.shape == (5, 4) and b.shape == (0, 7)


def test_tilt_and_raise_move_points_and_boxes_as_one_rigid_cloud(kitti_root):
    """Another road and another mounting: the cloud turns about the sensor and rises; every
    point keeps its distance from the others, box centres move with their points, and a
    config without them draws exactly what it drew before."""
    from dataclasses import replace

    from yolo3d.model.config import TrainConfig

    pts, boxes = _real(kitti_root, SAMPLE_IDS[1])
    turned, turned_boxes = aug.tilt(pts, boxes, 0.02, -0.01)
    np.testing.assert_allclose(np.linalg.norm(turned[:, :3], axis=1),
                               np.linalg.norm(pts[:, :3], axis=1), rtol=1e-5)
    np.testing.assert_allclose(turned_boxes[:, 3:], boxes[:, 3:])  # sizes and yaw unchanged
    far = pts[:, 0] > 30
    assert np.median(turned[far, 2] - pts[far, 2]) > 0.5  # pitching up raises what is ahead
    raised, raised_boxes = aug.shift_z(pts, boxes, 0.25)
    np.testing.assert_allclose(raised[:, 2] - pts[:, 2], 0.25, atol=1e-6)
    np.testing.assert_allclose(raised_boxes[:, 2] - boxes[:, 2], 0.25, atol=1e-6)
    plain = aug.augment(pts, boxes, np.random.default_rng(3), TrainConfig())
    shifted = aug.augment(pts, boxes, np.random.default_rng(3), replace(TrainConfig(), z_shift=0.2))
    np.testing.assert_array_equal(shifted[0][:, [0, 1, 3]], plain[0][:, [0, 1, 3]])
    dz = shifted[0][:, 2] - plain[0][:, 2]
    assert abs(dz.mean()) > 1e-3 and np.ptp(dz) < 1e-5
    np.testing.assert_allclose(shifted[1][:, 2] - plain[1][:, 2], dz.mean(), atol=1e-5)
