"""The KITTI object evaluation, rule for rule as the official devkit's `evaluate_object.cpp`
(the 2019+ version: 2D / bird's-eye / 3D boxes and AOS, 41 recall samples, R11 and R40).

NumPy only; matplotlib is imported inside `plot_pr_curves`. See docs/evaluation.md for the
protocol as implemented, each devkit quirk it keeps, and the JSON layout.

How the devkit's per-frame loops are batched here (the results are the same, not approximated):
- Overlaps are computed once per class and metric, on the sparse (ground truth, detection)
  pairs of the same frame; the rotated-polygon clipping only runs on pairs whose
  circumscribed circles meet.
- The greedy assignment (ground truths in file order, each taking its preferred free
  detection) only interacts through detections that are candidates of two or more ground
  truths. Ground truths without such a shared candidate are resolved all at once; the others
  in rounds, one per rank within their frame. All score thresholds of the precision pass
  (up to 41) are resolved together as rows of (T, pairs) arrays.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from yolo3d.model.iou import (camera_boxes, camera_to_bev, intersection_over_first_2d_pairs,
                       iou_2d_pairs, iou_3d_camera_from_bev, rect_intersection_area_pairs)
from yolo3d.model.kitti import Labels, read_image_set, read_labels

CLASSES = ("Car", "Pedestrian", "Cyclist")
DIFFICULTIES = ("easy", "moderate", "hard")
METRICS = ("bbox", "bev", "3d", "aos")
SETS = ("strict", "loose")
N_SAMPLE_PTS = 41

# Per difficulty (easy, moderate, hard), as the devkit.
MIN_HEIGHT = (40, 25, 25)  # px; a ground truth must be strictly taller, a detection not shorter
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)

# Minimum overlap per set, class and box metric (bbox, bev, 3d). "strict" is the devkit's own
# table; "loose" is the second set the KITTI papers report (the Python ports' 0.5 / 0.25 one).
MIN_OVERLAP = MappingProxyType({
    "strict": MappingProxyType({"Car": (0.7, 0.7, 0.7), "Pedestrian": (0.5, 0.5, 0.5),
                                "Cyclist": (0.5, 0.5, 0.5)}),
    "loose": MappingProxyType({"Car": (0.7, 0.5, 0.5), "Pedestrian": (0.5, 0.25, 0.25),
                               "Cyclist": (0.5, 0.25, 0.25)}),
})
# The class whose ground truths are neither hits nor misses for a class ("neighbour").
NEIGHBOUR = MappingProxyType({"Car": "van", "Pedestrian": "person_sitting", "Cyclist": None})

# Detection scores at or below this are never taken in the threshold pass (the devkit starts
# its best-score search from this sentinel).
_NO_DETECTION = -10000.0
# Missing 3D fields are written as -1000 in KITTI files (DontCare, 2D-only results).
_INVALID_3D = -1000.0
# An alpha of exactly -10 anywhere in the results turns AOS off for the whole evaluation.
_INVALID_ALPHA = -10.0

_BOX_METRICS = ("bbox", "bev", "3d")


# ---- result ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Curve:
    """One precision-recall curve set (easy, moderate, hard) as the devkit samples it.

    precision: (3, 41) float64 interpolated precision (for "aos": orientation similarity) at
        score threshold i, i.e. at the devkit's recall axis i / 40; 0 past the last threshold.
    recall: (3, 41) float64 the recall actually reached at threshold i (NaN past the last).
    thresholds: (3, 41) float64 the score thresholds (NaN past the last)."""

    precision: np.ndarray
    recall: np.ndarray
    thresholds: np.ndarray

    @property
    def recall_axis(self) -> np.ndarray:
        """(41,) the devkit's nominal recall of sample i: i / 40."""
        return np.arange(N_SAMPLE_PTS) / (N_SAMPLE_PTS - 1)


