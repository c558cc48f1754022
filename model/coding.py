"""Anchors and box coding (docs/design.md §3), NumPy only: training and serving share it.

One anchor set sits at the centre of every output cell: for each class (config order) the two
yaws (config.anchor_yaws), so B = K * len(anchor_yaws) anchors per cell. The head's channels
are B blocks of (t_x, t_y, t_z, t_w, t_l, t_h, t_yaw, c, p_1..p_K, d_1..d_D), D =
config.direction_bins (0 or 2).

Coding, with d_a = sqrt(l_a^2 + w_a^2):
    x = t_x d_a + x_a      y = t_y d_a + y_a      z = t_z h_a + z_a
    w = w_a e^{t_w}        l = l_a e^{t_l}        h = h_a e^{t_h}      yaw = t_yaw + yaw_a
The yaw offset is regressed directly (not its sine), wrapped to [-pi/2, pi/2): a box and the
same box turned by pi are one box for every overlap the detector is judged by, and the
wrap keeps the regression target small and continuous. The heading's direction is therefore
only known modulo pi, unless the head has two direction bins: d_1 (the box faces yaw) against
d_2 (it faces yaw + pi), a classification that the wrap leaves easy to learn.
"""
from __future__ import annotations

import numpy as np

from yolo3d.model.config import Config
from yolo3d.model.geometry import wrap_angle

BOX_CODE = 7  # t_x, t_y, t_z, t_w, t_l, t_h, t_yaw


def anchor_cell_size(config: Config) -> tuple[float, float]:
    """(cell x, cell y) in metres of one output cell."""
    s = config.output_stride
    return config.voxel_size[0] * s, config.voxel_size[1] * s


def make_anchors(config: Config) -> np.ndarray:
    """Anchors (H_out, W_out, B, 7) as LiDAR boxes x, y, z, l, w, h, yaw. Row i is along y
    (from y_min), column j along x (from x_min); anchor b = class b // n_yaws, yaw b % n_yaws."""
    h_out, w_out = config.output_grid
    cx, cy = anchor_cell_size(config)
    xs = config.x_range[0] + (np.arange(w_out) + 0.5) * cx
    ys = config.y_range[0] + (np.arange(h_out) + 0.5) * cy
    shapes = np.array([[a.l, a.w, a.h, a.z] for a in map(config.anchor_for, config.classes)])
    yaws = np.asarray(config.anchor_yaws, dtype=np.float64)
    b = len(shapes) * len(yaws)
    anchors = np.zeros((h_out, w_out, b, 7))
    anchors[..., 0] = xs[None, :, None]
    anchors[..., 1] = ys[:, None, None]
    per_anchor = np.repeat(shapes, len(yaws), axis=0)  # (B, 4): l, w, h, z
    anchors[..., 2] = per_anchor[:, 3]
    anchors[..., 3] = per_anchor[:, 0]
    anchors[..., 4] = per_anchor[:, 1]
    anchors[..., 5] = per_anchor[:, 2]
    anchors[..., 6] = np.tile(yaws, len(shapes))
    return anchors


def anchor_classes(config: Config) -> np.ndarray:
    """(B,) int: the class index of each anchor in a cell."""
    return np.repeat(np.arange(len(config.classes)), len(config.anchor_yaws))


