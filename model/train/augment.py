"""Training-time augmentation (docs/design.md §4, VoxelNet's), NumPy only.

Each transform takes points (N, >=4) and LiDAR boxes (M, 7) and returns new arrays, moving
points and boxes together so that every box keeps exactly the points it had:
- flip about the x axis (y -> -y), with probability 1/2;
- a global rotation about z, uniform in [-pi/4, pi/4];
- a global scaling, uniform in [0.95, 1.05];
- a small per-object jitter: each box with its points shifted and turned a little, skipped where
  the moved box would take in points of the background or of another object;
- where the config asks (off by default): the whole cloud tilted a little about the sensor's x
  and y axes and raised or lowered, as another road or another mounting would (model/ground.py).
"""
from __future__ import annotations

import numpy as np

from yolo3d.model.config import TrainConfig
from yolo3d.model.geometry import points_in_boxes, wrap_angle


def flip_y(points: np.ndarray, boxes: np.ndarray):
    """Mirror about the x axis: points (N, >=3), boxes (M, 7) -> the mirrored copies."""
    points, boxes = points.copy(), boxes.copy()
    points[:, 1] = -points[:, 1]
    boxes[:, 1] = -boxes[:, 1]
    boxes[:, 6] = wrap_angle(-boxes[:, 6])
    return points, boxes


def rotate_z(points: np.ndarray, boxes: np.ndarray, angle: float):
    """Rotate about the sensor's z axis by `angle` (counter-clockwise)."""
    c, s = np.cos(angle), np.sin(angle)
    points, boxes = points.copy(), boxes.copy()
    x, y = points[:, 0].copy(), points[:, 1].copy()
    points[:, 0], points[:, 1] = c * x - s * y, s * x + c * y
    bx, by = boxes[:, 0].copy(), boxes[:, 1].copy()
    boxes[:, 0], boxes[:, 1] = c * bx - s * by, s * bx + c * by
    boxes[:, 6] = wrap_angle(boxes[:, 6] + angle)
    return points, boxes


def scale(points: np.ndarray, boxes: np.ndarray, factor: float):
    """Scale every coordinate and size about the sensor by `factor`."""
    points, boxes = points.copy(), boxes.copy()
    points[:, :3] *= factor
    boxes[:, :6] *= factor
    return points, boxes


def tilt(points: np.ndarray, boxes: np.ndarray, pitch: float, roll: float):
    """Turn the cloud about the sensor's y axis by `pitch` and its x axis by `roll` (radians).

    Box centres turn with the points; the boxes stay upright with their yaw, as labels do on a
    slope (at the few degrees this is for, a box's corner moves by under 5 cm)."""
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    # x' = R_y(pitch) R_x(roll) x: a point ahead rises with a positive pitch
    turn = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]]) @ \
        np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    points, boxes = points.copy(), boxes.copy()
    points[:, :3] = points[:, :3] @ turn.T.astype(points.dtype)
    boxes[:, :3] = boxes[:, :3] @ turn.T.astype(boxes.dtype)
    return points, boxes


def shift_z(points: np.ndarray, boxes: np.ndarray, dz: float):
    """Raise the cloud and its boxes by dz metres (a sensor mounted dz lower)."""
    points, boxes = points.copy(), boxes.copy()
    points[:, 2] += dz
    boxes[:, 2] += dz
    return points, boxes


def jitter_objects(points: np.ndarray, boxes: np.ndarray, rng: np.random.Generator,
                   shift: float, rotation: float):
    """Move each box with its points by a small random shift and turn about its own centre.

    A move is kept only if the moved box takes in no point it did not carry, so no box gains
    or loses points. Boxes are processed one at a time (there are tens, not thousands)."""
    points, boxes = points.copy(), boxes.copy()
    if len(boxes) == 0:
        return points, boxes
    inside = points_in_boxes(points, boxes)  # (N, M)
    for m in range(len(boxes)):
        own = inside[:, m]
        d = rng.normal(0.0, shift, 2)
        a = rng.uniform(-rotation, rotation)
        moved_box = boxes[m].copy()
        moved_box[:2] += d
        moved_box[6] = wrap_angle(moved_box[6] + a)
        c, s = np.cos(a), np.sin(a)
        rel = points[own, :2] - boxes[m, :2]
        moved = points[own].copy()
        moved[:, 0] = c * rel[:, 0] - s * rel[:, 1] + moved_box[0]
        moved[:, 1] = s * rel[:, 0] + c * rel[:, 1] + moved_box[1]
        rest = np.delete(boxes, m, axis=0)
        if (points_in_boxes(points[~own], moved_box[None]).any()
                or points_in_boxes(moved, rest).any()
                or not points_in_boxes(moved, moved_box[None]).all()):
            continue  # the move would hand points from one box to another: skip it
        points[own] = moved
        boxes[m] = moved_box
    return points, boxes


def augment(points: np.ndarray, boxes: np.ndarray, rng: np.random.Generator,
            config: TrainConfig = TrainConfig()):
    """All transforms in turn, with the numbers of `config`: points (N, >=4), boxes (M, 7) ->
    augmented copies."""
    points, boxes = jitter_objects(points, boxes, rng, config.object_shift, config.object_rotation)
    if rng.random() < config.flip_probability:
        points, boxes = flip_y(points, boxes)
    points, boxes = rotate_z(points, boxes, rng.uniform(-config.rotation, config.rotation))
    points, boxes = scale(points, boxes, rng.uniform(*config.scale))
    # Drawn only when asked for, so that a config without them augments exactly as before.
    if config.tilt > 0:
        points, boxes = tilt(points, boxes, *rng.uniform(-config.tilt, config.tilt, 2))
    if config.z_shift > 0:
        points, boxes = shift_z(points, boxes, rng.normal(0.0, config.z_shift))
    return points, boxes