@dataclass
class EvalResult:
    """Everything an evaluation produced.

    ap[set][class][metric][R][difficulty]: AP in percent (float), or None where the devkit does
        not evaluate it (see `evaluated`); set in SETS, metric in METRICS, R "R11" or "R40".
    num_valid_gt[class][difficulty]: ground truths counted in the recall denominator.
    curves[set][class][metric]: `Curve`, or None where not evaluated.
    evaluated[class][metric]: the devkit's flags: a box metric of a class runs only if some
        detection of that class has valid fields for it; "aos" also needs every alpha != -10.
    timings: seconds per stage ("prepare", "overlaps", "matching", "total")."""

    classes: tuple[str, ...]
    ap: dict
    num_valid_gt: dict
    curves: dict
    evaluated: dict
    num_frames: int
    num_gt: int
    num_dt: int
    timings: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        """{"ap": {SET: {CLASS: {METRIC: {"R11"|"R40": {DIFFICULTY: AP}}}}},
        "num_valid_gt": {CLASS: {DIFFICULTY: count}}}; AP in percent, always a float: 0.0
        where the devkit evaluates nothing (no detection of the class, or AOS without alphas),
        as the layout promises floats; `evaluated` and `format_table` ("n/a") keep the
        difference."""
        ap = {s: {c: {m: {r: {d: (0.0 if v is None else float(v))
                              for d, v in self.ap[s][c][m][r].items()} for r in ("R11", "R40")}
                      for m in METRICS} for c in self.classes} for s in SETS}
        return {"ap": ap, "num_valid_gt": {c: dict(self.num_valid_gt[c]) for c in self.classes}}


# ---- input checks and flattening ---------------------------------------------------------


def _canonical_classes(classes) -> tuple[str, ...]:
    if isinstance(classes, str):
        classes = (classes,)
    known = {c.lower(): c for c in CLASSES}
    out = []
    for c in classes:
        canon = known.get(str(c).lower())
        if canon is None:
            raise ValueError(f"unknown class {c!r}: the KITTI evaluation knows "
                             f"{', '.join(CLASSES)} (case-insensitive)")
        if canon in out:
            raise ValueError(f"class {canon} given twice")
        out.append(canon)
    if not out:
        raise ValueError("no classes to evaluate")
    return tuple(out)


@dataclass
class _Flat:
    """The objects of all frames in one set of arrays, frame by frame in file order."""

    frame: np.ndarray       # (N,) int frame index
    type: np.ndarray        # (N,) str, lower case
    truncated: np.ndarray   # (N,)
    occluded: np.ndarray    # (N,) int
    alpha: np.ndarray       # (N,)
    bbox: np.ndarray        # (N, 4)
    box3d: np.ndarray       # (N, 7) camera boxes x, y, z, h, w, l, ry
    score: np.ndarray       # (N,)


def _flatten(frames: list[Labels]) -> _Flat:
    counts = np.array([len(f) for f in frames], dtype=np.int64)
    all_ = Labels.concatenate(frames) if len(frames) else Labels()
    types = np.array([str(t).lower() for t in all_.type], dtype=object)
    return _Flat(
        frame=np.repeat(np.arange(len(frames)), counts),
        type=types,
        truncated=np.asarray(all_.truncated, dtype=np.float64),
        occluded=np.asarray(all_.occluded, dtype=np.int64),
        alpha=np.asarray(all_.alpha, dtype=np.float64),
        bbox=np.asarray(all_.bbox, dtype=np.float64).reshape(-1, 4),
        box3d=camera_boxes(all_.location, all_.dimensions, all_.rotation_y),
        score=np.asarray(all_.score, dtype=np.float64),
    )


# ---- pairs and overlaps ------------------------------------------------------------------


def _frame_pairs(a_idx: np.ndarray, a_frame: np.ndarray, b_idx: np.ndarray,
                 b_frame: np.ndarray, n_frames: int):
    """All (a, b) of the same frame. a_idx (A,), b_idx (B,) ascending global indices with
    their frames (A,), (B,) -> (pa, pb) (P,) each, sorted by a then b."""
    b_count = np.bincount(b_frame, minlength=n_frames)
    b_start = np.concatenate([[0], np.cumsum(b_count)[:-1]])
    rep = b_count[a_frame]
    total = int(rep.sum())
    offset = np.arange(total) - np.repeat(np.cumsum(rep) - rep, rep)
    pa = np.repeat(a_idx, rep)
    pb = b_idx[np.repeat(b_start[a_frame], rep) + offset]
    return pa, pb


# Pairs per batch of frames while computing overlaps: bounds the memory (about 60 MB).
_PAIR_CHUNK = 250_000