def encode(boxes: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """boxes (..., 7), anchors (..., 7) LiDAR boxes -> targets (..., 7) t_x .. t_yaw."""
    boxes = np.asarray(boxes, dtype=np.float64)
    anchors = np.asarray(anchors, dtype=np.float64)
    d_a = np.hypot(anchors[..., 3], anchors[..., 4])
    t = np.empty(np.broadcast_shapes(boxes.shape, anchors.shape))
    t[..., 0] = (boxes[..., 0] - anchors[..., 0]) / d_a
    t[..., 1] = (boxes[..., 1] - anchors[..., 1]) / d_a
    t[..., 2] = (boxes[..., 2] - anchors[..., 2]) / anchors[..., 5]
    t[..., 3] = np.log(boxes[..., 4] / anchors[..., 4])  # t_w
    t[..., 4] = np.log(boxes[..., 3] / anchors[..., 3])  # t_l
    t[..., 5] = np.log(boxes[..., 5] / anchors[..., 5])  # t_h
    t[..., 6] = wrap_angle(boxes[..., 6] - anchors[..., 6], np.pi, -np.pi / 2)
    return t


def direction_bin(yaw: np.ndarray, anchor_yaw: np.ndarray) -> np.ndarray:
    """Boxes' yaws (...), their anchors' yaws (...) -> (...) int64: 0 where the box faces the
    yaw `decode` gives it (anchor yaw + the wrapped offset), 1 where it faces the opposite way."""
    offset = wrap_angle(np.asarray(yaw, dtype=np.float64) - anchor_yaw, 2 * np.pi, -np.pi / 2)
    return (offset >= np.pi / 2).astype(np.int64)


def apply_direction(boxes: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """Decoded boxes (..., 7), their direction bins (...) -> the boxes turned by pi where the bin
    is 1; yaw wrapped to [-pi, pi)."""
    boxes = np.array(boxes, dtype=np.float64)
    boxes[..., 6] = wrap_angle(boxes[..., 6] + np.pi * np.asarray(bins))
    return boxes


def decode(t: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """targets (..., 7), anchors (..., 7) -> LiDAR boxes (..., 7); yaw wrapped to [-pi, pi)."""
    t = np.asarray(t, dtype=np.float64)
    anchors = np.asarray(anchors, dtype=np.float64)
    d_a = np.hypot(anchors[..., 3], anchors[..., 4])
    boxes = np.empty(np.broadcast_shapes(t.shape, anchors.shape))
    boxes[..., 0] = t[..., 0] * d_a + anchors[..., 0]
    boxes[..., 1] = t[..., 1] * d_a + anchors[..., 1]
    boxes[..., 2] = t[..., 2] * anchors[..., 5] + anchors[..., 2]
    boxes[..., 3] = anchors[..., 3] * np.exp(t[..., 4])
    boxes[..., 4] = anchors[..., 4] * np.exp(t[..., 3])
    boxes[..., 5] = anchors[..., 5] * np.exp(t[..., 5])
    boxes[..., 6] = wrap_angle(t[..., 6] + anchors[..., 6])
    return boxes


def _per_anchor(head: np.ndarray, config: Config) -> np.ndarray:
    """One frame's head (A*(8+K+D), H, W) -> (H, W, A, 8+K+D) float64, anchors in
    make_anchors' order."""
    a = config.num_anchors_per_cell
    _, h, w = head.shape
    return (np.asarray(head, dtype=np.float64).reshape(a, config.anchor_channels, h, w)
            .transpose(2, 3, 0, 1))


def _confidences(x: np.ndarray, config: Config) -> tuple[np.ndarray, np.ndarray]:
    """Per-anchor rows (..., 8+K+D) -> (objectness (...), class probabilities (..., K))."""
    objectness = 1.0 / (1.0 + np.exp(-x[..., BOX_CODE]))
    logits = x[..., BOX_CODE + 1:BOX_CODE + 1 + len(config.classes)]
    e = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return objectness, e / e.sum(axis=-1, keepdims=True)


def _boxes(x: np.ndarray, anchors: np.ndarray, config: Config) -> np.ndarray:
    """Per-anchor rows (..., 8+K+D) and their anchors (..., 7) -> LiDAR boxes (..., 7), each
    turned to face the way its direction bins say (when the head has them)."""
    boxes = decode(x[..., :BOX_CODE], anchors)
    if config.direction_bins:
        d = x[..., BOX_CODE + 1 + len(config.classes):]
        boxes = apply_direction(boxes, np.argmax(d, axis=-1))
    return boxes


def decode_head(head: np.ndarray, anchors: np.ndarray, config: Config):
    """One frame's head (A*(8+K+D), H, W) as NumPy -> (boxes (H, W, A, 7), objectness
    (H, W, A), class probabilities (H, W, A, K)): every predictor, as training's ignore mask
    needs them."""
    x = _per_anchor(head, config)
    objectness, probs = _confidences(x, config)
    return _boxes(x, anchors, config), objectness, probs


def _objectness_cut(score_threshold: float) -> float:
    """A logit below which no predictor can score `score_threshold`: its score is objectness
    x a probability <= objectness, so it needs sigmoid(logit) >= score_threshold. A little
    below the exact logit, so that float rounding can only let more through, never fewer
    (what passes is tested exactly after)."""
    if score_threshold <= 0.0:
        return -np.inf
    if score_threshold >= 1.0:
        return 30.0  # sigmoid rounds to 1.0 in float64 only past about 36.7
    return float(np.log(score_threshold / (1.0 - score_threshold))) - 1e-3


def decode_candidates(head: np.ndarray, anchors: np.ndarray, config: Config,
                      score_threshold: float):
    """As decode_head, but only for the predictors that can pass `score_threshold`
    (objectness x best class probability): -> (boxes (M, 7), objectness (M,), probs (M, K)).
    The server and training-time validation decode with this.

    Serving needs the boxes of a few dozen predictors out of thousands. The objectness logits
    (one plane per anchor) are compared with a cut first, in the head's own float32 and
    layout; only the predictors above it are read out, widened to float64, scored exactly,
    and the survivors decoded. The same values and order (make_anchors' (H, W, A)) as
    decode_head for those predictors, without turning the whole head (an A*(8+K+D) x H x W
    float32 map) into float64 rows first."""
    a, c = config.num_anchors_per_cell, config.anchor_channels
    _, h, w = head.shape
    planes = np.asarray(head).reshape(a, c, h, w)
    # The plane seen as (H, W, A): nonzero then lists the predictors in make_anchors' order.
    above = planes[:, BOX_CODE].transpose(1, 2, 0) >= _objectness_cut(score_threshold)
    row, col, anchor_of = np.nonzero(above)
    index = (row * w + col) * a + anchor_of  # the predictor's place in that order
    x = planes[anchor_of, :, row, col].astype(np.float64)  # (M', 8+K+D)
    objectness, probs = _confidences(x, config)
    passing = np.flatnonzero(objectness * probs.max(axis=1) >= score_threshold)
    with np.errstate(over="ignore", invalid="ignore"):
        boxes = _boxes(x[passing], anchors.reshape(-1, 7)[index[passing]], config)
    # A head driven out of range (a cloud whose reflectance is far outside 0..1) can decode
    # to NaN or to a size past float32: that is no box, not a null in the answer.
    finite = np.isfinite(boxes.astype(np.float32)).all(axis=1)
    keep = passing[finite]
    return boxes[finite], objectness[keep], probs[keep]
