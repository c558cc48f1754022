"""Exact overlaps against shapely polygons, plus the special cases that trip up ports."""
from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon, box as shapely_box

from yolo3d.model import geometry
from yolo3d.model.iou import (bev_iou_camera, bev_iou_lidar, camera_boxes, camera_to_bev,
                              intersection_over_first_2d, intersection_over_first_2d_pairs, iou_2d,
                              iou_2d_pairs, iou_3d_camera, iou_3d_camera_pairs, iou_3d_lidar,
                              rect_corners, rect_intersection_area, rect_intersection_area_pairs,
                              rect_iou, rect_iou_pairs)


def _random_rects(rng, n, spread=3.0):
    return np.c_[rng.uniform(-spread, spread, (n, 2)), rng.uniform(0.2, 4.0, (n, 2)),
                 rng.uniform(-4, 4, n)]


def _shapely_iou(p: Polygon, q: Polygon) -> float:
    inter = p.intersection(q).area
    union = p.area + q.area - inter
    return inter / union if union > 0 else 0.0


# ---- generic rotated rectangles ----------------------------------------------------------


def test_rect_intersection_matches_shapely_on_random_pairs():
    rng = np.random.default_rng(1)
    a, b = _random_rects(rng, 2000), _random_rects(rng, 2000)
    ca, cb = rect_corners(a), rect_corners(b)
    ref = np.array([Polygon(ca[i]).intersection(Polygon(cb[i])).area for i in range(len(a))])
    got = rect_intersection_area_pairs(a, b)
    assert (ref > 0).mean() > 0.2  # the sample really exercises overlaps
    np.testing.assert_allclose(got, ref, atol=1e-9)
    ref_iou = np.array([_shapely_iou(Polygon(ca[i]), Polygon(cb[i])) for i in range(len(a))])
    np.testing.assert_allclose(rect_iou_pairs(a, b), ref_iou, atol=1e-9)


def test_rect_matrix_equals_pairs():
    rng = np.random.default_rng(2)
    a, b = _random_rects(rng, 17), _random_rects(rng, 23)
    m = rect_iou(a, b)
    assert m.shape == (17, 23)
    for i in range(17):
        np.testing.assert_allclose(m[i], rect_iou_pairs(np.repeat(a[i:i + 1], 23, 0), b))
    assert rect_intersection_area(a, b).shape == (17, 23)


def test_corners_are_counter_clockwise_and_rotate_the_length_axis():
    c = rect_corners(np.array([[1.0, 2.0, 4.0, 2.0, np.pi / 2]]))[0]
    # length 4 along +v after a quarter turn: the front corners have v = 2 + 2
    assert np.allclose(sorted(c[:, 1]), [0, 0, 4, 4])
    assert np.allclose(sorted(c[:, 0]), [0, 0, 2, 2])
    assert Polygon(c).exterior.is_ccw


@pytest.mark.parametrize("angle", [0.0, 0.3, np.pi / 2, np.pi, -2.0, 1e-12])
def test_identical_boxes_give_one(angle):
    a = np.array([[3.0, -1.0, 4.2, 1.7, angle]])
    assert rect_iou_pairs(a, a)[0] == pytest.approx(1.0, abs=1e-12)
    assert rect_intersection_area_pairs(a, a)[0] == pytest.approx(4.2 * 1.7, abs=1e-12)


def test_box_rotated_by_90_degrees_with_swapped_sides_is_the_same_box():
    a = np.array([[0.5, 0.5, 4.0, 2.0, 0.25]])
    b = np.array([[0.5, 0.5, 2.0, 4.0, 0.25 + np.pi / 2]])
    assert rect_iou_pairs(a, b)[0] == pytest.approx(1.0, abs=1e-12)
    # A square rotated by 90 degrees is itself; by 45 degrees it is an octagon overlap.
    s = np.array([[0.0, 0.0, 2.0, 2.0, 0.0]])
    s90 = np.array([[0.0, 0.0, 2.0, 2.0, np.pi / 2]])
    s45 = np.array([[0.0, 0.0, 2.0, 2.0, np.pi / 4]])
    assert rect_iou_pairs(s, s90)[0] == pytest.approx(1.0, abs=1e-12)
    octagon = 8 * (np.sqrt(2) - 1)  # area of the intersection of two unit-half-side squares
    assert rect_intersection_area_pairs(s, s45)[0] == pytest.approx(octagon, abs=1e-12)


