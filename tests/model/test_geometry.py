"""Box geometry: conversions, corners, projection and point tests, on the real KITTI frames."""
from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import SAMPLE_IDS
from yolo3d.model import geometry as g
from yolo3d.model import kitti


def _frame(root, fid):
    p = kitti.FramePaths(root, fid)
    labels = kitti.read_labels(p.label)
    return p, kitti.read_velodyne(p.velodyne), labels[labels.type != "DontCare"], kitti.read_calib(p.calib)


@pytest.mark.parametrize("fid", SAMPLE_IDS)
def test_camera_lidar_round_trip(kitti_root, fid):
    _, _, lab, cal = _frame(kitti_root, fid)
    boxes = g.camera_to_lidar_boxes(lab.location, lab.dimensions, lab.rotation_y, cal)
    assert boxes.shape == (len(lab), 7)
    loc, dims, ry = g.lidar_to_camera_boxes(boxes, cal)
    assert np.allclose(loc, lab.location, atol=1e-9)
    assert np.allclose(dims, lab.dimensions, atol=1e-12)
    assert np.allclose(g.wrap_angle(ry - lab.rotation_y), 0, atol=1e-12)
    # l, w, h are the label's l, w, h; yaw = -rotation_y - pi/2 (docs/design.md §6).
    assert np.allclose(boxes[:, 3:6], lab.dimensions[:, [2, 1, 0]])
    assert np.allclose(g.wrap_angle(boxes[:, 6] + lab.rotation_y + np.pi / 2), 0, atol=1e-12)


@pytest.mark.parametrize("fid", SAMPLE_IDS)
def test_lidar_and_camera_corners_agree(kitti_root, fid):
    _, _, lab, cal = _frame(kitti_root, fid)
    boxes = g.camera_to_lidar_boxes(lab.location, lab.dimensions, lab.rotation_y, cal)
    from_lidar = g.lidar_box_corners(boxes)
    from_camera = cal.rect_to_lidar(
        g.camera_box_corners(lab.location, lab.dimensions, lab.rotation_y).reshape(-1, 3)
    ).reshape(-1, 8, 3)
    # The frames differ by a small tilt that the box conversion ignores (as KITTI does): a few cm.
    assert np.abs(from_lidar - from_camera).max() < 0.12


@pytest.mark.parametrize("fid", SAMPLE_IDS)
def test_every_labelled_box_holds_points(kitti_root, fid):
    _, pts, lab, cal = _frame(kitti_root, fid)
    boxes = g.camera_to_lidar_boxes(lab.location, lab.dimensions, lab.rotation_y, cal)
    inside = g.points_in_boxes(pts, boxes).sum(axis=0)
    assert (inside >= 5).all(), dict(zip(lab.type, inside))


@pytest.mark.parametrize("fid", SAMPLE_IDS)
def test_projection_reproduces_labelled_2d_boxes(kitti_root, fid):
    paths, _, lab, cal = _frame(kitti_root, fid)
    corners = g.camera_box_corners(lab.location, lab.dimensions, lab.rotation_y)
    bbox, trunc, visible = g.project_boxes_to_image(corners, cal, paths.image_size())
    assert visible.all()
    untruncated = lab.truncated < 0.01
    assert untruncated.any()
    err = np.abs(bbox - lab.bbox).max(axis=1)
    # Rigid objects' 3D boxes are tight: a few pixels. A walking person's 3D box is laid loosely
    # around the limbs while the 2D box is drawn tight on the image, so it gets 12 px.
    tol = np.where(np.isin(lab.type, ["Pedestrian", "Person_sitting"]), 12.0, 3.0)
    assert (err[untruncated] <= tol[untruncated]).all(), dict(zip(lab.type, err))
    assert np.allclose(trunc[untruncated], 0.0, atol=0.01)


@pytest.mark.parametrize("fid", SAMPLE_IDS)
def test_alpha_from_rotation_y(kitti_root, fid):
    _, _, lab, _ = _frame(kitti_root, fid)
    alpha = g.alpha_from_rotation_y(lab.rotation_y, lab.location)
    assert np.allclose(g.wrap_angle(alpha - lab.alpha), 0, atol=0.015)  # labels carry 2 decimals
    assert np.allclose(g.rotation_y_from_alpha(alpha, lab.location), g.wrap_angle(lab.rotation_y))


def test_heading_convention():
    # A box heading along +x (yaw 0): its front corners (0, 3) are the ones with larger x, and
    # corner 0 (front-left) has the larger y. Bottom face below the top face.
    c = g.lidar_box_corners(np.array([[10.0, 2.0, -1.0, 4.0, 2.0, 1.5, 0.0]]))[0]
    assert np.allclose(c[[0, 3], 0], 12.0) and np.allclose(c[[1, 2], 0], 8.0)
    assert c[0, 1] == pytest.approx(3.0) and c[3, 1] == pytest.approx(1.0)
    assert np.allclose(c[:4, 2], -1.75) and np.allclose(c[4:, 2], -0.25)
    # yaw 90 deg: the front now points to +y.
    c = g.lidar_box_corners(np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, np.pi / 2]]))[0]
    assert np.allclose(c[[0, 3], 1], 2.0)
    # Counter-clockwise seen from above: positive signed area.
    q = g.bev_corners(np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.7]]))[0]
    area = 0.5 * np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1])
    assert area == pytest.approx(8.0)


