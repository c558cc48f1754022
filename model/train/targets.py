"""Training targets (docs/design.md §4), NumPy only so that DataLoader workers can build them.

Each ground-truth box has exactly one responsible predictor: in the output cell holding its
centre, the anchor of its class whose shape overlaps it most in the bird's-eye view, both
placed on the box's centre (YOLOv2). Only the
anchors of the box's own class compete: the anchors are class shapes, and a cyclist taking a
car anchor would teach that anchor two shapes. When two boxes want the same anchor (two cars
side by side in one 1.6 m cell), the one that overlaps it more keeps it and the other takes the
best free anchor of its class in that cell; a box finding none free is counted as dropped.

Predictors whose decoded box overlaps any ground truth (or a box to ignore, such as a Van
beside the Car class) above config.ignore_iou are left out of the no-object term: see
`ignore_mask`, which the loss calls on the detached predictions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from yolo3d.model.coding import anchor_cell_size, anchor_classes, direction_bin, encode
from yolo3d.model.config import Config
from yolo3d.model.iou import bev_iou_lidar, lidar_to_bev, rect_iou_pairs, within_reach


@dataclass
class Targets:
    """Targets of one frame on the output grid (H_out, W_out, B anchors per cell).

    obj (H, W, B) bool: responsible predictors; box (H, W, B, 7) float32 encoded targets
    (zero elsewhere); cls (H, W, B) int64 class index (-1 elsewhere); gt_index (H, W, B) int64
    index into the frame's boxes (-1 elsewhere); direction (H, W, B) int64: 0 where the box
    faces its decoded yaw, 1 where it faces the opposite way (-1 elsewhere; used only with
    config.direction_bins); dropped: boxes that found no free anchor or lie outside the range."""

    obj: np.ndarray
    box: np.ndarray
    cls: np.ndarray
    gt_index: np.ndarray
    direction: np.ndarray
    dropped: int


def assign_targets(boxes: np.ndarray, classes: np.ndarray, anchors: np.ndarray,
                   config: Config) -> Targets:
    """boxes (M, 7) LiDAR frame, classes (M,) int index into config.classes,
    anchors (H, W, B, 7) from `coding.make_anchors` -> Targets."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    classes = np.asarray(classes, dtype=np.int64).reshape(-1)
    h_out, w_out, b, _ = anchors.shape
    obj = np.zeros((h_out, w_out, b), dtype=bool)
    box = np.zeros((h_out, w_out, b, 7), dtype=np.float32)
    cls = np.full((h_out, w_out, b), -1, dtype=np.int64)
    gt_index = np.full((h_out, w_out, b), -1, dtype=np.int64)
    direction = np.full((h_out, w_out, b), -1, dtype=np.int64)
    if len(boxes) == 0:
        return Targets(obj, box, cls, gt_index, direction, 0)

    cx, cy = anchor_cell_size(config)
    col = np.floor((boxes[:, 0] - config.x_range[0]) / cx).astype(np.int64)
    row = np.floor((boxes[:, 1] - config.y_range[0]) / cy).astype(np.int64)
    inside = (col >= 0) & (col < w_out) & (row >= 0) & (row < h_out)
    own_class = anchor_classes(config)[None, :] == classes[:, None]  # (M, B)

    # As YOLOv2, the overlap compares shapes: each anchor of the cell is moved onto the box's
    # centre, so a small object off the cell centre still picks the anchor of its orientation.
    rc, cc = np.clip(row, 0, h_out - 1), np.clip(col, 0, w_out - 1)
    cell_anchors = anchors[rc, cc].copy()  # (M, B, 7)
    cell_anchors[..., :2] = boxes[:, None, :2]
    iou = rect_iou_pairs(lidar_to_bev(np.repeat(boxes, b, axis=0)),
                         lidar_to_bev(cell_anchors.reshape(-1, 7))).reshape(len(boxes), b)
    # Exact ties (a square box at 45 degrees) go to the anchor nearer in yaw, then the first.
    yaw_gap = np.abs(np.angle(np.exp(2j * (boxes[:, 6:7] - cell_anchors[..., 6])))) / 2
    score = np.where(own_class, iou - 1e-9 * yaw_gap, -np.inf)

    dropped = int((~inside).sum())
    order = np.argsort(-score.max(axis=1), kind="stable")
    for i in order:  # tens of boxes per frame, each looking at B anchors
        if not inside[i]:
            continue
        for a in np.argsort(-score[i], kind="stable"):
            if not np.isfinite(score[i, a]):
                dropped += 1
                break
            if not obj[row[i], col[i], a]:
                obj[row[i], col[i], a] = True
                box[row[i], col[i], a] = encode(boxes[i], anchors[row[i], col[i], a])
                cls[row[i], col[i], a] = classes[i]
                gt_index[row[i], col[i], a] = i
                direction[row[i], col[i], a] = direction_bin(boxes[i, 6],
                                                             anchors[row[i], col[i], a, 6])
                break
        else:
            dropped += 1
    return Targets(obj, box, cls, gt_index, direction, dropped)


def ignore_mask(pred_boxes: np.ndarray, boxes: np.ndarray, threshold: float) -> np.ndarray:
    """pred_boxes (P, 7) decoded predictions, boxes (M, 7) ground truths and boxes to ignore
    -> (P,) bool: prediction overlaps some box in BEV above `threshold`.

    Only predictions whose centre lies within reach of a box are tested: a pair further apart
    than the sum of the two half-diagonals cannot overlap."""
    pred_boxes = np.asarray(pred_boxes, dtype=np.float64).reshape(-1, 7)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    out = np.zeros(len(pred_boxes), dtype=bool)
    if len(boxes) == 0 or len(pred_boxes) == 0:
        return out
    finite = np.isfinite(pred_boxes).all(axis=1)
    near = within_reach(lidar_to_bev(pred_boxes)[:, None], lidar_to_bev(boxes)[None, :])
    near &= finite[:, None]
    candidates = np.flatnonzero(near.any(axis=1))
    if len(candidates):
        iou = bev_iou_lidar(pred_boxes[candidates], boxes)
        out[candidates] = (np.where(near[candidates], iou, 0.0) > threshold).any(axis=1)
    return out
