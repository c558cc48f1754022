"""From decoded anchors to detections (docs/design.md §5), NumPy only: the server and training-time
validation run these same functions.

score = c * p_class with the class of the highest probability, a score threshold, then a
rotated bird's-eye-view NMS per class.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from yolo3d.model.iou import lidar_to_bev, rect_iou_pairs, within_reach

# Candidates per class kept for NMS, by score. Bounds the pairwise work (and memory) when a low
# threshold (evaluation uses 0.05) lets thousands of anchors through.
PRE_NMS_TOP = 1000


@dataclass
class Detections:
    """boxes (D, 7) LiDAR frame, scores (D,), classes (D,) int index into config.classes;
    sorted by score, highest first."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)


def rotated_nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS on rotated BEV boxes. boxes (N, 7), scores (N,) -> kept indices (K,), by
    descending score. A box is suppressed when its BEV IoU with a kept, higher-scoring box
    exceeds iou_threshold.

    Overlaps are computed only for pairs whose centres are close enough to touch (within the
    sum of their half-diagonals), so the cost follows the number of neighbours, not N^2."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    n = len(boxes)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-scores, kind="stable")
    bev = lidar_to_bev(boxes[order])
    near = within_reach(bev[:, None], bev[None, :])
    i, j = np.nonzero(np.triu(near, k=1))  # i ranks above j
    overlaps = np.zeros(len(i))
    if len(i):
        overlaps = rect_iou_pairs(bev[i], bev[j])
    hit = overlaps > iou_threshold
    i, j = i[hit], j[hit]
    # Walk down the ranking: a box survives unless a surviving box above it overlaps it.
    suppressed = np.zeros(n, dtype=bool)
    start = np.searchsorted(i, np.arange(n), side="left")
    stop = np.searchsorted(i, np.arange(n), side="right")
    for k in range(n):  # loops over boxes that passed the score threshold (tens to hundreds)
        if not suppressed[k] and start[k] < stop[k]:
            suppressed[j[start[k]:stop[k]]] = True
    return order[~suppressed]


def select_detections(boxes: np.ndarray, objectness: np.ndarray, probs: np.ndarray,
                      score_threshold: float, nms_iou: float,
                      max_detections: int | None = None,
                      classes: np.ndarray | None = None,
                      pre_nms_top: int = PRE_NMS_TOP) -> Detections:
    """Decoded anchors -> detections. boxes (..., 7), objectness (...), probs (..., K) as from
    `coding.decode_head`; `classes` optionally restricts the output to those class indices;
    at most `pre_nms_top` candidates per class (the highest scores) enter the NMS."""
    boxes = np.asarray(boxes).reshape(-1, 7)
    k = probs.shape[-1]
    probs = np.asarray(probs).reshape(-1, k)
    cls = probs.argmax(axis=1)
    scores = np.asarray(objectness).reshape(-1) * probs[np.arange(len(cls)), cls]
    keep = (scores >= score_threshold) & np.isfinite(boxes).all(axis=1)
    if classes is not None:
        keep &= np.isin(cls, classes)
    idx = np.flatnonzero(keep)
    kept = []
    for c in np.unique(cls[idx]):
        members = idx[cls[idx] == c]
        members = members[np.argsort(-scores[members], kind="stable")[:pre_nms_top]]
        kept.append(members[rotated_nms(boxes[members], scores[members], nms_iou)])
    idx = np.concatenate(kept) if kept else np.zeros(0, dtype=np.int64)
    idx = idx[np.argsort(-scores[idx], kind="stable")]
    if max_detections is not None:
        idx = idx[:max_detections]
    return Detections(boxes[idx].copy(), scores[idx].copy(), cls[idx].copy())
