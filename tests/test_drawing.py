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


# --- detections_picture: the readable BEV of one frame's detections ---------------------------

VIEW = {"x_range": (0.0, 70.4), "y_range": (-40.0, 40.0), "z_range": (-3.0, 1.0)}


def _car(x, y, yaw=0.0):
    return [x, y, -1.0, 4.0, 1.8, 1.5, yaw]


def _luminance(rgb) -> float:
    c = np.asarray(rgb, dtype=np.float64)[:3]
    c = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return float(c @ [0.2126, 0.7152, 0.0722])


def _contrast(a, b) -> float:
    lo, hi = sorted([_luminance(a), _luminance(b)])
    return (hi + 0.05) / (lo + 0.05)


def _labels(fig):
    return [t for t in fig.axes[0].texts if t.get_gid() == "label"]


def _extents(fig, artists):
    renderer = fig.canvas.get_renderer()
    return [a.get_window_extent(renderer) for a in artists]


def _assert_apart(extents):
    for i, a in enumerate(extents):
        for b in extents[i + 1:]:
            assert not a.overlaps(b), (a, b)


def test_the_picture_is_written(tmp_path):
    plt = drawing.pyplot()
    pts = np.array([[10.0, 0.0, -1.5, 0.3], [20.0, 5.0, 0.0, 0.9]])
    out = drawing.detections_picture(pts, np.array([_car(15, 2)]), ["Car"], [0.87],
                                     tmp_path / "sub" / "bev.png", ranges=VIEW, title="t")
    assert out == tmp_path / "sub" / "bev.png"
    image = plt.imread(out)
    assert image.ndim == 3 and image.shape[0] > 400 and image.shape[1] > 400
    assert plt.get_fignums() == []  # the figure is closed, a loop over frames leaks nothing


def test_labels_whose_default_places_collide_are_drawn_apart():
    plt = drawing.pyplot()
    boxes = np.array([_car(20.0, 1.2), _car(20.0, -1.2)])
    fig = drawing.detections_figure(np.zeros((0, 4)), boxes, ["Car", "Car"], [0.87, 0.91],
                                    ranges=VIEW)
    labels = _labels(fig)
    assert sorted(t.get_text() for t in labels) == ["Car 0.87", "Car 0.91"]
    a, b = _extents(fig, labels)
    # Both labels' first choice is centred above their boxes, which are closer on the screen
    # than a label is wide: drawn there, they would overlap.
    centres = fig.axes[0].transData.transform([[1.2, 20.0], [-1.2, 20.0]])
    assert abs(centres[0, 0] - centres[1, 0]) < min(a.width, b.width)
    assert not a.overlaps(b)
    # ... and each stays by its own box: within four label heights of its centre row.
    for label, box in zip(labels, boxes):
        mid = fig.axes[0].transData.transform([[box[1], box[0]]])[0]
        ext = label.get_window_extent(fig.canvas.get_renderer())
        assert abs((ext.y0 + ext.y1) / 2 - mid[1]) < 4 * ext.height
    plt.close(fig)


def test_a_crowd_of_labels_never_overlaps_and_far_ones_get_leader_lines():
    plt = drawing.pyplot()
    rng = np.random.default_rng(3)
    centres = np.array([[x, y] for x in np.arange(10.0, 25.0, 2.6) for y in np.arange(-4, 4, 2.0)])
    boxes = np.array([_car(x, y, rng.uniform(-0.3, 0.3)) for x, y in centres])
    names = ["Car"] * (len(boxes) - 2) + ["Pedestrian", "Cyclist"]
    fig = drawing.detections_figure(np.zeros((0, 4)), boxes, names, rng.uniform(0.5, 1, len(boxes)),
                                    ranges=VIEW)
    labels = _labels(fig)
    assert len(labels) == len(boxes)
    scale = [p for p in fig.axes[0].patches if p.get_gid() == "scale bar"]
    _assert_apart(_extents(fig, labels) + _extents(fig, scale))
    assert [line for line in fig.axes[0].lines if line.get_gid() == "leader"]
    plt.close(fig)


