"""Bird's-eye-view drawing, shared by `yolo3d show` (yolo3d.model.pictures) and
`yolo3d detect --show` (yolo3d.client.command): the raster of the points, seen from above, and
the boxes' footprints with a tick to their front; `detections_picture` puts them together into
a picture of one frame's detections meant to be read by people: points coloured by height with
a colour bar, labels that do not overlap, a legend of the classes with their counts and a scale
bar, on a light or a dark ground.

It sits beside the CLI, outside both packages, because the client may import nothing of
yolo3d.model; it imports only NumPy (matplotlib only in `pyplot`, when a picture is made), so
the torch-free client and a base install can use it.

Every axes drawn here reads like a map seen from above with the car looking up: the vertical
axis is x (forward up), the horizontal axis y with left of the car on the left (so it runs from
y_range[1] down to y_range[0]).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

BEV_PIXEL = 0.1  # m per pixel of the point raster

# Every colour has a contrast ratio of at least 4 (WCAG relative luminance) against both themes'
# grounds, so a box and its label read on either; the old orange (2.6 on white) and purple (2.7
# on near-black) did not, nor quite the blue on black.
CLASS_COLOURS = {"Car": "#e6194b", "Pedestrian": "#5673dc", "Cyclist": "#cc5a0a"}
OTHER_COLOUR = "#bb43e0"

# Each theme's ground, ink, and the part of a colour map its points use. The part is cut so
# that even the lowest and the highest points keep a contrast ratio of 3 (the WCAG figure for
# graphics) against the ground: viridis' dark purple end would vanish on near-black, its
# yellow-green end on white.
THEMES = {
    "light": {"background": "#ffffff", "foreground": "#222222",
              "cmap": ("viridis", 0.0, 0.6)},
    "dark": {"background": "#111111", "foreground": "#e8e8e8",
             "cmap": ("viridis", 0.35, 1.0)},
}

_DEFAULT_RANGES = {"x_range": (0.0, 70.0), "y_range": (-40.0, 40.0), "z_range": (-3.0, 1.0)}

# A footprint's corners in the box's own frame (x along l, y along w), in the order of
# yolo3d.model.geometry's box corners: front-left, rear-left, rear-right, front-right.
_UNIT_FOOTPRINT = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])


def pyplot():
    """matplotlib.pyplot on the Agg backend: the pictures are files, no display is needed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def bev_raster(points: np.ndarray, x_range: tuple[float, float], y_range: tuple[float, float],
               z_range: tuple[float, float], pixel: float = BEV_PIXEL) -> np.ndarray:
    """points (N, >=3) LiDAR frame -> (H, W) float64 image, H = (x span) / pixel, W = (y span) /
    pixel: the highest point of each pixel, its z scaled to 0..1 over z_range (NaN where a pixel
    holds no point; non-finite points and points outside the ranges are left out). Row 0 is the
    far end (max x), column 0 the left (max y)."""
    (x0, x1), (y0, y1), (z0, z1) = x_range, y_range, z_range
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.isfinite(pts[:, :3]).all(axis=1)]
    h = max(int(round((x1 - x0) / pixel)), 1)
    w = max(int(round((y1 - y0) / pixel)), 1)
    # floor, not a cast: a cast truncates toward zero, which would put a point up to one pixel
    # beyond the far (or left) edge into row (column) 0 instead of leaving it out.
    row = np.floor((x1 - pts[:, 0]) / pixel).astype(np.int64)
    col = np.floor((y1 - pts[:, 1]) / pixel).astype(np.int64)
    ok = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    z = np.clip((pts[ok, 2] - z0) / max(z1 - z0, 1e-6), 0.0, 1.0)
    img = np.full(h * w, -np.inf)
    np.maximum.at(img, row[ok] * w + col[ok], z)
    img[np.isinf(img)] = np.nan
    return img.reshape(h, w)