def _overlapping_pairs(det: _Flat, other: _Flat, o_idx: np.ndarray, d_idx: np.ndarray,
                       n_frames: int, criterion: str, min_overlap: float):
    """The (other, detection) pairs of the same frame whose overlap exceeds min_overlap in
    some box metric. o_idx, d_idx: ascending global indices of the candidates.
    Returns (po (P,), pd (P,), {metric: (P,) overlaps}), sorted by other, then detection."""
    o_frame, d_frame = other.frame[o_idx], det.frame[d_idx]
    per_frame = (np.bincount(o_frame, minlength=n_frames)
                 * np.bincount(d_frame, minlength=n_frames))
    cum = np.cumsum(per_frame)
    total = int(cum[-1]) if n_frames else 0
    cuts = np.searchsorted(cum, np.arange(_PAIR_CHUNK, total, _PAIR_CHUNK)) + 1
    edges = np.unique(np.concatenate([[0], np.minimum(cuts, n_frames), [n_frames]]))
    parts = []
    for f0, f1 in zip(edges[:-1], edges[1:]):
        oa, ob = np.searchsorted(o_frame, [f0, f1])
        da, db = np.searchsorted(d_frame, [f0, f1])
        po, pd = _frame_pairs(o_idx[oa:ob], o_frame[oa:ob], d_idx[da:db], d_frame[da:db],
                              n_frames)
        ov = _pair_overlaps(det, other, pd, po, criterion)
        keep = np.logical_or.reduce([v > min_overlap for v in ov.values()])
        parts.append((po[keep], pd[keep], {m: v[keep] for m, v in ov.items()}))
    if not parts:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, {m: np.zeros(0) for m in _BOX_METRICS}
    return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
            {m: np.concatenate([p[2][m] for p in parts]) for m in _BOX_METRICS})


def _pair_overlaps(det: _Flat, other: _Flat, pd: np.ndarray, po: np.ndarray,
                   criterion: str) -> dict[str, np.ndarray]:
    """Overlaps of detections pd with boxes po (P,) for the three box metrics.

    criterion "union": IoU; "det": intersection over the detection's own area / volume (the
    devkit's criterion for DontCare regions)."""
    d2, o2 = det.bbox[pd], other.bbox[po]
    d3, o3 = det.box3d[pd], other.box3d[po]
    inter = rect_intersection_area_pairs(camera_to_bev(d3), camera_to_bev(o3))
    if criterion == "union":
        area_d = np.abs(d3[:, 4] * d3[:, 5])
        area_o = np.abs(o3[:, 4] * o3[:, 5])
        with np.errstate(divide="ignore", invalid="ignore"):
            bev = np.where(inter > 0, inter / (area_d + area_o - inter), 0.0)
        return {"bbox": iou_2d_pairs(d2, o2), "bev": bev,
                "3d": iou_3d_camera_from_bev(inter, d3, o3)}
    # Over the detection's own extent.
    area_d = np.abs(d3[:, 4] * d3[:, 5])
    height = np.maximum(np.minimum(d3[:, 1], o3[:, 1])
                        - np.maximum(d3[:, 1] - d3[:, 3], o3[:, 1] - o3[:, 3]), 0.0)
    vol_d = d3[:, 3] * d3[:, 4] * d3[:, 5]
    with np.errstate(divide="ignore", invalid="ignore"):
        bev = np.where(inter > 0, inter / area_d, 0.0)
        v3 = np.where(inter * height > 0, inter * height / vol_d, 0.0)
    return {"bbox": intersection_over_first_2d_pairs(d2, o2), "bev": bev, "3d": v3}


# ---- greedy assignment -------------------------------------------------------------------