def test_the_legend_lists_the_classes_present_with_their_counts():
    plt = drawing.pyplot()
    names = ["Pedestrian", "Car", "Van", "Car"]
    boxes = np.array([_car(10 + 8 * i, 0) for i in range(4)])
    fig = drawing.detections_figure(np.zeros((0, 3)), boxes, names, [0.6, 0.7, 0.8, np.nan],
                                    ranges=VIEW)
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["Car (2)", "Pedestrian (1)", "Van (1)"]
    patches = legend.get_patches()
    from matplotlib.colors import to_hex
    assert [to_hex(p.get_facecolor()) for p in patches] == [
        drawing.CLASS_COLOURS["Car"], drawing.CLASS_COLOURS["Pedestrian"], drawing.OTHER_COLOUR]
    # A NaN score labels the box with its name alone.
    assert sorted(t.get_text() for t in _labels(fig)) == ["Car", "Car 0.70", "Pedestrian 0.60",
                                                          "Van 0.80"]
    plt.close(fig)


def test_the_scale_bar_is_ten_metres_on_the_screen_for_an_80_m_view():
    plt = drawing.pyplot()
    fig = drawing.detections_figure(np.zeros((0, 4)), np.zeros((0, 7)), [], [], ranges=VIEW,
                                    theme="dark")
    ax = fig.axes[0]
    (text,) = [t for t in ax.texts if t.get_gid() == "scale bar"]
    assert text.get_text() == "10 m"
    (bar,) = [line for line in ax.lines if line.get_gid() == "scale bar"]
    ends = bar.get_transform().transform(np.c_[bar.get_xdata(), bar.get_ydata()])
    metres = ax.transData.transform([[0.0, 30.0], [10.0, 30.0]])
    assert abs(ends[1, 0] - ends[0, 0]) == pytest.approx(abs(metres[1, 0] - metres[0, 0]),
                                                         rel=1e-6)
    # In the lower-left corner, inside the axes.
    box = ax.get_window_extent(fig.canvas.get_renderer())
    assert box.x0 < ends.min(axis=0)[0] < box.x0 + 0.1 * box.width
    assert box.y0 < ends[0, 1] < box.y0 + 0.1 * box.height
    plt.close(fig)


@pytest.mark.parametrize("span, length", [(80.0, 10.0), (30.0, 5.0), (7.0, 1.0), (0.3, 0.05),
                                          (1000.0, 200.0), (0.0, 1.0)])
def test_scale_length_is_a_round_fifth_of_the_view_or_less(span, length):
    assert drawing.scale_length(span) == pytest.approx(length)


@pytest.mark.parametrize("theme", ["light", "dark"])
def test_points_stand_out_from_the_ground_at_every_height(theme):
    plt = drawing.pyplot()
    # Three filled 3 m squares of points at the bottom, middle and top of z_range.
    grid = np.stack(np.meshgrid(np.arange(0, 3, 0.05), np.arange(0, 3, 0.05)), -1).reshape(-1, 2)
    patches = {(20.0, 20.0): -3.0, (35.0, 0.0): -1.0, (50.0, -20.0): 1.0}
    pts = np.vstack([np.c_[grid + [x, y], np.full(len(grid), z)] for (x, y), z in patches.items()])
    fig = drawing.detections_figure(pts, np.zeros((0, 7)), [], [], ranges=VIEW, theme=theme)
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())[..., :3] / 255.0
    height = rgba.shape[0]
    ax = fig.axes[0]

    def pixel(x, y):
        u, v = ax.transData.transform([[y, x]])[0]
        return rgba[height - 1 - int(v), int(u)]

    ground = pixel(60.0, 30.0)  # no point there
    from matplotlib.colors import to_rgb
    np.testing.assert_allclose(ground, to_rgb(drawing.THEMES[theme]["background"]), atol=1 / 255)
    for (x, y) in patches:
        assert _contrast(pixel(x + 1.5, y + 1.5), ground) > 2.9
    plt.close(fig)


def test_the_colour_bar_shows_the_real_heights_of_z_range():
    plt = drawing.pyplot()
    view = dict(VIEW, z_range=(-2.5, 1.5))
    fig = drawing.detections_figure(np.array([[10.0, 0.0, 0.0]]), np.zeros((0, 7)), [], [],
                                    ranges=view)
    (bar,) = [a for a in fig.axes if a.get_ylabel() == "height z (m)"]
    assert bar.get_ylim() == pytest.approx((-2.5, 1.5))
    plt.close(fig)