def draw_bev_points(ax, points: np.ndarray, x_range: tuple[float, float],
                    y_range: tuple[float, float], z_range: tuple[float, float], *,
                    cmap, vmin: float, vmax: float, background: str,
                    title: str | None = None, pixel: float = BEV_PIXEL):
    """Draw the `bev_raster` of points (N, >=3) onto a matplotlib axes and fit the axes to the
    view: its limits are the x/y ranges (boxes drawn afterwards do not widen them), labelled,
    1 m the same length on both axes. cmap (a name or a Colormap), vmin, vmax colour the 0..1
    heights; pixel is the raster's cell in m. Returns the matplotlib AxesImage of the raster."""
    (x0, x1), (y0, y1) = x_range, y_range
    ax.set_facecolor(background)
    image = ax.imshow(bev_raster(points, x_range, y_range, z_range, pixel=pixel), cmap=cmap,
                      vmin=vmin, vmax=vmax, interpolation="nearest", extent=(y1, y0, x0, x1))
    ax.set_xlim(y1, y0)
    ax.set_ylim(x0, x1)
    ax.set_xlabel("y (m, left +)")
    ax.set_ylabel("x (m, forward)")
    ax.set_aspect("equal")
    if title:
        ax.set_title(title, fontsize=9)
    return image


def footprints(x: np.ndarray, y: np.ndarray, l: np.ndarray, w: np.ndarray, yaw: np.ndarray
               ) -> np.ndarray:
    """Boxes in the LiDAR frame -> their footprints (M, 4, 2) x, y.

    x, y (M,) the centre; l (M,) along the heading, w (M,) across it; yaw (M,) counter-clockwise
    about z from +x. Corners front-left, rear-left, rear-right, front-right, the order of
    yolo3d.model.geometry's corners (counter-clockwise seen from above)."""
    x, y, l, w, yaw = (np.asarray(v, dtype=np.float64).reshape(-1) for v in (x, y, l, w, yaw))
    local = _UNIT_FOOTPRINT[None] * np.stack([l, w], axis=1)[:, None, :]  # (M, 4, 2)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([local[..., 0] * c - local[..., 1] * s + x[:, None],
                     local[..., 0] * s + local[..., 1] * c + y[:, None]], axis=-1)


def draw_footprints(ax, x: np.ndarray, y: np.ndarray, l: np.ndarray, w: np.ndarray,
                    yaw: np.ndarray, colour: str | Sequence[str],
                    labels: Sequence[str] | None = None, *, lw: float = 1.2,
                    halo: str | None = None) -> np.ndarray:
    """Draw M boxes (x, y, l, w, yaw each (M,), as `footprints` takes them) onto an axes of
    `draw_bev_points`: each its rotated outline and a tick from the centre to the middle of its
    front edge, so a box facing the wrong way shows, and its label (M strings; "" for none)
    above its top corner. colour: one for all boxes, or M of them; lw the line width; halo, a
    colour (the ground's) drawn wider under each line so it stands out of the points, or None.
    Returns the footprints (M, 4, 2) x, y that were drawn."""
    corners = footprints(x, y, l, w, yaw)
    colours = [colour] * len(corners) if isinstance(colour, str) else list(colour)
    effects = None
    if halo is not None:
        from matplotlib import patheffects

        effects = [patheffects.Stroke(linewidth=lw + 2.0, foreground=halo, alpha=0.85),
                   patheffects.Normal()]
    for i, c in enumerate(corners):
        ring = np.vstack([c, c[:1]])
        ax.plot(ring[:, 1], ring[:, 0], color=colours[i], lw=lw, path_effects=effects)
        centre, front = c.mean(axis=0), (c[0] + c[3]) / 2
        ax.plot([centre[1], front[1]], [centre[0], front[0]], color=colours[i], lw=lw,
                path_effects=effects)
        if labels is not None and labels[i]:
            ax.text(c[:, 1].max(), c[:, 0].max() + 0.8, labels[i], color=colours[i],
                    fontsize=6, ha="left", va="bottom", clip_on=True)
    return corners


def ranges_from_points(points: np.ndarray) -> dict[str, tuple[float, float]]:
    """points (N, >=3) LiDAR frame -> a view around the bulk of the cloud: {"x_range": (lo, hi),
    "y_range": (lo, hi), "z_range": (lo, hi)}, each the 2nd..98th percentile of its coordinate
    and at least 1 m wide, so a few stray far points do not shrink the rest to a speck. A cloud
    without a finite point gets KITTI's usual view, x 0..70, y -40..40, z -3..1."""
    pts = _as_points(points)
    xyz = pts[np.isfinite(pts[:, :3]).all(axis=1), :3]
    if len(xyz) == 0:
        return dict(_DEFAULT_RANGES)
    lo, hi = np.percentile(xyz, 2, axis=0), np.percentile(xyz, 98, axis=0)
    return {k: (float(lo[i]), float(max(hi[i], lo[i] + 1.0)))
            for i, k in enumerate(("x_range", "y_range", "z_range"))}