def _greedy(pair_gt: np.ndarray, pair_det: np.ndarray, avail: np.ndarray,
            gt_frame: np.ndarray):
    """The devkit's greedy assignment, batched over frames and score thresholds.

    pair_gt, pair_det (P,): candidate pairs sorted by ground truth (file order) and, within a
    ground truth, by its preference (best first). avail (T, P) bool: the pair may be taken at
    threshold t (apart from its detection being taken already). gt_frame: (N_gt,) frame of
    every ground truth (global index).
    Returns (gts (G,) the ground truths that have candidates, pick (T, G) the pair each takes
    at each threshold, -1 for none)."""
    n_t, n_p = avail.shape
    if n_p == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((n_t, 0), dtype=np.int64)
    new_group = np.concatenate([[True], pair_gt[1:] != pair_gt[:-1]])
    starts = np.flatnonzero(new_group)
    group = np.cumsum(new_group) - 1
    gts = pair_gt[starts]
    _, det_inv, det_count = np.unique(pair_det, return_inverse=True, return_counts=True)
    shared = det_count[det_inv] > 1
    # A compact id for each detection that two or more ground truths compete for.
    shared_ids = np.cumsum(det_count > 1) - 1
    pair_shared = np.where(shared, shared_ids[det_inv], -1)
    n_shared = int((det_count > 1).sum())

    # Ground truths competing for a detection keep their file order within the frame: they
    # go in rounds by rank; all others (and rank 0) go in the first round.
    step = np.zeros(len(starts), dtype=np.int64)
    conflicted = np.flatnonzero(np.logical_or.reduceat(shared, starts))
    if conflicted.size:
        fr = gt_frame[gts[conflicted]]
        first = np.concatenate([[True], fr[1:] != fr[:-1]])
        run_start = np.maximum.accumulate(np.where(first, np.arange(conflicted.size), 0))
        step[conflicted] = np.arange(conflicted.size) - run_start
    n_steps = int(step.max()) + 1
    pair_step = step[group]
    taken = np.zeros((n_t, n_shared), dtype=bool)
    pick = np.full((n_t, len(starts)), -1, dtype=np.int64)
    for s in range(n_steps):
        sel = np.flatnonzero(pair_step == s) if n_steps > 1 else np.arange(n_p)
        g_sel = group[sel]
        sub_starts = np.flatnonzero(np.concatenate([[True], g_sel[1:] != g_sel[:-1]]))
        av = avail[:, sel]
        if s > 0:
            sid = pair_shared[sel]
            m = sid >= 0
            av[:, m] &= ~taken[:, sid[m]]
        pos = np.where(av, np.arange(sel.size), sel.size)
        best = np.minimum.reduceat(pos, sub_starts, axis=1)  # (T, groups in this round)
        found = best < sel.size
        chosen = np.where(found, sel[np.minimum(best, sel.size - 1)], -1)
        pick[:, g_sel[sub_starts]] = chosen
        if s + 1 < n_steps:
            tt, gg = np.nonzero(found)
            sid = pair_shared[chosen[tt, gg]]
            m = sid >= 0
            taken[tt[m], sid[m]] = True
    return gts, pick


# ---- thresholds and AP -------------------------------------------------------------------


def _thresholds(scores: np.ndarray, n_gt: int) -> np.ndarray:
    """The devkit's score thresholds: scores (K,) of the true positives -> (<= 41,) descending.

    Walks the sorted scores and keeps one where its recall is at least as close to the next
    recall step as the following score's; the same float arithmetic as the devkit, so ties
    fall the same way."""
    v = np.sort(np.asarray(scores, dtype=np.float64))[::-1]
    n = v.size
    if n == 0:
        return v
    i = np.arange(n)
    l_recall = (i + 1) / float(n_gt)
    r_recall = np.where(i < n - 1, (i + 2) / float(n_gt), l_recall)
    step = 1.0 / (N_SAMPLE_PTS - 1.0)
    out = []
    current = 0.0
    start = 0
    while start < n:
        take = ~((r_recall[start:] - current) < (current - l_recall[start:]))
        take[-1] = True
        j = start + int(np.argmax(take))
        out.append(v[j])
        current += step
        start = j + 1
    return np.array(out)


def _right_max(values: np.ndarray, k: int) -> np.ndarray:
    """The devkit's interpolation: values[i] = max(values[i:]) for i < k, as std::max_element
    (a NaN first element stays NaN, later NaNs are passed over). values (41,) -> (41,)."""
    out = values.copy()
    if k == 0:
        return out
    suffix = np.fmax.accumulate(values[::-1])[::-1]  # NaN-skipping max of values[i:]
    head = values[:k]
    out[:k] = np.where(np.isnan(head), np.nan, np.fmax(head, suffix[:k]))
    return out


def _ap(precision: np.ndarray) -> dict[str, float]:
    """precision (41,) -> {"R11": mean of samples 0, 4, .., 40, "R40": mean of 1..40}, percent."""
    return {"R11": float(precision[0::4].sum() / 11 * 100),
            "R40": float(precision[1:].sum() / 40 * 100)}


# ---- one class, metric, threshold, difficulty --------------------------------------------