def test_camera_corners_follow_rotation_y():
    # rotation_y = 0 faces camera +x; the front face (corners 0, 3) has the larger x.
    c = g.camera_box_corners(np.array([[1.0, 1.5, 20.0]]), np.array([[1.5, 1.6, 4.0]]), np.array([0.0]))[0]
    assert np.allclose(c[[0, 3], 0], 3.0) and np.allclose(c[[1, 2], 0], -1.0)
    assert np.allclose(c[:4, 1], 1.5) and np.allclose(c[4:, 1], 0.0)  # bottom at y, top above
    # rotation_y = pi/2 faces camera -z (towards the camera).
    c = g.camera_box_corners(np.array([[0.0, 1.5, 20.0]]), np.array([[1.5, 1.6, 4.0]]), np.array([np.pi / 2]))[0]
    assert np.allclose(c[[0, 3], 2], 18.0)


def test_truncation_and_boxes_behind_camera(kitti_root):
    cal = kitti.read_calib(kitti.FramePaths(kitti_root, "000001").calib)
    size = (1242, 375)
    dims = np.array([[1.5, 1.6, 4.0]] * 4)
    ry = np.zeros(4)
    loc = np.array([
        [0.0, 1.7, 20.0],    # straight ahead: inside, untruncated
        [40.0, 1.7, 20.0],   # far to the right: outside the image
        [0.0, 1.7, -10.0],   # behind the camera
        [3.0, 1.7, 1.0],     # beside the camera, crossing its plane
    ])
    bbox, trunc, visible = g.project_boxes_to_image(g.camera_box_corners(loc, dims, ry), cal, size)
    assert visible.tolist() == [True, False, False, True]
    assert trunc[0] == 0.0 and trunc[1] == 1.0 and trunc[2] == 1.0
    assert 0.5 < trunc[3] < 1.0 and np.isfinite(bbox).all()
    assert bbox[3, 2] == size[0]  # runs off the right edge
    # A box whose left half is cut by the image edge: truncation about one half.
    u_edge = size[0]
    x_at_edge = (u_edge - cal.P2[0, 2]) * 20.0 / cal.P2[0, 0] - cal.P2[0, 3] / cal.P2[0, 0]
    _, trunc, _ = g.project_boxes_to_image(
        g.camera_box_corners(np.array([[x_at_edge, 1.7, 20.0]]), np.array([[1.5, 1.6, 0.2]]),
                             np.array([np.pi / 2])), cal, size)
    assert trunc[0] == pytest.approx(0.5, abs=0.1)


def test_points_in_rotated_box():
    box = np.array([[5.0, 0.0, 0.0, 4.0, 1.0, 2.0, np.pi / 4]])
    d = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0])
    pts = np.array([
        [5.0, 0.0, 0.0],
        *(np.array([5.0, 0.0, 0.0]) + 1.9 * d)[None],   # along the heading, inside
        *(np.array([5.0, 0.0, 0.0]) + 2.1 * d)[None],   # just past the front
        [5.0 + 0.6, 0.0, 0.0],                           # across at 45 deg: 0.42 m off axis, inside
        [5.0, 0.0, 1.1],                                 # above
    ])
    assert g.points_in_boxes(pts, box)[:, 0].tolist() == [True, True, False, True, False]


def test_camera_fov(kitti_root):
    p, pts, _, cal = _frame(kitti_root, "000001")
    fov = g.in_camera_fov(pts, cal, p.image_size())
    assert 0.1 < fov.mean() < 0.25  # the camera sees about 90 of the 360 degrees
    assert not fov[pts[:, 0] < 0].any()
    assert fov[(pts[:, 0] > 10) & (np.abs(pts[:, 1]) < 1) & (pts[:, 2] > -1.5)].all()


def test_wrap_angle():
    a = np.array([-np.pi, np.pi, 3 * np.pi / 2, -3 * np.pi / 2, 0.1])
    assert np.allclose(g.wrap_angle(a), [-np.pi, -np.pi, -np.pi / 2, np.pi / 2, 0.1])
    assert np.allclose(g.wrap_angle(np.array([np.pi / 2, 0.8 * np.pi]), np.pi, -np.pi / 2),
                       [-np.pi / 2, -0.2 * np.pi])


@pytest.mark.parametrize("fid", SAMPLE_IDS)
def test_lidar_boxes_to_result_labels(kitti_root, fid, tmp_path):
    paths, _, lab, cal = _frame(kitti_root, fid)
    boxes = g.camera_to_lidar_boxes(lab.location, lab.dimensions, lab.rotation_y, cal)
    scores = np.linspace(0.9, 0.5, len(lab))
    res = g.lidar_boxes_to_labels(boxes, lab.type, scores, cal, paths.image_size())
    assert list(res.type) == list(lab.type)
    assert np.allclose(res.location, lab.location) and np.allclose(res.dimensions, lab.dimensions)
    assert np.allclose(g.wrap_angle(res.rotation_y - lab.rotation_y), 0)
    assert np.allclose(g.wrap_angle(res.alpha - lab.alpha), 0, atol=0.015)
    untruncated = lab.truncated < 0.01
    assert np.abs(res.bbox - lab.bbox)[untruncated].max() <= 12
    # Written as a result file and read back: 16 columns, the same numbers to the file's precision.
    out = tmp_path / f"{fid}.txt"
    kitti.write_labels(out, res)
    back = kitti.read_labels(out)
    assert np.allclose(back.score, scores, atol=1e-4) and np.allclose(back.bbox, res.bbox, atol=0.006)