def theme_colormap(theme: str = "light"):
    """A theme's name ("light", "dark") -> the matplotlib Colormap its points are drawn with,
    mapping heights scaled to 0..1 (as `bev_raster` gives them) to the theme's cut of its map."""
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    name, lo, hi = _theme(theme)["cmap"]
    return ListedColormap(colormaps[name](np.linspace(lo, hi, 256)), name=f"{name}_{theme}")


def class_colour(name: str) -> str:
    """A class name -> its colour (CLASS_COLOURS, else OTHER_COLOUR), a "#rrggbb" string."""
    return CLASS_COLOURS.get(str(name), OTHER_COLOUR)


def scale_length(span: float) -> float:
    """A view's width in m -> the scale bar's length in m: the largest 1, 2 or 5 times a power
    of ten that is at most a fifth of the width (1 for a width that is not a positive number)."""
    target = float(span) / 5.0
    if not (math.isfinite(target) and target > 0):
        return 1.0
    decade = 10.0 ** math.floor(math.log10(target))
    return next(m * decade for m in (5.0, 2.0, 1.0) if m * decade <= target * (1 + 1e-9))


def detections_figure(points: np.ndarray, boxes: np.ndarray, names: Sequence[str],
                      scores: np.ndarray, ranges: dict[str, tuple[float, float]] | None = None,
                      title: str | None = None, theme: str = "light", *, width: float = 8.0,
                      dpi: float = 120.0):
    """One frame's detections seen from above, as a matplotlib Figure (the caller saves and
    closes it; `detections_picture` does both).

    points (N, >=3) LiDAR frame (x forward, y left, z up; a column 3 of reflectance is not
    used), coloured by the height of the highest point of each cell, with a colour bar of the
    real z over z_range. boxes (M, 7) x, y, z, l, w, h, yaw (counter-clockwise about z from +x),
    names (M,) class names, scores (M,) 0..1 (NaN: the label is the name alone). ranges: the
    view, {"x_range": (lo, hi), "y_range": ..., "z_range": ...}; None fits it to the cloud
    (`ranges_from_points`). theme: "light" (white ground) or "dark" (near-black ground). width
    (inches) and dpi size the figure; its height follows the view's shape.

    Each box is its footprint in its class's colour with a tick to its front, labelled
    "Car 0.87" where no other label is (`place_labels`); a legend lists the classes present
    with their counts, and a scale bar sits in the lower-left corner. The artists carry gids
    for a reader (tests): "label", "leader", "scale bar"; the colour bar's axes is the one
    whose y label is "height z (m)"."""
    plt = pyplot()
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.patches import Patch

    style = _theme(theme)
    bg, fg = style["background"], style["foreground"]
    pts = _as_points(points)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    names = [str(n) for n in names]
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if not len(names) == len(scores) == len(boxes):
        raise ValueError(f"{len(boxes)} boxes, {len(names)} names and {len(scores)} scores")
    ranges = ranges or ranges_from_points(pts)
    (x0, x1), (y0, y1), (z0, z1) = ranges["x_range"], ranges["y_range"], ranges["z_range"]

    # The layout is fixed here, in inches, not left to tight or constrained layout: the labels
    # are placed in display coordinates, so the axes must not move or resize once they are.
    left, right, bottom, top = 0.72, 1.05, 0.8, (0.42 if title else 0.18)
    aw = width - left - right
    ah = aw * (x1 - x0) / max(y1 - y0, 1e-9)
    if ah > 1.5 * width:  # a long narrow view: cap the height, narrow the axes instead
        ah = 1.5 * width
        aw = ah * (y1 - y0) / max(x1 - x0, 1e-9)
        width = aw + left + right
    height = ah + bottom + top
    fig = plt.figure(figsize=(width, height), dpi=dpi, facecolor=bg)
    ax = fig.add_axes((left / width, bottom / height, aw / width, ah / height))
    cax = fig.add_axes(((left + aw + 0.14) / width, bottom / height, 0.16 / width, ah / height))

    # A cell of about two screen pixels: at BEV_PIXEL a wide view has more cells than the
    # picture has pixels, and nearest-neighbour shrinking then drops most of the sparse points.
    cell = max(BEV_PIXEL, 2.0 * (y1 - y0) / (aw * dpi))
    cmap = theme_colormap(theme)
    draw_bev_points(ax, pts, (x0, x1), (y0, y1), (z0, z1), cmap=cmap, vmin=0.0, vmax=1.0,
                    background=bg, pixel=cell)
    if title:
        ax.set_title(title, fontsize=10, color=fg)
    ax.tick_params(colors=fg, labelsize=8)
    ax.xaxis.label.set_color(fg)
    ax.yaxis.label.set_color(fg)
    for spine in ax.spines.values():
        spine.set_color(fg)

    bar = fig.colorbar(ScalarMappable(Normalize(z0, z1), cmap), cax=cax)
    bar.set_label("height z (m)", color=fg, fontsize=9)
    bar.ax.tick_params(colors=fg, labelsize=8)
    bar.outline.set_edgecolor(fg)

    colours = [class_colour(n) for n in names]
    corners = draw_footprints(ax, boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4],
                              boxes[:, 6], colours, None, lw=1.4, halo=bg)

    counts: dict[str, int] = {}
    for n in names:
        counts[n] = counts.get(n, 0) + 1
    present = [c for c in CLASS_COLOURS if c in counts] + sorted(set(counts) - set(CLASS_COLOURS))
    centre = (left + aw / 2) / width
    if present:
        fig.legend(handles=[Patch(facecolor=class_colour(c), edgecolor=class_colour(c),
                                  label=f"{c} ({counts[c]})") for c in present],
                   loc="lower center", bbox_to_anchor=(centre, 0.0), ncol=min(len(present), 6),
                   frameon=False, labelcolor=fg, fontsize=8.5, handlelength=1.1,
                   columnspacing=1.4, borderaxespad=0.3)
    else:
        fig.text(centre, 0.08 / height, "no detections", ha="center", va="bottom", color=fg,
                 fontsize=8.5)

    renderer = fig.canvas.get_renderer()
    ax.apply_aspect()
    scale = _draw_scale_bar(ax, y1 - y0, fg, bg, renderer)
    # The most confident labels choose their places first.
    order = np.argsort(-np.nan_to_num(scores, nan=-1.0), kind="stable")
    texts = [f"{n} {s:.2f}" if np.isfinite(s) else n for n, s in zip(names, scores)]
    place_labels(ax, corners, texts, colours, order=order, background=bg, renderer=renderer,
                 obstacles=[scale.get_window_extent(renderer)])
    return fig