@dataclass
class _ClassData:
    """What the passes need about one class, over all frames."""

    gt_frame: np.ndarray          # (N_gt,) all ground truths
    gt_alpha: np.ndarray          # (N_gt,)
    ign_gt: list                  # per difficulty (N_gt,) int: 0 valid, 1 ignored, -1 other
    ign_det: list                 # per difficulty (N_dt,) int: 0 valid, 1 ignored, -1 other
    det_score: np.ndarray         # (N_dt,)
    det_alpha: np.ndarray         # (N_dt,)
    pg: np.ndarray                # (P,) candidate pairs: ground truth
    pd: np.ndarray                # (P,) candidate pairs: detection
    overlap: dict                 # metric -> (P,)
    dc_det: np.ndarray            # (Q,) detection of each (DontCare, detection) pair
    dc_overlap: dict              # metric -> (Q,) over the detection's own area


def _evaluate_one(cd: _ClassData, metric: str, thr: float, diff: int, with_aos: bool):
    """Both devkit passes for one class, box metric, overlap threshold and difficulty.

    Returns (precision (41,), aos (41,) or None, recall (41,), thresholds (41,))."""
    ign_gt, ign_det = cd.ign_gt[diff], cd.ign_det[diff]
    n_gt = int((ign_gt == 0).sum())
    keep = (cd.overlap[metric] > thr) & (ign_det[cd.pd] != -1)
    pg, pd = cd.pg[keep], cd.pd[keep]
    ov = cd.overlap[metric][keep]
    score = cd.det_score[pd]

    # Pass 1: every ground truth takes its highest-scoring free candidate; the scores of the
    # true positives set the thresholds.
    c1 = score > _NO_DETECTION
    order = np.lexsort((pd[c1], -score[c1], pg[c1]))
    pg1, pd1 = pg[c1][order], pd[c1][order]
    gts, pick = _greedy(pg1, pd1, np.ones((1, pg1.size), dtype=bool), cd.gt_frame)
    p = pick[0]
    got = p >= 0
    g, d = gts[got], pd1[p[got]]
    tp_scores = cd.det_score[d[(ign_gt[g] == 0) & (ign_det[d] == 0)]]
    # The devkit's walk yields at most 41 thresholds; the slice only guards its vector size.
    thresholds = _thresholds(tp_scores, n_gt)[:N_SAMPLE_PTS]
    k = thresholds.size
    precision = np.zeros(N_SAMPLE_PTS)
    recall = np.full(N_SAMPLE_PTS, np.nan)
    thr_out = np.full(N_SAMPLE_PTS, np.nan)
    if k == 0:
        return precision, (np.zeros(N_SAMPLE_PTS) if with_aos else None), recall, thr_out

    # Pass 2, all thresholds at once: a ground truth prefers the free non-ignored candidate of
    # largest overlap (earliest on ties), else the earliest ignored (too small) one; detections
    # scoring below the threshold do not take part.
    is_valid_det = ign_det[pd] == 0
    order = np.lexsort((pd, np.where(is_valid_det, -ov, 0.0), ~is_valid_det, pg))
    pg2, pd2 = pg[order], pd[order]
    avail = cd.det_score[pd2][None, :] >= thresholds[:, None]
    gts, pick = _greedy(pg2, pd2, avail, cd.gt_frame)
    got = pick >= 0
    d = pd2[np.where(got, pick, 0)]                      # (T, G)
    gt_valid = (ign_gt[gts] == 0)[None, :]
    d_valid = ign_det[d] == 0
    tp_mask = got & gt_valid & d_valid
    tp = tp_mask.sum(axis=1)
    fn = n_gt - (got & gt_valid).sum(axis=1)

    # False positives: valid detections above the threshold that no ground truth took, less
    # those inside a DontCare region (an untaken one is never taken by a ground truth).
    dc_hit = np.zeros(cd.det_score.size, dtype=bool)
    if cd.dc_det.size:
        dc_hit[cd.dc_det[cd.dc_overlap[metric] > thr]] = True
    eligible = (ign_det == 0) & ~dc_hit
    elig_scores = np.sort(cd.det_score[eligible])
    n_eligible = elig_scores.size - np.searchsorted(elig_scores, thresholds, side="left")
    n_taken_eligible = (got & d_valid & ~dc_hit[d]).sum(axis=1)
    fp = n_eligible - n_taken_eligible

    thr_out[:k] = thresholds
    with np.errstate(divide="ignore", invalid="ignore"):
        precision[:k] = tp / (tp + fp)
        recall[:k] = tp / (tp + fn)
    precision = _right_max(precision, k)
    aos = None
    if with_aos:
        delta = cd.gt_alpha[np.broadcast_to(gts[None, :], d.shape)] - cd.det_alpha[d]
        sim = np.where(tp_mask, (1.0 + np.cos(delta)) / 2.0, 0.0).sum(axis=1)
        aos = np.zeros(N_SAMPLE_PTS)
        with np.errstate(divide="ignore", invalid="ignore"):
            aos[:k] = sim / (tp + fp)
        aos = _right_max(aos, k)
    return precision, aos, recall, thr_out


