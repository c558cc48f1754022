"""Exact box overlaps (NumPy only, vectorized over box pairs).

Three families, each as a matrix form `(N, ...) x (M, ...) -> (N, M)` and an element-wise
"pairs" form `(P, ...) x (P, ...) -> (P,)` (the evaluation batches sparse pairs of many frames):

- Axis-aligned image boxes `(N, 4)`: left, top, right, bottom in pixels. IoU exactly as the
  KITTI devkit computes it (no +1 pixel; 0 when the boxes do not overlap with positive width
  and height), and the intersection over the first box's own area (DontCare regions).
- Rotated rectangles in a generic 2D frame `(N, 5)`: centre u, v, length, width, angle
  (radians, counter-clockwise from +u to the length axis). The intersection is the exact area
  of the clipped convex polygon (Sutherland-Hodgman over the 4 edges of the second rectangle,
  batched over all pairs); negative lengths or widths are taken by absolute value.
- KITTI camera boxes `(N, 7)`: x, y, z of the bottom centre (rectified camera frame), h, w, l,
  rotation_y; i.e. `Labels.location`, `Labels.dimensions`, `Labels.rotation_y` side by side
  (see `camera_boxes`). The bird's-eye view is the camera x-z plane; the box spans
  y - h .. y vertically (y points down). LiDAR boxes `(N, 7)`: x, y, z (centre), l, w, h, yaw,
  as in `model.geometry`.
"""
from __future__ import annotations

import numpy as np

# ---- axis-aligned image boxes --------------------------------------------------------------