def detections_picture(points: np.ndarray, boxes: np.ndarray, names: Sequence[str],
                       scores: np.ndarray, out,
                       ranges: dict[str, tuple[float, float]] | None = None,
                       title: str | None = None, theme: str = "light") -> Path:
    """Write `detections_figure` of points (N, >=3), boxes (M, 7), names (M,) and scores (M,)
    as a PNG at out (its folder is made) and return out as a Path; see `detections_figure` for
    ranges, title and theme."""
    plt = pyplot()
    fig = detections_figure(points, boxes, names, scores, ranges, title, theme)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, dpi=fig.dpi, facecolor=fig.get_facecolor())
    finally:
        plt.close(fig)
    return out


# Where a label may go, in the order it is tried: above the box, right, below, left, then the
# corners; (dx, dy) in display coordinates (y up).
_DIRECTIONS = ((0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (-1, 1), (1, -1), (-1, -1))
# How far beyond the box each ring of places lies, in label heights; past the first ring a
# thin leader line ties the label to its box.
_RINGS = (0.0, 0.9, 2.0, 3.5, 5.5, 8.0, 11.0)


def place_labels(ax, corners: np.ndarray, texts: Sequence[str], colours: Sequence[str], *,
                 order: Sequence[int] | None = None, fontsize: float = 7.5,
                 background: str = "white", renderer=None, obstacles: Sequence = ()) -> list:
    """Label M footprints drawn on an axes of `draw_bev_points` so no two labels overlap.

    corners (M, 4, 2) x, y (as `footprints` returns them), texts (M,) ("" for none), colours
    (M,); order: the order the labels choose their places in (default 0..M-1). Each label tries
    places around its box's extent on the screen, ring by ring outwards, and takes the first
    ring's best place that overlaps no earlier label nor an obstacle (matplotlib Bboxes in
    display coordinates, e.g. a scale bar), preferring places inside the axes and off other
    boxes; from the second ring on a leader line joins it to the box. A label whose box centre
    is outside the view is not drawn. The figure's layout must be final: the places are worked
    out in display coordinates. Returns (M,) the Text artists (None where none was drawn)."""
    if renderer is None:
        renderer = ax.figure.canvas.get_renderer()
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    m = len(corners)
    order = range(m) if order is None else [int(i) for i in order]
    to_data = ax.transData.inverted().transform
    view = ax.get_window_extent(renderer)
    view = np.array([view.x0, view.y0, view.x1, view.y1])
    # The axes plot (y, x): horizontal is y, vertical is x.
    screen = ax.transData.transform(corners[..., ::-1].reshape(-1, 2)).reshape(-1, 4, 2)
    feet = np.concatenate([screen.min(axis=1), screen.max(axis=1)], axis=1)  # (M, 4) x0 y0 x1 y1
    px = ax.figure.dpi / 72.0
    pad = 0.15 * fontsize * px  # the text's background patch reaches this far past the text
    gap = 0.3 * fontsize * px
    taken = [np.array([b.x0, b.y0, b.x1, b.y1]) for b in obstacles]
    drawn: list = [None] * m
    for i in order:
        centre = feet[i].reshape(2, 2).mean(axis=0)
        if not texts[i] or not _inside(centre, view):
            continue
        text = ax.text(0.0, 0.0, texts[i], color=colours[i], fontsize=fontsize, ha="left",
                       va="bottom", zorder=6, clip_on=True, gid="label",
                       bbox=dict(boxstyle="square,pad=0.15", fc=background, ec="none",
                                 alpha=0.78))
        extent = text.get_window_extent(renderer)
        tw, th = extent.width, extent.height
        best, fallback = None, None
        for ring, reach in enumerate(_RINGS):
            for k, (dx, dy) in enumerate(_DIRECTIONS):
                box = _label_box(feet[i], dx, dy, gap + reach * th, tw, th)
                grown = box + np.array([-pad, -pad, pad, pad])
                clash = sum(_overlap(grown, t) for t in taken)
                if clash > 0:
                    if fallback is None or clash < fallback[0]:
                        fallback = (clash, box, ring)
                    continue
                others = [f for j, f in enumerate(feet) if j != i]
                # Covering another box costs more than a few rings' walk: a leader line reads
                # better than a label over someone else's box.
                cost = (10.0 * ring + 0.1 * k + 100.0 * (not _contains(view, box))
                        + 35.0 * sum(_overlap(box, f) > 0 for f in others))
                if ring > 0:
                    leader = _leader(feet[i], box, pad)
                    cost += (30.0 * sum(_crosses(*leader, t) for t in taken)
                             + 8.0 * sum(_crosses(*leader, f) for f in others))
                if best is None or cost < best[0]:
                    best = (cost, box, ring)
            if best is not None and best[0] < 10.0 * (ring + 1):
                break  # a clean place in this ring: any further one costs more
        # With every place taken (a crowd far denser than a frame holds) the least-overlapping
        # one is used rather than leaving the box unnamed.
        _, box, ring = best if best is not None else fallback
        text.set_position(to_data(box[:2]))
        taken.append(box + np.array([-pad, -pad, pad, pad]))
        if ring > 0:
            line = to_data(np.array(_leader(feet[i], box, pad)[::-1]))
            ax.plot(line[:, 0], line[:, 1], color=colours[i], lw=0.6, alpha=0.9, zorder=5,
                    gid="leader")
        drawn[i] = text
    return drawn


def _label_box(foot: np.ndarray, dx: int, dy: int, reach: float, tw: float, th: float
               ) -> np.ndarray:
    """A box's screen extent foot (4,) x0 y0 x1 y1, a direction (dx, dy) each -1, 0 or 1, a
    distance beyond the extent and a label's width and height (pixels) -> the label's extent
    (4,) x0 y0 x1 y1, set off from the box that way and centred on it across the direction."""
    def span(lo, hi, d, size):
        if d > 0:
            return hi + reach, hi + reach + size
        if d < 0:
            return lo - reach - size, lo - reach
        mid = (lo + hi) / 2
        return mid - size / 2, mid + size / 2

    (bx0, bx1), (by0, by1) = span(foot[0], foot[2], dx, tw), span(foot[1], foot[3], dy, th)
    return np.array([bx0, by0, bx1, by1])


def _leader(foot: np.ndarray, box: np.ndarray, pad: float) -> tuple[np.ndarray, np.ndarray]:
    """A box's screen extent foot (4,) and its label's box (4,), both x0 y0 x1 y1, and the
    label patch's pad -> the leader line's ends (2,) each: the point of the box's extent nearest
    the label's centre, and the point of the label's patch nearest that."""
    tip = np.clip(box.reshape(2, 2).mean(axis=0), foot[:2], foot[2:])
    return tip, np.clip(tip, box[:2] - pad, box[2:] + pad)


def _crosses(p: np.ndarray, q: np.ndarray, rect: np.ndarray) -> bool:
    """Whether the segment p..q ((2,) each) passes through the inside of rect (4,) x0 y0 x1 y1
    (Liang-Barsky clipping; merely touching an edge does not count)."""
    lo, hi = 0.0, 1.0
    d = q - p
    for axis in (0, 1):
        if abs(d[axis]) < 1e-12:
            if not rect[axis] < p[axis] < rect[axis + 2]:
                return False
            continue
        t0, t1 = sorted(((rect[axis] - p[axis]) / d[axis], (rect[axis + 2] - p[axis]) / d[axis]))
        lo, hi = max(lo, t0), min(hi, t1)
    return hi - lo > 1e-9


def _overlap(a: np.ndarray, b: np.ndarray) -> float:
    """Two extents (4,) x0 y0 x1 y1 -> the area they share (0 when apart)."""
    return max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))


