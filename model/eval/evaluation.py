"""The KITTI object evaluation, rule for rule as the official devkit's `evaluate_object.cpp`
(the 2019+ version: 2D / bird's-eye / 3D boxes and AOS, 41 recall samples, R11 and R40).

NumPy only. See docs/evaluation.md for the protocol as implemented, each devkit quirk it
keeps, and the JSON layout. The matching of detections to objects, batched over frames and
score thresholds (the results are the same as the devkit's loops, not approximated), is in
`matching`; the text table and the pictures in `report`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from yolo3d.model.eval.matching import (BOX_METRICS, ObjectArrays, greedy_assignment, object_arrays,
                                        overlapping_pairs)
from yolo3d.model.kitti import Labels, read_labels
from yolo3d.model.results import split_frame_ids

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


# ---- input checks ----------------------------------------------------------------------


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
    gts, pick = greedy_assignment(pg1, pd1, np.ones((1, pg1.size), dtype=bool), cd.gt_frame)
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
    gts, pick = greedy_assignment(pg2, pd2, avail, cd.gt_frame)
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


def _eval_flags(det: ObjectArrays, cls: str) -> dict[str, bool]:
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


def _class_data(gt: ObjectArrays, det: ObjectArrays, cls: str, n_frames: int) -> _ClassData:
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
    pg, pd, overlap = overlapping_pairs(det, gt, g_idx, d_idx, n_frames, "union", min_overlap)
    dc_idx = np.flatnonzero(gt.type == "dontcare")
    _, pdd, dc_overlap = overlapping_pairs(det, gt, dc_idx, np.flatnonzero(det_is_class),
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
    g, d = object_arrays(gt), object_arrays(dt)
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
            for mi, metric in enumerate(BOX_METRICS):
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
    split_file: an ImageSets file, or the name of one in gt's ImageSets/ ('val'); only its
    frames are evaluated (all label files otherwise).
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
        ids = split_frame_ids(Path(gt), split_file)  # as `yolo3d predict --split` reads it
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
