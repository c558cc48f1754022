"""Box geometry in the LiDAR and camera frames (NumPy only).

Conventions, used everywhere in the project:
- LiDAR box `(N, 7)`: x, y, z of the geometric centre (x forward, y left, z up), l along the
  heading, w across it, h up, yaw counter-clockwise about z from +x.
- Camera box (a KITTI label): location `(N, 3)` of the bottom centre in the rectified camera
  frame (x right, y down, z forward), dimensions `(N, 3)` as h, w, l, rotation_y about y.
- yaw = -rotation_y - pi/2 (docs/design.md §6).
- Corners `(N, 8, 3)`: 0..3 the bottom face, 4..7 the top face above them; within a face:
  front-left, rear-left, rear-right, front-right of the object (front = its heading), which is
  counter-clockwise seen from above in the LiDAR frame.
"""
from __future__ import annotations

import numpy as np

from yolo3d.model.kitti import Calib, Labels

# Unit corners in the object's own frame (x along l, y along w, z up): see the module docstring.
_UNIT_CORNERS = np.array(
    [[0.5, 0.5, -0.5], [-0.5, 0.5, -0.5], [-0.5, -0.5, -0.5], [0.5, -0.5, -0.5],
     [0.5, 0.5, 0.5], [-0.5, 0.5, 0.5], [-0.5, -0.5, 0.5], [0.5, -0.5, 0.5]]
)
# The 12 edges of a box as pairs of corner indices.
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)


def wrap_angle(a: np.ndarray | float, period: float = 2 * np.pi, start: float = -np.pi):
    """Angles wrapped into [start, start + period)."""
    return (np.asarray(a) - start) % period + start


def camera_to_lidar_boxes(location: np.ndarray, dimensions: np.ndarray, rotation_y: np.ndarray,
                          calib: Calib) -> np.ndarray:
    """KITTI camera boxes -> LiDAR boxes (N, 7).

    location (N, 3) bottom centres, dimensions (N, 3) h w l, rotation_y (N,)."""
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    h, w, l = np.asarray(dimensions, dtype=np.float64).reshape(-1, 3).T
    bottom = calib.rect_to_lidar(location)
    # Up in the LiDAR frame is z; the small tilt between the frames is ignored (as KITTI does).
    centre = bottom + np.stack([np.zeros_like(h), np.zeros_like(h), h / 2], axis=1)
    yaw = wrap_angle(-np.asarray(rotation_y, dtype=np.float64).reshape(-1) - np.pi / 2)
    return np.concatenate([centre, np.stack([l, w, h, yaw], axis=1)], axis=1)


def lidar_to_camera_boxes(boxes: np.ndarray, calib: Calib):
    """LiDAR boxes (N, 7) -> (location (N, 3), dimensions (N, 3) h w l, rotation_y (N,))."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    x, y, z, l, w, h, yaw = boxes.T
    bottom = np.stack([x, y, z - h / 2], axis=1)
    location = calib.lidar_to_rect(bottom)
    rotation_y = wrap_angle(-yaw - np.pi / 2)
    return location, np.stack([h, w, l], axis=1), rotation_y


def lidar_box_corners(boxes: np.ndarray) -> np.ndarray:
    """LiDAR boxes (N, 7) -> corners (N, 8, 3) in the LiDAR frame."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    local = _UNIT_CORNERS[None] * boxes[:, None, 3:6]  # (N, 8, 3) scaled by l, w, h
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, :3]


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """LiDAR boxes (N, 7) -> bird's-eye-view rectangles (N, 4, 2), counter-clockwise."""
    return lidar_box_corners(boxes)[:, :4, :2]


def camera_box_corners(location: np.ndarray, dimensions: np.ndarray,
                       rotation_y: np.ndarray) -> np.ndarray:
    """KITTI camera boxes -> corners (N, 8, 3) in the rectified camera frame.

    Same corner order as `lidar_box_corners` (bottom face first; y points down, so the top
    face has the smaller y)."""
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    h, w, l = np.asarray(dimensions, dtype=np.float64).reshape(-1, 3).T
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    u = _UNIT_CORNERS
    # Object frame in camera axes at ry = 0: forward is +x, up is -y, so left (up x forward) is +z.
    forward = u[None, :, 0] * l[:, None]
    left = u[None, :, 1] * w[:, None]
    up = (u[None, :, 2] + 0.5) * h[:, None]
    lx, ly, lz = forward, -up, left
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    # Rotation about the camera's y axis: x' = c x + s z, z' = -s x + c z.
    x = c * lx + s * lz
    z = -s * lx + c * lz
    return np.stack([x, ly, z], axis=-1) + location[:, None, :]


def alpha_from_rotation_y(rotation_y: np.ndarray, location: np.ndarray) -> np.ndarray:
    """Observation angle alpha (N,) in [-pi, pi) from rotation_y (N,) and location (N, 3)."""
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    return wrap_angle(np.asarray(rotation_y) - np.arctan2(location[:, 0], location[:, 2]))


def rotation_y_from_alpha(alpha: np.ndarray, location: np.ndarray) -> np.ndarray:
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    return wrap_angle(np.asarray(alpha) + np.arctan2(location[:, 0], location[:, 2]))


NEAR_PLANE = 0.1  # m: geometry in front of the camera closer than this is clipped away