def _contains(outer: np.ndarray, inner: np.ndarray) -> bool:
    """Whether extent inner (4,) lies wholly within extent outer (4,), both x0 y0 x1 y1."""
    return bool(inner[0] >= outer[0] and inner[1] >= outer[1] and inner[2] <= outer[2]
                and inner[3] <= outer[3])


def _inside(point: np.ndarray, extent: np.ndarray) -> bool:
    """Whether point (2,) lies within extent (4,) x0 y0 x1 y1."""
    return bool(extent[0] <= point[0] <= extent[2] and extent[1] <= point[1] <= extent[3])


def _draw_scale_bar(ax, span: float, foreground: str, background: str, renderer):
    """A scale bar of `scale_length(span)` m (span: the view's width in m) in the lower-left
    corner of an axes of `draw_bev_points`: a bar with end ticks under its length ("10 m"), on a
    patch of the ground's colour so it reads over points on either theme. Returns the patch."""
    from matplotlib.patches import FancyBboxPatch

    length = scale_length(span)
    box = ax.get_window_extent(renderer)
    pt_w, pt_h = ax.figure.dpi / 72.0 / box.width, ax.figure.dpi / 72.0 / box.height
    frac = length / span
    bx, by = 12 * pt_w, 10 * pt_h  # the bar's left end, axes fraction
    patch = FancyBboxPatch((bx - 5 * pt_w, by - 5 * pt_h), frac + 10 * pt_w, 22 * pt_h,
                           boxstyle="round,pad=0,rounding_size=0.008", transform=ax.transAxes,
                           fc=background, ec=foreground, lw=0.5, alpha=0.85, zorder=7,
                           gid="scale bar")
    ax.add_patch(patch)
    ax.plot([bx, bx + frac], [by, by], transform=ax.transAxes, color=foreground, lw=2.2,
            solid_capstyle="butt", marker="|", markersize=6, markeredgewidth=1.2, zorder=8,
            gid="scale bar")
    ax.text(bx + frac / 2, by + 4 * pt_h, f"{length:g} m", transform=ax.transAxes, ha="center",
            va="bottom", color=foreground, fontsize=8, zorder=8, gid="scale bar")
    return patch


def _theme(theme: str) -> dict:
    """A theme's name -> its THEMES entry; any other name is a ValueError."""
    try:
        return THEMES[theme]
    except KeyError:
        raise ValueError(f"theme must be one of {sorted(THEMES)}, not {theme!r}") from None


def _as_points(points) -> np.ndarray:
    """points (N, >=3), or an empty array of any shape -> a float64 array (N, >=3)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.size == 0:
        return np.zeros((0, max(pts.shape[-1] if pts.ndim == 2 else 3, 3)))
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (N, >=3), not {pts.shape}")
    return pts