def test_touching_boxes_have_zero_overlap():
    a = np.array([[0.0, 0.0, 2.0, 2.0, 0.0]])
    edge = np.array([[2.0, 0.0, 2.0, 2.0, 0.0]])      # shares the edge u = 1
    corner = np.array([[2.0, 2.0, 2.0, 2.0, 0.0]])    # shares the corner (1, 1)
    for b in (edge, corner):
        assert rect_intersection_area_pairs(a, b)[0] == pytest.approx(0.0, abs=1e-12)
        assert rect_iou_pairs(a, b)[0] == pytest.approx(0.0, abs=1e-12)


def test_nested_boxes():
    outer = np.array([[1.0, 1.0, 6.0, 4.0, 0.4]])
    inner = np.array([[1.2, 0.9, 2.0, 1.0, 1.3]])
    assert rect_intersection_area_pairs(outer, inner)[0] == pytest.approx(2.0, abs=1e-12)
    assert rect_intersection_area_pairs(inner, outer)[0] == pytest.approx(2.0, abs=1e-12)
    assert rect_iou_pairs(outer, inner)[0] == pytest.approx(2.0 / 24.0, abs=1e-12)


def test_degenerate_and_far_boxes():
    a = np.array([[0.0, 0.0, 2.0, 2.0, 0.0]] * 3)
    b = np.array([[0.0, 0.0, 0.0, 2.0, 0.0],      # zero length
                  [0.0, 0.0, 0.0, 0.0, 0.0],      # a point
                  [50.0, 0.0, 2.0, 2.0, 0.0]])    # far away
    assert np.all(rect_intersection_area_pairs(a, b) == 0)
    assert np.all(rect_iou_pairs(a, b) == 0)
    zero = np.zeros((1, 5))
    assert rect_iou_pairs(zero, zero)[0] == 0.0  # no 0 / 0
    assert rect_iou(np.zeros((0, 5)), a).shape == (0, 3)


def test_negative_sizes_are_taken_by_magnitude():
    a = np.array([[0.0, 0.0, -2.0, -1.0, 0.3]])
    b = np.array([[0.0, 0.0, 2.0, 1.0, 0.3]])
    assert rect_iou_pairs(a, b)[0] == pytest.approx(1.0, abs=1e-12)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        rect_iou(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match="as many"):
        rect_intersection_area_pairs(np.zeros((2, 5)), np.zeros((3, 5)))


# ---- image boxes -------------------------------------------------------------------------


def test_iou_2d_against_shapely_and_devkit_rules():
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 100, (500, 2))
    a = np.c_[xy, xy + rng.uniform(1, 60, (500, 2))]
    xy = rng.uniform(0, 100, (500, 2))
    b = np.c_[xy, xy + rng.uniform(1, 60, (500, 2))]
    ref = np.array([_shapely_iou(shapely_box(*a[i]), shapely_box(*b[i])) for i in range(500)])
    np.testing.assert_allclose(iou_2d_pairs(a, b), ref, atol=1e-12)
    np.testing.assert_allclose(np.diag(iou_2d(a[:40], b[:40])), ref[:40], atol=1e-12)
    # No "+1 pixel": boxes 10 px wide that share 5 px.
    assert iou_2d_pairs([[0, 0, 10, 10]], [[5, 0, 15, 10]])[0] == pytest.approx(50 / 150)
    # Touching boxes: zero width overlap is 0.
    assert iou_2d_pairs([[0, 0, 10, 10]], [[10, 0, 20, 10]])[0] == 0.0
    # The devkit's arithmetic exactly: inter / (a + b - inter) in doubles.
    assert iou_2d_pairs([[0, 0, 10, 7]], [[0, 0, 10, 10]])[0] == 70.0 / (70.0 + 100.0 - 70.0)


def test_intersection_over_first_box():
    det = np.array([[0.0, 0.0, 10.0, 10.0]])
    region = np.array([[-5.0, -5.0, 50.0, 50.0], [5.0, 0.0, 50.0, 10.0]])
    m = intersection_over_first_2d(det, region)
    assert m.shape == (1, 2)
    np.testing.assert_allclose(m[0], [1.0, 0.5])
    np.testing.assert_allclose(intersection_over_first_2d_pairs(np.repeat(det, 2, 0), region),
                               [1.0, 0.5])


# ---- KITTI camera boxes and LiDAR boxes --------------------------------------------------