# ---- the evaluation ----------------------------------------------------------------------


def _eval_flags(det: _Flat, cls: str) -> dict[str, bool]:
    """The devkit evaluates a class in a metric only if at least one of its detections has
    valid fields for it."""
    m = det.type == cls.lower()
    x, y, z, h, w, l, _ = det.box3d[m].T
    return {
        "bbox": bool(np.any(det.bbox[m, 0] >= 0)),
        "bev": bool(np.any((x != _INVALID_3D) & (z != _INVALID_3D) & (w > 0) & (l > 0))),
        "3d": bool(np.any((x != _INVALID_3D) & (y != _INVALID_3D) & (z != _INVALID_3D)
                          & (h > 0) & (w > 0) & (l > 0))),
    }


def _class_data(gt: _Flat, det: _Flat, cls: str, n_frames: int) -> _ClassData:
    """cleanData for all difficulties, plus the candidate pairs and their overlaps."""
    name = cls.lower()
    neighbour = NEIGHBOUR[cls]
    valid_class = np.full(len(gt.type), -1, dtype=np.int64)
    valid_class[gt.type == neighbour] = 0
    valid_class[gt.type == name] = 1
    height = gt.bbox[:, 3] - gt.bbox[:, 1]
    ign_gt = []
    for diff in range(3):
        ignore = ((gt.occluded > MAX_OCCLUSION[diff]) | (gt.truncated > MAX_TRUNCATION[diff])
                  | (height <= MIN_HEIGHT[diff]))
        ign_gt.append(np.where(valid_class == 1, np.where(ignore, 1, 0),
                               np.where(valid_class == 0, 1, -1)).astype(np.int64))
    # The devkit casts the detection height to int before comparing; for the integer
    # minimum heights that equals comparing the float.
    det_height = np.abs(det.bbox[:, 1] - det.bbox[:, 3])
    det_is_class = det.type == name
    ign_det = [np.where(det_height < MIN_HEIGHT[diff], 1, np.where(det_is_class, 0, -1))
               .astype(np.int64) for diff in range(3)]

    # Candidates over all difficulties: ground truths of the class or its neighbour;
    # detections of the class or too small for some difficulty (small detections of any type
    # are "ignored" detections that can absorb a ground truth).
    min_overlap = min(min(MIN_OVERLAP[s][cls]) for s in SETS)
    g_idx = np.flatnonzero(valid_class >= 0)
    d_idx = np.flatnonzero(det_is_class | (det_height < max(MIN_HEIGHT)))
    pg, pd, overlap = _overlapping_pairs(det, gt, g_idx, d_idx, n_frames, "union", min_overlap)
    dc_idx = np.flatnonzero(gt.type == "dontcare")
    _, pdd, dc_overlap = _overlapping_pairs(det, gt, dc_idx, np.flatnonzero(det_is_class),
                                            n_frames, "det", min_overlap)
    return _ClassData(gt_frame=gt.frame, gt_alpha=gt.alpha, ign_gt=ign_gt, ign_det=ign_det,
                      det_score=det.score, det_alpha=det.alpha, pg=pg, pd=pd, overlap=overlap,
                      dc_det=pdd, dc_overlap=dc_overlap)


