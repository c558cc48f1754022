"""Which detection meets which object: the devkit's matching, batched over frames.

The objects of all frames are flattened into one set of arrays (`ObjectArrays`); overlaps are
computed only on the sparse (object, detection) pairs of the same frame whose circumscribed
circles meet; the greedy assignment (ground truths in file order, each taking its preferred
free detection) resolves every ground truth without a contested candidate at once and the
others in rounds, one per rank within their frame, for all score thresholds together.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from yolo3d.model.iou import (camera_boxes, camera_to_bev, intersection_over_first_2d_pairs,
                              iou_2d_pairs, iou_3d_camera_from_bev, rect_intersection_area_pairs)
from yolo3d.model.kitti import Labels

BOX_METRICS = ("bbox", "bev", "3d")


# ---- the objects as arrays ----------------------------------------------------------------


@dataclass
class ObjectArrays:
    """The objects of all frames in one set of arrays, frame by frame in file order."""

    frame: np.ndarray       # (N,) int frame index
    type: np.ndarray        # (N,) str, lower case
    truncated: np.ndarray   # (N,)
    occluded: np.ndarray    # (N,) int
    alpha: np.ndarray       # (N,)
    bbox: np.ndarray        # (N, 4)
    box3d: np.ndarray       # (N, 7) camera boxes x, y, z, h, w, l, ry
    score: np.ndarray       # (N,)


def object_arrays(frames: list[Labels]) -> ObjectArrays:
    """One Labels per frame -> their objects as N rows of arrays, frame by frame."""
    counts = np.array([len(f) for f in frames], dtype=np.int64)
    all_ = Labels.concatenate(frames) if len(frames) else Labels()
    types = np.array([str(t).lower() for t in all_.type], dtype=object)
    return ObjectArrays(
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


def overlapping_pairs(det: ObjectArrays, other: ObjectArrays, o_idx: np.ndarray, d_idx: np.ndarray,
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
        return empty, empty, {m: np.zeros(0) for m in BOX_METRICS}
    return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
            {m: np.concatenate([p[2][m] for p in parts]) for m in BOX_METRICS})


def _pair_overlaps(det: ObjectArrays, other: ObjectArrays, pd: np.ndarray, po: np.ndarray,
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


def greedy_assignment(pair_gt: np.ndarray, pair_det: np.ndarray, avail: np.ndarray,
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