def _random_camera(rng, n):
    loc = np.c_[rng.uniform(-4, 4, n), rng.uniform(0.5, 2.0, n), rng.uniform(10, 18, n)]
    dims = np.c_[rng.uniform(1.2, 2.0, n), rng.uniform(0.5, 2.0, n), rng.uniform(0.5, 5.0, n)]
    ry = rng.uniform(-np.pi, np.pi, n)
    return loc, dims, ry


def test_bev_iou_camera_matches_shapely_on_geometry_corners():
    """The x-z footprint with rotation about y: the sign of the angle must agree with
    geometry.camera_box_corners (a wrong sign still gives 1 for identical boxes)."""
    rng = np.random.default_rng(4)
    loc, dims, ry = _random_camera(rng, 120)
    boxes = camera_boxes(loc, dims, ry)
    corners = geometry.camera_box_corners(loc, dims, ry)[:, :4][:, :, [0, 2]]
    polys = [Polygon(c) for c in corners]
    got = bev_iou_camera(boxes[:60], boxes[60:])
    ref = np.array([[_shapely_iou(polys[i], polys[60 + j]) for j in range(60)]
                    for i in range(60)])
    assert (ref > 0.05).sum() > 30
    np.testing.assert_allclose(got, ref, atol=1e-9)
    # The footprint of camera_to_bev is the corners' footprint.
    for i in range(5):
        ours = Polygon(rect_corners(camera_to_bev(boxes[i:i + 1]))[0])
        assert ours.symmetric_difference(polys[i]).area < 1e-9


def test_iou_3d_camera_matches_shapely_times_height():
    rng = np.random.default_rng(5)
    loc, dims, ry = _random_camera(rng, 80)
    boxes = camera_boxes(loc, dims, ry)
    corners = geometry.camera_box_corners(loc, dims, ry)
    a, b = boxes[:40], boxes[40:]
    got = iou_3d_camera(a, b)
    for i in range(40):
        for j in range(40):
            pa = Polygon(corners[i, :4][:, [0, 2]])
            pb = Polygon(corners[40 + j, :4][:, [0, 2]])
            # y points down: the box spans y - h .. y (top face has the smaller y).
            top = max(corners[i, :, 1].min(), corners[40 + j, :, 1].min())
            bottom = min(corners[i, :, 1].max(), corners[40 + j, :, 1].max())
            inter = pa.intersection(pb).area * max(bottom - top, 0.0)
            va, vb = np.prod(dims[i]), np.prod(dims[40 + j])
            assert got[i, j] == pytest.approx(inter / (va + vb - inter), abs=1e-9)
    np.testing.assert_allclose(np.diag(got), iou_3d_camera_pairs(a, b))


def test_iou_3d_camera_height_overlap():
    a = camera_boxes([[0.0, 2.0, 10.0]], [[2.0, 1.0, 1.0]], [0.0])   # spans y 0 .. 2
    b = camera_boxes([[0.0, 3.0, 10.0]], [[2.0, 1.0, 1.0]], [0.0])   # spans y 1 .. 3
    assert iou_3d_camera(a, b)[0, 0] == pytest.approx(1 / 3)
    c = camera_boxes([[0.0, 4.0, 10.0]], [[2.0, 1.0, 1.0]], [0.0])   # spans 2 .. 4: touching
    assert iou_3d_camera(a, c)[0, 0] == 0.0
    assert iou_3d_camera(a, a)[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_bev_iou_lidar_matches_shapely_on_geometry_corners():
    rng = np.random.default_rng(6)
    n = 60
    boxes = np.c_[rng.uniform(0, 6, (n, 2)), rng.uniform(-1, 1, n), rng.uniform(1, 5, (n, 3)),
                  rng.uniform(-np.pi, np.pi, n)]
    polys = [Polygon(c) for c in geometry.bev_corners(boxes)]
    got = bev_iou_lidar(boxes[:30], boxes[30:])
    ref = np.array([[_shapely_iou(polys[i], polys[30 + j]) for j in range(30)]
                    for i in range(30)])
    assert (ref > 0.05).sum() > 20
    np.testing.assert_allclose(got, ref, atol=1e-9)
    assert np.allclose(np.diag(bev_iou_lidar(boxes, boxes)), 1.0)


def test_iou_3d_lidar_vertical_overlap():
    a = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.3]])
    b = a.copy()
    b[0, 2] = 1.0  # half the height overlaps
    assert iou_3d_lidar(a, b)[0, 0] == pytest.approx(1 / 3)
    assert iou_3d_lidar(a, a)[0, 0] == pytest.approx(1.0, abs=1e-12)
