"""Bird's-eye-view drawing, shared by `yolo3d show` (yolo3d.model.pictures) and
`yolo3d detect --show` (yolo3d.client.command): the raster of the points, seen from above, and
the boxes' footprints with a tick to their front.

It sits beside the CLI, outside both packages, because the client may import nothing of
yolo3d.model; it imports only NumPy (matplotlib only in `pyplot`, when a picture is made), so
the torch-free client and a base install can use it.

Every axes drawn here reads like a map seen from above with the car looking up: the vertical
axis is x (forward up), the horizontal axis y with left of the car on the left (so it runs from
y_range[1] down to y_range[0]).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

BEV_PIXEL = 0.1  # m per pixel of the point raster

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
                    cmap: str, vmin: float, vmax: float, background: str,
                    title: str | None = None) -> None:
    """Draw the `bev_raster` of points (N, >=3) onto a matplotlib axes and fit the axes to the
    view: its limits are the x/y ranges (boxes drawn afterwards do not widen them), labelled,
    1 m the same length on both axes. cmap, vmin, vmax colour the 0..1 heights."""
    (x0, x1), (y0, y1) = x_range, y_range
    ax.set_facecolor(background)
    ax.imshow(bev_raster(points, x_range, y_range, z_range), cmap=cmap, vmin=vmin, vmax=vmax,
              interpolation="nearest", extent=(y1, y0, x0, x1))
    ax.set_xlim(y1, y0)
    ax.set_ylim(x0, x1)
    ax.set_xlabel("y (m, left +)")
    ax.set_ylabel("x (m, forward)")
    ax.set_aspect("equal")
    if title:
        ax.set_title(title, fontsize=9)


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
                    labels: Sequence[str] | None = None) -> None:
    """Draw M boxes (x, y, l, w, yaw each (M,), as `footprints` takes them) onto an axes of
    `draw_bev_points`: each its rotated outline and a tick from the centre to the middle of its
    front edge, so a box facing the wrong way shows, and its label (M strings; "" for none)
    above its top corner. colour: one for all boxes, or M of them."""
    corners = footprints(x, y, l, w, yaw)
    colours = [colour] * len(corners) if isinstance(colour, str) else list(colour)
    for i, c in enumerate(corners):
        ring = np.vstack([c, c[:1]])
        ax.plot(ring[:, 1], ring[:, 0], color=colours[i], lw=1.2)
        centre, front = c.mean(axis=0), (c[0] + c[3]) / 2
        ax.plot([centre[1], front[1]], [centre[0], front[0]], color=colours[i], lw=1.2)
        if labels is not None and labels[i]:
            ax.text(c[:, 1].max(), c[:, 0].max() + 0.8, labels[i], color=colours[i],
                    fontsize=6, ha="left", va="bottom", clip_on=True)