def test_an_empty_cloud_without_boxes_still_draws(tmp_path):
    plt = drawing.pyplot()
    for points in (np.zeros((0, 4)), np.zeros(0), []):
        out = drawing.detections_picture(points, np.zeros((0, 7)), [], [], tmp_path / "e.png")
        assert plt.imread(out).shape[0] > 100
    fig = drawing.detections_figure(np.zeros((0, 4)), [], [], [], theme="dark")
    assert not fig.legends and "no detections" in [t.get_text() for t in fig.texts]
    assert fig.axes[0].get_ylim() == pytest.approx((0.0, 70.0))  # ranges_from_points' default
    plt.close(fig)


def test_ranges_from_points_fit_the_bulk_of_the_cloud():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(0, 50, 1000), rng.uniform(-20, 20, 1000), np.full(1000, -1.0)]
    pts = np.vstack([pts, [[500.0, 300.0, 40.0]], [[np.nan, 0.0, 0.0]]])
    r = drawing.ranges_from_points(pts)
    assert r["x_range"] == pytest.approx((1.0, 49.0), abs=1.0)
    assert r["y_range"] == pytest.approx((-19.2, 19.2), abs=1.0)
    assert r["z_range"] == pytest.approx((-1.0, 0.0))  # at least 1 m wide
    assert drawing.ranges_from_points(np.zeros((0, 4))) == {
        "x_range": (0.0, 70.0), "y_range": (-40.0, 40.0), "z_range": (-3.0, 1.0)}


@pytest.mark.parametrize("theme", ["light", "dark"])
def test_class_colours_read_on_both_grounds(theme):
    ground = drawing.THEMES[theme]["background"]
    from matplotlib.colors import to_rgb
    for colour in [*drawing.CLASS_COLOURS.values(), drawing.OTHER_COLOUR]:
        assert _contrast(to_rgb(colour), to_rgb(ground)) >= 4.0, colour


def test_a_mismatch_of_boxes_names_and_scores_or_an_unknown_theme_is_refused():
    with pytest.raises(ValueError):
        drawing.detections_figure(np.zeros((0, 4)), np.zeros((2, 7)), ["Car"], [0.5, 0.6])
    with pytest.raises(ValueError, match="theme"):
        drawing.detections_figure(np.zeros((0, 4)), [], [], [], theme="sepia")


def test_draw_footprints_halo_and_returned_corners():
    plt, fig, ax = _axes()
    corners = drawing.draw_footprints(ax, [20.0], [3.0], [4.0], [2.0], [0.0], "#ff0000",
                                      lw=2.0, halo="white")
    np.testing.assert_allclose(corners, drawing.footprints([20.0], [3.0], [4.0], [2.0], [0.0]))
    assert all(line.get_linewidth() == 2.0 and line.get_path_effects() for line in ax.lines)
    plt.close(fig)


def test_the_module_imports_without_matplotlib():
    import subprocess
    import sys
    code = ("import sys; sys.modules['matplotlib'] = None; import yolo3d.drawing as d; "
            "print(d.ranges_from_points(d.np.zeros((0, 3)))['x_range'])")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == "(0.0, 70.0)", done.stderr


@pytest.mark.parametrize("span", [80.0, 200.0])
def test_a_lone_point_is_a_dot_of_several_pixels_however_wide_the_view(span):
    # At BEV_PIXEL cells a wide view has more cells than the picture pixels, and shrinking
    # drops most lone points; even at 80 m a 0.1 m cell is barely one pixel.
    plt = drawing.pyplot()
    rng = np.random.default_rng(1)
    view = {"x_range": (0.0, 0.88 * span), "y_range": (-span / 2, span / 2), "z_range": (-3.0, 1.0)}
    pts = np.c_[rng.uniform(0.1, 0.85, 30) * span, rng.uniform(-0.45, 0.45, 30) * span,
                np.full(30, -1.0)]
    fig = drawing.detections_figure(pts, np.zeros((0, 7)), [], [], ranges=view)
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)
    screen = fig.axes[0].transData.transform(pts[:, [1, 0]])
    for u, v in screen:
        row, col = rgba.shape[0] - 1 - int(v), int(u)
        window = rgba[row - 3:row + 4, col - 3:col + 4]
        assert (np.abs(window - 255).max(axis=-1) > 40).sum() >= 4
    plt.close(fig)
