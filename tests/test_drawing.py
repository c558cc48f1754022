"""The shared BEV drawing: the raster puts each point in its pixel (and nothing past the edges),
footprints follow the heading in geometry's corner order, and the drawn tick points forward."""
from __future__ import annotations

import numpy as np
import pytest

from yolo3d import drawing
from yolo3d.model import geometry

RANGES = ((0.0, 70.4), (-40.0, 40.0), (-3.0, 1.0))


def test_bev_raster_places_points_and_keeps_the_highest():
    pts = np.array([[10.05, 0.05, -1.0], [10.05, 0.05, 0.0], [0.05, 39.95, -3.0],
                    [np.nan, 0.0, 0.0], [80.0, 0.0, 0.0]])
    img = drawing.bev_raster(pts, *RANGES)
    assert img.shape == (704, 800)
    row, col = int((70.4 - 10.05) / 0.1), int((40.0 - 0.05) / 0.1)
    assert img[row, col] == pytest.approx(0.75)  # z = 0 over [-3, 1], the higher of the two
    assert img[703, 0] == pytest.approx(0.0)     # near (x small) is the bottom row, left is +y
    assert np.isfinite(img).sum() == 2           # NaN and out-of-range points are dropped


def test_a_point_lands_in_the_pixel_of_its_x_and_y():
    # x = 12.34 is 580.6 pixels below the far edge (70.4): row 580; y = -5.67 is 456.7 pixels
    # right of the left edge (40): column 456.
    img = drawing.bev_raster(np.array([[12.34, -5.67, -1.0]]), *RANGES)
    assert np.argwhere(np.isfinite(img)).tolist() == [[580, 456]]
    assert img[580, 456] == pytest.approx(0.5)


@pytest.mark.parametrize("point", [[70.45, 0.0, 0.0], [10.0, 40.05, 0.0],
                                   [-0.05, 0.0, 0.0], [10.0, -40.05, 0.0]])
def test_a_point_just_beyond_an_edge_is_not_drawn(point):
    # Within one pixel past the far (x) or left (y) edge, a cast to int would truncate -0.5 to
    # row (column) 0 and draw it there; floor leaves it out like any point out of range.
    img = drawing.bev_raster(np.array([point]), *RANGES)
    assert not np.isfinite(img).any()


def test_points_on_the_near_edges_are_kept_in_the_last_row_and_column():
    img = drawing.bev_raster(np.array([[70.4, 40.0, 1.0], [0.01, -39.99, 1.0]]), *RANGES)
    assert img[0, 0] == pytest.approx(1.0) and img[703, 799] == pytest.approx(1.0)


def test_footprints_are_geometrys_corners_in_its_order():
    rng = np.random.default_rng(0)
    boxes = np.c_[rng.uniform(0, 60, (5, 3)), rng.uniform(0.5, 5, (5, 3)),
                  rng.uniform(-np.pi, np.pi, 5)]
    got = drawing.footprints(boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 6])
    np.testing.assert_allclose(got, geometry.bev_corners(boxes), atol=1e-12)


def test_bev_footprint_follows_the_heading():
    c = drawing.footprints([10.0], [2.0], [4.0], [2.0], [np.pi / 2])[0]
    # Facing +y (left): the front edge (corners 0 front-left, 3 front-right) lies at
    # y = 2 + l/2, the front-left corner at the smaller x (left of a car facing +y is -x).
    np.testing.assert_allclose(c[[0, 3], 1], [4.0, 4.0], atol=1e-9)
    np.testing.assert_allclose(c[[0, 3], 0], [9.0, 11.0], atol=1e-9)
    np.testing.assert_allclose(c.mean(axis=0), [10.0, 2.0], atol=1e-9)


def _axes():
    plt = drawing.pyplot()
    fig, ax = plt.subplots()
    drawing.draw_bev_points(ax, np.zeros((0, 4)), *RANGES, cmap="Greys", vmin=0.0, vmax=1.0,
                            background="white", title="t")
    return plt, fig, ax


def test_the_tick_of_a_box_with_yaw_0_points_to_plus_x():
    plt, fig, ax = _axes()
    drawing.draw_footprints(ax, [20.0], [3.0], [4.0], [2.0], [0.0], "#ff0000", ["Car 0.90"])
    ring, tick = ax.lines
    # The axes plot (y, x): horizontal is y, vertical is x.
    assert sorted(zip(*ring.get_data()))[0] == pytest.approx((2.0, 18.0))
    (y0, y1), (x0, x1) = tick.get_data()
    assert (y0, x0) == pytest.approx((3.0, 20.0)) and (y1, x1) == pytest.approx((3.0, 22.0))
    (label,) = ax.texts
    assert label.get_text() == "Car 0.90" and label.get_position() == pytest.approx((4.0, 22.8))
    plt.close(fig)


def test_a_box_beyond_the_view_keeps_the_view_and_colours_are_per_box():
    plt, fig, ax = _axes()
    drawing.draw_footprints(ax, [69.0, 5.0], [0.0, 45.0], [4.0, 4.0], [2.0, 2.0], [0.0, 0.0],
                            ["#ff0000", "#0000ff"], ["", "far"])
    assert ax.get_xlim() == pytest.approx((40.0, -40.0)) and ax.get_ylim() == pytest.approx((0.0, 70.4))
    assert [line.get_color() for line in ax.lines] == ["#ff0000"] * 2 + ["#0000ff"] * 2
    assert [t.get_text() for t in ax.texts] == ["far"]  # an empty label draws nothing
    assert ax.get_title() == "t" and ax.get_xlabel() == "y (m, left +)"
    plt.close(fig)
