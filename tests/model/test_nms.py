"""Rotated BEV NMS against a shapely reference, and the selection of detections."""
from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon

from yolo3d.model.geometry import bev_corners
from yolo3d.model.nms import rotated_nms, select_detections


def _reference_nms(boxes, scores, thr):
    polys = [Polygon(c) for c in bev_corners(boxes)]
    order = list(np.argsort(-scores, kind="stable"))
    keep = []
    while order:
        i = order.pop(0)
        keep.append(i)
        order = [j for j in order
                 if polys[i].intersection(polys[j]).area / polys[i].union(polys[j]).area <= thr]
    return np.array(keep)


@pytest.mark.parametrize("seed", range(5))
def test_matches_shapely_greedy_nms(seed):
    rng = np.random.default_rng(seed)
    n = 120
    centres = rng.uniform([0, -10], [30, 10], (n, 2))
    boxes = np.c_[centres, np.full(n, -1.0), rng.uniform(1, 5, n), rng.uniform(0.5, 2, n),
                  np.full(n, 1.5), rng.uniform(-np.pi, np.pi, n)]
    # Clusters of near-duplicates, as a detector produces.
    dup = boxes[:40].copy()
    dup[:, :2] += rng.normal(0, 0.3, (40, 2))
    dup[:, 6] += rng.normal(0, 0.1, 40)
    boxes = np.vstack([boxes, dup])
    scores = rng.uniform(0, 1, len(boxes))
    for thr in (0.1, 0.5, 0.7):
        assert rotated_nms(boxes, scores, thr).tolist() == _reference_nms(boxes, scores, thr).tolist()


def test_identical_and_empty():
    b = np.array([[5.0, 1.0, -1.0, 4.0, 1.6, 1.5, 0.3]] * 3)
    assert rotated_nms(b, np.array([0.2, 0.9, 0.5]), 0.5).tolist() == [1]
    assert rotated_nms(np.zeros((0, 7)), np.zeros(0), 0.5).shape == (0,)


def test_select_detections_per_class():
    boxes = np.array([[10.0, 0.0, -1.0, 4.0, 1.6, 1.5, 0.0],   # car
                      [10.2, 0.0, -1.0, 4.0, 1.6, 1.5, 0.0],   # car duplicate
                      [10.1, 0.0, -1.0, 4.0, 1.6, 1.5, 0.0],   # same place but "pedestrian"
                      [30.0, 5.0, -1.0, 4.0, 1.6, 1.5, 0.0],   # weak car
                      [np.nan, 0, 0, 1, 1, 1, 0]])
    objectness = np.array([0.9, 0.8, 0.9, 0.3, 0.99])
    probs = np.array([[0.9, 0.05, 0.05], [0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.9, 0.05, 0.05],
                      [1.0, 0.0, 0.0]])
    d = select_detections(boxes, objectness, probs, score_threshold=0.5, nms_iou=0.5)
    assert d.classes.tolist() == [0, 1] and np.allclose(d.scores, [0.81, 0.72])
    assert np.allclose(d.boxes[0], boxes[0])
    d = select_detections(boxes, objectness, probs, 0.1, 0.5, classes=np.array([0]))
    assert d.classes.tolist() == [0, 0] and len(d) == 2
    assert len(select_detections(boxes, objectness, probs, 0.1, 0.5, max_detections=1)) == 1
    assert len(select_detections(boxes, objectness, probs, 0.99, 0.5)) == 0