def evaluate_labels(gt: list[Labels], dt: list[Labels],
                    classes: tuple[str, ...] = CLASSES) -> EvalResult:
    """The KITTI object evaluation of in-memory frames.

    gt: one `Labels` per frame (label_2 contents, DontCare included); dt: the detections of the
    same frames, same order, each with a score. classes: a subset of Car, Pedestrian, Cyclist.
    Raises ValueError for mismatched lengths, unknown classes or detections without a score."""
    t0 = time.perf_counter()
    classes = _canonical_classes(classes)
    gt, dt = list(gt), list(dt)
    if len(gt) != len(dt):
        raise ValueError(f"{len(gt)} ground-truth frames but {len(dt)} detection frames")
    for i, f in enumerate(dt):
        if len(f) and np.any(np.isnan(np.asarray(f.score, dtype=np.float64))):
            raise ValueError(f"detections of frame {i} lack a score (result files need 16 "
                             f"fields per line)")
    n_frames = len(gt)
    g, d = _flatten(gt), _flatten(dt)
    aos_ok = not bool(np.any(d.alpha == _INVALID_ALPHA))
    timings = {"prepare": time.perf_counter() - t0, "overlaps": 0.0, "matching": 0.0}

    ap = {s: {c: {m: {"R11": {}, "R40": {}} for m in METRICS} for c in classes} for s in SETS}
    curves = {s: {c: {} for c in classes} for s in SETS}
    evaluated, num_valid_gt = {}, {}
    for cls in classes:
        t1 = time.perf_counter()
        cd = _class_data(g, d, cls, n_frames)
        t2 = time.perf_counter()
        timings["overlaps"] += t2 - t1
        flags = _eval_flags(d, cls)
        flags["aos"] = flags["bbox"] and aos_ok
        evaluated[cls] = flags
        num_valid_gt[cls] = {name: int((cd.ign_gt[k] == 0).sum())
                             for k, name in enumerate(DIFFICULTIES)}
        cache: dict[tuple[str, float], tuple] = {}
        for s in SETS:
            for mi, metric in enumerate(_BOX_METRICS):
                thr = MIN_OVERLAP[s][cls][mi]
                with_aos = metric == "bbox" and flags["aos"]
                if not flags[metric]:
                    runs = None
                elif (metric, thr) in cache:
                    runs = cache[(metric, thr)]
                else:
                    runs = [_evaluate_one(cd, metric, thr, k, with_aos) for k in range(3)]
                    cache[(metric, thr)] = runs
                out = [(metric, 0)] + ([("aos", 1)] if metric == "bbox" else [])
                for name, which in out:
                    if runs is None or (name == "aos" and not with_aos):
                        curves[s][cls][name] = None
                        for r in ("R11", "R40"):
                            ap[s][cls][name][r] = {dn: None for dn in DIFFICULTIES}
                        continue
                    prec = np.stack([r[0] if which == 0 else r[1] for r in runs])
                    curves[s][cls][name] = Curve(precision=prec,
                                                 recall=np.stack([r[2] for r in runs]),
                                                 thresholds=np.stack([r[3] for r in runs]))
                    for k, dn in enumerate(DIFFICULTIES):
                        vals = _ap(prec[k])
                        ap[s][cls][name]["R11"][dn] = vals["R11"]
                        ap[s][cls][name]["R40"][dn] = vals["R40"]
        timings["matching"] += time.perf_counter() - t2
    timings["total"] = time.perf_counter() - t0
    return EvalResult(classes=classes, ap=ap, num_valid_gt=num_valid_gt, curves=curves,
                      evaluated=evaluated, num_frames=n_frames, num_gt=len(g.type),
                      num_dt=len(d.type), timings=timings)


def _label_dir(gt: Path) -> Path:
    gt = Path(gt)
    if (gt / "training" / "label_2").is_dir():
        return gt / "training" / "label_2"
    if gt.is_dir():
        return gt
    raise FileNotFoundError(f"{gt}: no such ground-truth folder (a label_2 folder or a KITTI "
                            f"root holding training/label_2)")


def _pred_dir(pred: Path) -> Path:
    pred = Path(pred)
    if not pred.is_dir():
        raise FileNotFoundError(f"{pred}: no such result folder")
    # The devkit reads results/SHA/data/; accept that layout too.
    if not any(pred.glob("*.txt")) and (pred / "data").is_dir():
        return pred / "data"
    return pred


def _read_results(path: Path) -> Labels:
    labels = read_labels(path)
    if len(labels) and np.any(np.isnan(labels.score)):
        line = int(np.flatnonzero(np.isnan(labels.score))[0]) + 1
        raise ValueError(f"{path}: object {line} has no score (result files need 16 fields "
                         f"per line: the 15 of a label and the score)")
    return labels