def project_boxes_to_image(corners_rect: np.ndarray, calib: Calib,
                           image_size: tuple[int, int]):
    """Camera-frame box corners (N, 8, 3) -> 2D boxes and truncation.

    Returns (bbox (N, 4) left, top, right, bottom clipped to the image, truncation (N,) the
    share of the unclipped 2D box outside the image, visible (N,) bool: some part of the box
    projects inside the image in front of the camera). Boxes that cross the camera plane are
    clipped against a near plane first, so their 2D extent stays finite and correct."""
    corners_rect = np.asarray(corners_rect, dtype=np.float64).reshape(-1, 8, 3)
    n = len(corners_rect)
    width, height = image_size
    a = corners_rect[:, BOX_EDGES[:, 0]]  # (N, 12, 3)
    b = corners_rect[:, BOX_EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    crosses = (za - NEAR_PLANE) * (zb - NEAR_PLANE) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, (NEAR_PLANE - za) / (zb - za), 0.0)
    cut = a + t[..., None] * (b - a)  # (N, 12, 3) where the edge pierces the near plane
    pts = np.concatenate([corners_rect, cut], axis=1)  # (N, 20, 3)
    keep = np.concatenate([corners_rect[..., 2] >= NEAR_PLANE, crosses], axis=1)  # (N, 20)
    uv, _ = calib.rect_to_image(pts.reshape(-1, 3))
    uv = uv.reshape(n, 20, 2)
    any_in_front = keep.any(axis=1)
    big = np.inf
    u0 = np.where(keep, uv[..., 0], big).min(axis=1)
    v0 = np.where(keep, uv[..., 1], big).min(axis=1)
    u1 = np.where(keep, uv[..., 0], -big).max(axis=1)
    v1 = np.where(keep, uv[..., 1], -big).max(axis=1)
    full_area = np.maximum(u1 - u0, 0) * np.maximum(v1 - v0, 0)
    cu0, cv0 = np.clip(u0, 0, width), np.clip(v0, 0, height)
    cu1, cv1 = np.clip(u1, 0, width), np.clip(v1, 0, height)
    clipped_area = np.maximum(cu1 - cu0, 0) * np.maximum(cv1 - cv0, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        truncation = np.where(full_area > 0, 1.0 - clipped_area / full_area, 1.0)
    visible = any_in_front & (clipped_area > 0)
    bbox = np.stack([cu0, cv0, cu1, cv1], axis=1)
    bbox[~visible] = 0.0
    truncation[~visible] = 1.0
    return bbox, np.clip(truncation, 0.0, 1.0), visible


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """points (N, >=3) LiDAR frame, boxes (M, 7) -> (N, M) bool: point n inside box m.

    One box at a time, each testing only the points inside its bird's-eye bounding square:
    memory stays O(N) whatever M, and a box costs little more than that preselection."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    out = np.zeros((len(pts), len(boxes)), dtype=bool)
    for m, (x, y, z, l, w, h, yaw) in enumerate(boxes):  # tens of boxes, never points
        r = 0.5 * np.hypot(l, w)
        near = np.flatnonzero((np.abs(pts[:, 0] - x) <= r) & (np.abs(pts[:, 1] - y) <= r))
        d = pts[near] - (x, y, z)
        c, s = np.cos(yaw), np.sin(yaw)
        out[near, m] = ((np.abs(d[:, 0] * c + d[:, 1] * s) <= l / 2)
                        & (np.abs(-d[:, 0] * s + d[:, 1] * c) <= w / 2)
                        & (np.abs(d[:, 2]) <= h / 2))
    return out


def in_camera_fov(points: np.ndarray, calib: Calib, image_size: tuple[int, int]) -> np.ndarray:
    """points (N, >=3) LiDAR frame -> (N,) bool: in front of camera 2 and inside its image."""
    rect = calib.lidar_to_rect(np.asarray(points)[:, :3])
    uv, depth = calib.rect_to_image(rect)
    width, height = image_size
    with np.errstate(invalid="ignore"):
        return ((depth > NEAR_PLANE) & (uv[:, 0] >= 0) & (uv[:, 0] < width)
                & (uv[:, 1] >= 0) & (uv[:, 1] < height))


def lidar_boxes_to_labels(boxes: np.ndarray, names, scores: np.ndarray | None, calib: Calib,
                          image_size: tuple[int, int]) -> Labels:
    """Detections as LiDAR boxes (N, 7) with class names (N,) and scores (N,) -> KITTI result
    `Labels` in the camera frame: 2D box and truncation from the projection, alpha from
    rotation_y and position, occlusion 0 (unknown to a detector). Boxes that project nowhere
    into the image keep an empty 2D box (0, 0, 0, 0)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    location, dimensions, rotation_y = lidar_to_camera_boxes(boxes, calib)
    corners = camera_box_corners(location, dimensions, rotation_y)
    bbox, truncation, _ = project_boxes_to_image(corners, calib, image_size)
    n = len(boxes)
    return Labels(
        type=np.asarray(names, dtype=object).reshape(n),
        truncated=truncation,
        occluded=np.zeros(n, dtype=np.int64),
        alpha=alpha_from_rotation_y(rotation_y, location),
        bbox=bbox,
        dimensions=dimensions,
        location=location,
        rotation_y=rotation_y,
        score=np.full(n, np.nan) if scores is None else np.asarray(scores, dtype=np.float64).reshape(n),
    )