def _as_boxes(a, cols: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1 and a.size == 0:
        a = a.reshape(0, cols)
    if a.ndim != 2 or a.shape[1] != cols:
        raise ValueError(f"{name} must be ({'N'}, {cols}), got shape {a.shape}")
    return a


def _intersection_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Broadcasting core: a (..., 4), b (..., 4) -> intersection area (...,), 0 where the
    overlap has no positive width and height (as the devkit)."""
    w = np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0])
    h = np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1])
    return np.where((w > 0) & (h > 0), w * h, 0.0)


def _area_2d(a: np.ndarray) -> np.ndarray:
    return (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den, 0 where num is 0 (no overlap) or den is not positive (degenerate boxes), and
    at most 1 (an overlap of a box with itself can round a hair above its own area)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.minimum(num / den, 1.0)
    return np.where((num > 0) & (den > 0), out, 0.0)


def iou_2d_pairs(a, b) -> np.ndarray:
    """Element-wise IoU of image boxes. a, b: (P, 4) float64 left, top, right, bottom -> (P,).

    Same arithmetic as the devkit: inter / (area_a + area_b - inter)."""
    a, b = _as_boxes(a, 4, "a"), _as_boxes(b, 4, "b")
    inter = _intersection_2d(a, b)
    return _ratio(inter, _area_2d(a) + _area_2d(b) - inter)


def iou_2d(a, b) -> np.ndarray:
    """IoU matrix of image boxes. a: (N, 4), b: (M, 4) float64 -> (N, M)."""
    a, b = _as_boxes(a, 4, "a"), _as_boxes(b, 4, "b")
    inter = _intersection_2d(a[:, None, :], b[None, :, :])
    union = _area_2d(a)[:, None] + _area_2d(b)[None, :] - inter
    return _ratio(inter, union)


def intersection_over_first_2d_pairs(a, b) -> np.ndarray:
    """Element-wise intersection / area of a. a, b: (P, 4) -> (P,). The devkit's criterion for a
    detection a inside a DontCare region b."""
    a, b = _as_boxes(a, 4, "a"), _as_boxes(b, 4, "b")
    return _ratio(_intersection_2d(a, b), _area_2d(a))


def intersection_over_first_2d(a, b) -> np.ndarray:
    """Matrix of intersection / area of a[i]. a: (N, 4), b: (M, 4) -> (N, M)."""
    a, b = _as_boxes(a, 4, "a"), _as_boxes(b, 4, "b")
    inter = _intersection_2d(a[:, None, :], b[None, :, :])
    return _ratio(inter, np.broadcast_to(_area_2d(a)[:, None], inter.shape))


# ---- rotated rectangles in a 2D frame ----------------------------------------------------


def rect_corners(boxes) -> np.ndarray:
    """Rotated rectangles (N, 5) u, v, l, w, angle -> corners (N, 4, 2), counter-clockwise."""
    boxes = _as_boxes(boxes, 5, "boxes")
    hl = np.abs(boxes[:, 2]) / 2
    hw = np.abs(boxes[:, 3]) / 2
    # front-left, rear-left, rear-right, front-right: counter-clockwise for l, w >= 0.
    lx = np.stack([hl, -hl, -hl, hl], axis=1)
    wy = np.stack([hw, hw, -hw, -hw], axis=1)
    c = np.cos(boxes[:, 4])[:, None]
    s = np.sin(boxes[:, 4])[:, None]
    u = boxes[:, 0:1] + c * lx - s * wy
    v = boxes[:, 1:2] + s * lx + c * wy
    return np.stack([u, v], axis=-1)


def _clip_convex(poly: np.ndarray, count: np.ndarray, p0: np.ndarray, p1: np.ndarray):
    """One Sutherland-Hodgman step: keep the part of each polygon left of the line p0 -> p1.

    poly (P, C, 2) vertices (only the first count (P,) per row are valid), p0, p1 (P, 2).
    Returns (poly (P, C', 2), count (P,)). A vertex on the line counts as inside, so coincident
    edges (identical or touching boxes) produce no spurious intersection points."""
    n_rows, cap = poly.shape[:2]
    j = np.arange(cap)
    valid = j[None, :] < count[:, None]
    edge = p1 - p0
    rel = poly - p0[:, None, :]
    d = edge[:, None, 0] * rel[..., 1] - edge[:, None, 1] * rel[..., 0]  # (P, C) > 0: left
    nxt = np.where(j[None, :] + 1 < count[:, None], j[None, :] + 1, 0)
    d_next = np.take_along_axis(d, nxt, axis=1)
    q_next = np.take_along_axis(poly, nxt[..., None], axis=1)
    inside, inside_next = d >= 0, d_next >= 0
    crosses = valid & (inside != inside_next)
    # d and d_next have opposite signs where the edge crosses, so t lies in [0, 1]: no blow-up
    # for edges almost parallel to the clip line.
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, d / (d - d_next), 0.0)
    cut = poly + t[..., None] * (q_next - poly)
    # Output order per input vertex: the vertex itself (if inside), then the crossing point.
    cand = np.stack([poly, cut], axis=2).reshape(n_rows, 2 * cap, 2)
    keep = np.stack([valid & inside, crosses], axis=2).reshape(n_rows, 2 * cap)
    new_count = keep.sum(axis=1)
    new_cap = max(int(new_count.max(initial=0)), 1)
    slot = np.cumsum(keep, axis=1) - 1
    out = np.zeros((n_rows, new_cap, 2))
    rows, cols = np.nonzero(keep)
    out[rows, slot[rows, cols]] = cand[rows, cols]
    return out, new_count


def _polygon_area(poly: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Shoelace area of polygons poly (P, C, 2) with count (P,) valid vertices -> (P,) >= 0."""
    cap = poly.shape[1]
    j = np.arange(cap)
    valid = j[None, :] < count[:, None]
    # Pad the unused slots with the first vertex: their shoelace terms then vanish and the
    # wrap-around term closes the polygon.
    filled = np.where(valid[..., None], poly, poly[:, :1, :])
    # Relative to the first vertex: the area is the same, but the products stay the size of
    # the polygon, not of its distance from the origin (far boxes would lose their digits).
    filled = filled - filled[:, :1, :]
    x, y = filled[..., 0], filled[..., 1]
    cross = x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y
    return np.abs(cross.sum(axis=1)) / 2


def within_reach(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotated rectangles a (..., 5), b (..., 5) broadcast -> (...) bool: their circumscribed
    circles overlap. Rectangles out of reach cannot intersect, so callers test only the rest."""
    ra = np.hypot(a[..., 2], a[..., 3]) / 2
    rb = np.hypot(b[..., 2], b[..., 3]) / 2
    return np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]) < ra + rb


def rect_intersection_area_pairs(a, b) -> np.ndarray:
    """Element-wise exact intersection area of rotated rectangles. a, b: (P, 5) -> (P,)."""
    a, b = _as_boxes(a, 5, "a"), _as_boxes(b, 5, "b")
    if len(a) != len(b):
        raise ValueError(f"pairs need as many boxes in a as in b, got {len(a)} and {len(b)}")
    out = np.zeros(len(a))
    # Rectangles whose circumscribed circles are apart cannot overlap: skip their clipping.
    near = within_reach(a, b)
    near &= (a[:, 2] != 0) & (a[:, 3] != 0) & (b[:, 2] != 0) & (b[:, 3] != 0)
    idx = np.flatnonzero(near)
    if idx.size == 0:
        return out
    poly = rect_corners(a[idx])
    clip = rect_corners(b[idx])
    count = np.full(idx.size, 4)
    for k in range(4):
        poly, count = _clip_convex(poly, count, clip[:, k], clip[:, (k + 1) % 4])
    out[idx] = _polygon_area(poly, count)
    return out


def _pairs_of(n: int, m: int):
    return np.repeat(np.arange(n), m), np.tile(np.arange(m), n)


def rect_intersection_area(a, b) -> np.ndarray:
    """Matrix of exact intersection areas of rotated rectangles. a (N, 5), b (M, 5) -> (N, M)."""
    a, b = _as_boxes(a, 5, "a"), _as_boxes(b, 5, "b")
    ia, ib = _pairs_of(len(a), len(b))
    return rect_intersection_area_pairs(a[ia], b[ib]).reshape(len(a), len(b))


def _rect_area(boxes: np.ndarray) -> np.ndarray:
    return np.abs(boxes[..., 2] * boxes[..., 3])


def rect_iou_pairs(a, b) -> np.ndarray:
    """Element-wise IoU of rotated rectangles. a, b: (P, 5) -> (P,)."""
    a, b = _as_boxes(a, 5, "a"), _as_boxes(b, 5, "b")
    inter = rect_intersection_area_pairs(a, b)
    return _ratio(inter, _rect_area(a) + _rect_area(b) - inter)


def rect_iou(a, b) -> np.ndarray:
    """IoU matrix of rotated rectangles. a: (N, 5), b: (M, 5) float64 -> (N, M)."""
    a, b = _as_boxes(a, 5, "a"), _as_boxes(b, 5, "b")
    inter = rect_intersection_area(a, b)
    return _ratio(inter, _rect_area(a)[:, None] + _rect_area(b)[None, :] - inter)


# ---- KITTI camera boxes and LiDAR boxes ---------------------------------------------------


def camera_boxes(location, dimensions, rotation_y) -> np.ndarray:
    """Label fields -> camera boxes (N, 7): x, y, z (bottom centre), h, w, l, rotation_y.

    location (N, 3), dimensions (N, 3) h w l, rotation_y (N,)."""
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    dimensions = np.asarray(dimensions, dtype=np.float64).reshape(-1, 3)
    rotation_y = np.asarray(rotation_y, dtype=np.float64).reshape(-1, 1)
    if not len(location) == len(dimensions) == len(rotation_y):
        raise ValueError(f"location, dimensions and rotation_y disagree in length: "
                         f"{len(location)}, {len(dimensions)}, {len(rotation_y)}")
    return np.concatenate([location, dimensions, rotation_y], axis=1)


def camera_to_bev(boxes) -> np.ndarray:
    """Camera boxes (N, 7) -> bird's-eye rectangles (N, 5) in the (x, z) plane.

    A rotation by rotation_y about the camera's y axis maps the heading (1, 0) of the x-z plane
    to (cos ry, -sin ry): clockwise in (x, z), hence the angle -ry."""
    boxes = _as_boxes(boxes, 7, "camera boxes")
    return np.stack([boxes[:, 0], boxes[:, 2], boxes[:, 5], boxes[:, 4], -boxes[:, 6]], axis=1)


def lidar_to_bev(boxes) -> np.ndarray:
    """LiDAR boxes (N, 7) x, y, z, l, w, h, yaw -> bird's-eye rectangles (N, 5) in (x, y)."""
    boxes = _as_boxes(boxes, 7, "LiDAR boxes")
    return boxes[:, [0, 1, 3, 4, 6]].copy()


def bev_iou_camera_pairs(a, b) -> np.ndarray:
    """Element-wise BEV IoU of camera boxes. a, b: (P, 7) -> (P,)."""
    return rect_iou_pairs(camera_to_bev(a), camera_to_bev(b))


def bev_iou_camera(a, b) -> np.ndarray:
    """BEV IoU matrix of camera boxes (the devkit's GROUND metric). a (N, 7), b (M, 7) -> (N, M)."""
    return rect_iou(camera_to_bev(a), camera_to_bev(b))


def bev_iou_lidar(a, b) -> np.ndarray:
    """BEV IoU matrix of LiDAR boxes. a: (N, 7), b: (M, 7) x, y, z, l, w, h, yaw -> (N, M)."""
    return rect_iou(lidar_to_bev(a), lidar_to_bev(b))


def _iou_3d_from_parts(inter_area, top_a, bot_a, top_b, bot_b, vol_a, vol_b):
    """3D IoU from the BEV intersection area and vertical extents (bot > top not required)."""
    height = np.maximum(np.minimum(bot_a, bot_b) - np.maximum(top_a, top_b), 0.0)
    inter = inter_area * height
    return _ratio(inter, vol_a + vol_b - inter)


def iou_3d_camera_from_bev(inter_area, a, b) -> np.ndarray:
    """3D IoU of camera boxes a, b (P, 7) given their BEV intersection areas (P,) -> (P,).

    As the devkit: vertical overlap of y - h .. y, volumes h * w * l."""
    a = _as_boxes(a, 7, "a")
    b = _as_boxes(b, 7, "b")
    return _iou_3d_from_parts(np.asarray(inter_area, dtype=np.float64),
                              a[:, 1] - a[:, 3], a[:, 1], b[:, 1] - b[:, 3], b[:, 1],
                              a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5])


def iou_3d_camera_pairs(a, b) -> np.ndarray:
    """Element-wise 3D IoU of camera boxes. a, b: (P, 7) -> (P,)."""
    a, b = _as_boxes(a, 7, "a"), _as_boxes(b, 7, "b")
    inter = rect_intersection_area_pairs(camera_to_bev(a), camera_to_bev(b))
    return iou_3d_camera_from_bev(inter, a, b)


def iou_3d_camera(a, b) -> np.ndarray:
    """3D IoU matrix of camera boxes (the devkit's BOX3D metric). a (N, 7), b (M, 7) -> (N, M)."""
    a, b = _as_boxes(a, 7, "a"), _as_boxes(b, 7, "b")
    ia, ib = _pairs_of(len(a), len(b))
    return iou_3d_camera_pairs(a[ia], b[ib]).reshape(len(a), len(b))


def iou_3d_lidar(a, b) -> np.ndarray:
    """3D IoU matrix of LiDAR boxes. a: (N, 7), b: (M, 7) x, y, z (centre), l, w, h, yaw
    -> (N, M)."""
    a, b = _as_boxes(a, 7, "a"), _as_boxes(b, 7, "b")
    ia, ib = _pairs_of(len(a), len(b))
    pa, pb = a[ia], b[ib]
    inter = rect_intersection_area_pairs(lidar_to_bev(pa), lidar_to_bev(pb))
    iou = _iou_3d_from_parts(inter, pa[:, 2] - pa[:, 5] / 2, pa[:, 2] + pa[:, 5] / 2,
                             pb[:, 2] - pb[:, 5] / 2, pb[:, 2] + pb[:, 5] / 2,
                             np.abs(pa[:, 3] * pa[:, 4] * pa[:, 5]),
                             np.abs(pb[:, 3] * pb[:, 4] * pb[:, 5]))
    return iou.reshape(len(a), len(b))