def evaluate(gt: Path, pred: Path, split_file: Path | None = None,
             classes: tuple[str, ...] = CLASSES, *, missing: str = "error") -> EvalResult:
    """The KITTI object evaluation of result files against label files.

    gt: a label folder (NNNNNN.txt) or a KITTI root (then ROOT/training/label_2). pred: a folder
    of result files named like the labels (or holding them in data/, as the devkit's layout).
    split_file: an ImageSets file; only its frames are evaluated (all label files otherwise).
    missing: what a frame without a result file means: "error" (the devkit's behaviour: it
    stops; here FileNotFoundError naming the file) or "empty" (no detections in that frame).
    A missing label file is always a FileNotFoundError; malformed files a ValueError naming
    the file and line."""
    if missing not in ("error", "empty"):
        raise ValueError(f"missing must be 'error' or 'empty', got {missing!r}")
    classes = _canonical_classes(classes)
    label_dir = _label_dir(Path(gt))
    pred_dir = _pred_dir(Path(pred))
    if split_file is not None:
        split_file = Path(split_file)
        if not split_file.is_file():
            raise FileNotFoundError(f"{split_file}: no such split file")
        ids = read_image_set(split_file)
    else:
        ids = sorted(p.stem for p in label_dir.glob("*.txt"))
    if not ids:
        raise ValueError(f"no frames to evaluate: {split_file if split_file else label_dir} "
                         f"lists none")
    gts, dts = [], []
    for fid in ids:
        gpath = label_dir / f"{fid}.txt"
        if not gpath.is_file():
            raise FileNotFoundError(f"{gpath}: ground-truth label file missing for frame {fid}")
        gts.append(read_labels(gpath))
        ppath = pred_dir / f"{fid}.txt"
        if ppath.is_file():
            dts.append(_read_results(ppath))
        elif missing == "empty":
            dts.append(Labels())
        else:
            raise FileNotFoundError(f"{ppath}: result file missing for frame {fid} (write an "
                                    f"empty file for a frame without detections)")
    return evaluate_labels(gts, dts, classes)


# ---- reporting ---------------------------------------------------------------------------


def _fmt(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"


def format_table(result: EvalResult) -> str:
    """The results as text, in the layout the devkit's Python ports print and KITTI papers
    quote: per class and overlap set an "AP@" (R11) and an "AP_R40@" block, each with bbox /
    bev / 3d / aos rows of easy, moderate, hard AP in percent ("n/a": not evaluated)."""
    lines = [f"KITTI object evaluation: {result.num_frames} frames, {result.num_gt} labelled "
             f"objects, {result.num_dt} detections"]
    for cls in result.classes:
        n = result.num_valid_gt[cls]
        lines.append("")
        lines.append(f"{cls}: valid ground truths (easy, moderate, hard): {n['easy']}, "
                     f"{n['moderate']}, {n['hard']}")
        for s in SETS:
            thr = ", ".join(f"{t:.2f}" for t in MIN_OVERLAP[s][cls])
            for r, tag in (("R11", "AP"), ("R40", "AP_R40")):
                lines.append(f"{cls} {tag}@{thr}:")
                for m in METRICS:
                    vals = result.ap[s][cls][m][r]
                    lines.append(f"{m:<4} AP:" + ", ".join(_fmt(vals[d]) for d in DIFFICULTIES))
    return "\n".join(lines) + "\n"


def plot_pr_curves(result: EvalResult, out_dir: Path) -> list[Path]:
    """Precision-recall PNGs: per class and overlap set, BEV and 3D side by side, one curve per
    difficulty, on the devkit's recall axis (threshold i at i / 40). Returns the paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    colours = {"easy": "tab:green", "moderate": "tab:blue", "hard": "tab:red"}
    for cls in result.classes:
        for s in SETS:
            fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
            thr = MIN_OVERLAP[s][cls]
            for ax, metric, title, t in ((axes[0], "bev", "Bird's eye view", thr[1]),
                                         (axes[1], "3d", "3D", thr[2])):
                curve = result.curves[s][cls][metric]
                if curve is None:
                    ax.text(0.5, 0.5, "not evaluated\n(no valid detections of this class)",
                            ha="center", va="center", transform=ax.transAxes)
                else:
                    for k, dn in enumerate(DIFFICULTIES):
                        ap40 = result.ap[s][cls][metric]["R40"][dn]
                        ax.plot(curve.recall_axis, curve.precision[k], color=colours[dn],
                                lw=2, label=f"{dn.capitalize()} (AP_R40 {ap40:.2f})")
                    ax.legend(loc="lower left")
                ax.set_xlim(0, 1)
                ax.set_ylim(0, 1.02)
                ax.set_xlabel("Recall")
                ax.set_ylabel("Precision")
                ax.set_title(f"{cls}, {title} (IoU > {t:g})")
                ax.grid(alpha=0.3)
            fig.tight_layout()
            path = out_dir / f"pr_{cls.lower()}_{s}.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            paths.append(path)
    return paths
