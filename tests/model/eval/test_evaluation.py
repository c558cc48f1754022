"""The KITTI object evaluation: hand-computed expectations for each devkit rule, a literal
per-frame transcription of the devkit's loops as a reference on random scenes, and the file
level API on the real sample labels."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

from tests.model.eval.frames import dontcare, frame, obj, perfect_frames
from yolo3d.model import geometry
from yolo3d.model.eval.evaluation import (CLASSES, DIFFICULTIES, METRICS, MIN_OVERLAP, SETS,
                                          EvalResult, evaluate, evaluate_labels)
from yolo3d.model.kitti import Labels, format_labels, parse_labels, read_labels


def ap(result: EvalResult, cls="Car", metric="bbox", r="R40", diff="moderate", s="strict"):
    return result.ap[s][cls][metric][r][diff]


# ---- how few ground truths sample the recall axis ----------------------------------------


def test_single_perfect_detection_samples_only_threshold_zero():
    """The devkit fills precision sample i with score threshold i: one ground truth gives one
    threshold, so sample 0 is 1 and samples 1..40 stay 0."""
    r = evaluate_labels(*perfect_frames(1))
    for m in METRICS:
        for d in DIFFICULTIES:
            assert ap(r, metric=m, r="R40", diff=d) == 0.0
            assert ap(r, metric=m, r="R11", diff=d) == pytest.approx(100 / 11)
    assert r.num_valid_gt["Car"] == {"easy": 1, "moderate": 1, "hard": 1}
    np.testing.assert_array_equal(r.curves["strict"]["Car"]["3d"].precision[0],
                                  [1.0] + [0.0] * 40)


@pytest.mark.parametrize("n, r40, r11", [
    (2, 100 * 1 / 40, 100 * 1 / 11),      # thresholds 0, 1 -> samples 0, 1 are 1
    (3, 100 * 2 / 40, 100 * 1 / 11),
    (40, 100 * 39 / 40, 100 * 10 / 11),   # 40 thresholds, sample 40 stays 0
    (80, 100.0, 100.0),                   # 41 thresholds: every sample is 1
])
def test_perfect_detections_with_few_ground_truths(n, r40, r11):
    r = evaluate_labels(*perfect_frames(n))
    assert ap(r, r="R40") == pytest.approx(r40)
    assert ap(r, r="R11") == pytest.approx(r11)


def test_partial_recall_with_three_ground_truths():
    """3 cars, two found (scores .9 and .7), a false positive at .8: thresholds .9 and .7 give
    precision 1 and 2/3."""
    gt = [frame(obj(), obj(x=5.0), obj(x=-5.0))]
    dt = [frame(obj(score=0.9), obj(x=5.0, score=0.7), obj(x=12.0, bbox=(400, 100, 500, 160),
                                                            score=0.8))]
    r = evaluate_labels(gt, dt)
    assert ap(r, metric="3d", r="R40") == pytest.approx(100 * (2 / 3) / 40)
    assert ap(r, metric="3d", r="R11") == pytest.approx(100 / 11)
    # The false positive above both thresholds pulls sample 0 down to max(1/2, 2/3).
    dt[0] = frame(obj(score=0.9), obj(x=5.0, score=0.7), obj(x=12.0, bbox=(400, 100, 500, 160),
                                                              score=0.95))
    r = evaluate_labels(gt, dt)
    assert ap(r, metric="3d", r="R11") == pytest.approx(100 * (2 / 3) / 11)
    assert ap(r, metric="3d", r="R40") == pytest.approx(100 * (2 / 3) / 40)


def test_half_recall_with_many_ground_truths():
    """80 cars, 40 found: thresholds at true positives 0, 1, 3, .., 39 (21 of them)."""
    gt, dt = perfect_frames(80)
    for i in range(80):
        dt[i] = frame(obj(score=1 - i / 100)) if i < 40 else frame()
    r = evaluate_labels(gt, dt)
    assert ap(r, r="R40") == pytest.approx(100 * 20 / 40)
    assert ap(r, r="R11") == pytest.approx(100 * 6 / 11)
    th = r.curves["strict"]["Car"]["bbox"].thresholds[1]
    np.testing.assert_allclose(th[:21], [1 - i / 100 for i in [0] + list(range(1, 40, 2))])
    assert np.all(np.isnan(th[21:]))


# ---- scores, false positives ------------------------------------------------------------


def test_false_positive_counts_only_at_thresholds_below_its_score():
    gt, dt = perfect_frames(80, score=0.5)
    far_fp = obj(x=10.0, bbox=(600, 100, 700, 160), score=0.9)
    dt[0] = frame(obj(score=0.5), far_fp)
    r = evaluate_labels(gt, dt)
    for m in ("bbox", "bev", "3d"):
        assert ap(r, metric=m, r="R40") == pytest.approx(100 * 80 / 81)
        assert ap(r, metric=m, r="R11") == pytest.approx(100 * 80 / 81)
    # Below every threshold (all 0.5), it never counts.
    dt[0] = frame(obj(score=0.5), obj(x=10.0, bbox=(600, 100, 700, 160), score=0.1))
    r = evaluate_labels(gt, dt)
    assert ap(r, metric="3d", r="R40") == pytest.approx(100.0)


def test_ordering_by_score_with_a_false_positive_in_the_middle():
    """True positives score 1.00, 0.99, .., 0.21; a false positive at 0.795 sits after 21 of
    them. Thresholds are true positives 0, 1, 3, 5, .., 79: samples 0..10 keep precision 1,
    the rest interpolate to the best later precision 80/81."""
    gt, dt = perfect_frames(80)
    for i in range(80):
        dt[i] = frame(obj(score=1 - i / 100))
    dt[5] = frame(obj(score=1 - 5 / 100), obj(x=10.0, bbox=(600, 100, 700, 160), score=0.795))
    r = evaluate_labels(gt, dt)
    prec = r.curves["strict"]["Car"]["bbox"].precision[1]
    np.testing.assert_allclose(prec[:11], 1.0)
    np.testing.assert_allclose(prec[11:], 80 / 81)
    assert ap(r, r="R40") == pytest.approx(100 * (10 + 30 * 80 / 81) / 40)
    assert ap(r, r="R11") == pytest.approx(100 * (3 + 8 * 80 / 81) / 11)


def test_duplicate_detection_is_a_false_positive():
    gt, dt = perfect_frames(80)
    dt[3] = frame(obj(score=0.5), obj(score=0.6))  # two on the same car: the first match wins
    r = evaluate_labels(gt, dt)
    assert ap(r, metric="3d", r="R40") == pytest.approx(100 * 80 / 81)


# ---- DontCare, neighbours, difficulties, small detections --------------------------------


def test_detection_in_dontcare_region_is_ignored_in_2d_only():
    gt, dt = perfect_frames(80)
    region = (600.0, 90.0, 800.0, 200.0)
    gt[0] = frame(obj(), dontcare(region))
    dt[0] = frame(obj(score=0.5), obj(x=10.0, bbox=(620, 100, 720, 160), score=0.9))
    r = evaluate_labels(gt, dt)
    for s in SETS:
        assert ap(r, metric="bbox", s=s) == pytest.approx(100.0)
        assert ap(r, metric="aos", s=s) == pytest.approx(100.0)
        assert ap(r, metric="bev", s=s) == pytest.approx(100 * 80 / 81)
        assert ap(r, metric="3d", s=s) == pytest.approx(100 * 80 / 81)
    # Only 60 % of the detection inside the region (not above Car's 0.7): a false positive.
    dt[0] = frame(obj(score=0.5), obj(x=10.0, bbox=(560, 100, 660, 160), score=0.9))
    r = evaluate_labels(gt, dt)
    assert ap(r, metric="bbox") == pytest.approx(100 * 80 / 81)


def test_van_detected_as_car_is_neither_hit_nor_false_positive():
    gt, dt = perfect_frames(80)
    van = dict(x=10.0, bbox=(600, 100, 700, 160))
    gt[0] = frame(obj(), obj("Van", **van))
    dt[0] = frame(obj(score=0.5), obj(**van, score=0.9))
    r = evaluate_labels(gt, dt)
    assert r.num_valid_gt["Car"]["moderate"] == 80
    for m in ("bbox", "bev", "3d"):
        assert ap(r, metric=m) == pytest.approx(100.0)
    # A Truck is no neighbour of Car: the same detection is a false positive.
    gt[0] = frame(obj(), obj("Truck", **van))
    r = evaluate_labels(gt, dt)
    assert ap(r, metric="3d") == pytest.approx(100 * 80 / 81)
    # Person_sitting is Pedestrian's neighbour; Cyclist has none.
    gt = [frame(obj("Person_sitting", bbox=(100, 100, 130, 160), dims=(1.2, 0.6, 0.8)))]
    dt = [frame(obj("Pedestrian", bbox=(100, 100, 130, 160), dims=(1.2, 0.6, 0.8), score=0.9))]
    r = evaluate_labels(gt, dt, classes=("Pedestrian",))
    assert r.num_valid_gt["Pedestrian"]["hard"] == 0
    curve = r.curves["strict"]["Pedestrian"]["bbox"]
    assert np.all(np.isnan(curve.thresholds)) and np.all(curve.precision == 0)  # no FP either
    assert ap(r, cls="Pedestrian", r="R11", diff="hard") == 0.0


def test_class_names_are_case_insensitive():
    gt, dt = perfect_frames(80)
    gt = [frame(obj("CAR")) for _ in range(80)]
    dt = [frame(obj("car", score=0.5)) for _ in range(80)]
    r = evaluate_labels(gt, dt, classes=("car",))
    assert r.classes == ("Car",)
    assert ap(r, metric="3d") == pytest.approx(100.0)


def test_difficulty_by_height_occlusion_and_truncation():
    def box(h):
        return (100.0, 100.0, 200.0, 100.0 + h)

    # (height px, occlusion, truncation) -> counted in (easy, moderate, hard)
    cases = [((41, 0, 0.0), (1, 1, 1)), ((40, 0, 0.0), (0, 1, 1)), ((26, 0, 0.0), (0, 1, 1)),
             ((25, 0, 0.0), (0, 0, 0)), ((60, 1, 0.0), (0, 1, 1)), ((60, 2, 0.0), (0, 0, 1)),
             ((60, 3, 0.0), (0, 0, 0)), ((60, 0, 0.15), (1, 1, 1)), ((60, 0, 0.16), (0, 1, 1)),
             ((60, 0, 0.31), (0, 0, 1)), ((60, 0, 0.51), (0, 0, 0))]
    for (h, occ, trunc), expected in cases:
        gt = [frame(obj(bbox=box(h), occ=occ, trunc=trunc))]
        dt = [frame(obj(bbox=box(h), score=0.9))]
        r = evaluate_labels(gt, dt, classes=("Car",))
        got = tuple(r.num_valid_gt["Car"][d] for d in DIFFICULTIES)
        assert got == expected, (h, occ, trunc)
        # Counted: found (R11 = 100 / 11); not counted: neither hit nor false positive (0).
        for d, e in zip(DIFFICULTIES, expected):
            assert ap(r, r="R11", diff=d) == pytest.approx(100 / 11 if e else 0.0)


def test_detections_below_the_minimum_height_are_ignored():
    gt, dt = perfect_frames(80)
    small_fp = obj(x=10.0, bbox=(600, 100, 700, 130), score=0.9)  # 30 px: < 40, >= 25
    dt[0] = frame(obj(score=0.5), small_fp)
    r = evaluate_labels(gt, dt)
    assert ap(r, metric="bev", diff="easy") == pytest.approx(100.0)
    assert ap(r, metric="bev", diff="moderate") == pytest.approx(100 * 80 / 81)


def test_small_detection_of_another_class_can_absorb_a_ground_truth():
    """A devkit quirk: a detection below the minimum height is 'ignored' whatever its type,
    and the threshold pass takes the highest-scoring candidate, ignored or not. A small
    Pedestrian detection on a car's 3D box thus hides the car's true hit in easy BEV / 3D."""
    gt = [frame(obj())]
    small_ped = obj("Pedestrian", bbox=(140, 120, 160, 155), score=0.9)  # 35 px, car's 3D box
    dt = [frame(obj(score=0.5), small_ped)]
    r = evaluate_labels(gt, dt, classes=("Car",))
    for m in ("bev", "3d"):
        assert ap(r, metric=m, r="R11", diff="easy") == 0.0
        assert ap(r, metric=m, r="R11", diff="moderate") == pytest.approx(100 / 11)
    assert ap(r, metric="bbox", r="R11", diff="easy") == pytest.approx(100 / 11)


# ---- thresholds: strict and loose --------------------------------------------------------


def test_loose_and_strict_overlap_thresholds():
    """A car shifted 1 m along its 4 m length: BEV and 3D IoU 3/5 = 0.6, 2D box exact."""
    gt, _ = perfect_frames(80)
    dt = [frame(obj(x=1.0, score=0.5)) for _ in range(80)]
    r = evaluate_labels(gt, dt, classes=("Car",))
    for m in ("bev", "3d"):
        assert ap(r, metric=m, s="strict") == 0.0
        assert ap(r, metric=m, s="loose") == pytest.approx(100.0)
    assert ap(r, metric="bbox", s="strict") == ap(r, metric="bbox", s="loose") == 100.0
    assert MIN_OVERLAP["strict"]["Car"] == (0.7, 0.7, 0.7)
    assert MIN_OVERLAP["loose"]["Pedestrian"] == (0.5, 0.25, 0.25)
    # Overlap must exceed the threshold strictly: 2D IoU exactly 0.7 is no match.
    dt = [frame(obj(bbox=(100, 100, 200, 142), score=0.5)) for _ in range(80)]  # 42 / 60
    gt = [frame(obj()) for _ in range(80)]
    r = evaluate_labels(gt, dt, classes=("Car",))
    assert ap(r, metric="bbox") == 0.0


# ---- AOS ---------------------------------------------------------------------------------


def test_aos_is_the_orientation_similarity_of_hits():
    gt, _ = perfect_frames(80)
    dt = [frame(obj(alpha=math.pi / 2, score=0.5)) for _ in range(80)]
    r = evaluate_labels(gt, dt)
    assert ap(r, metric="aos") == pytest.approx(50.0)
    assert ap(r, metric="bbox") == pytest.approx(100.0)


def test_an_alpha_of_minus_ten_anywhere_turns_aos_off():
    gt, dt = perfect_frames(80)
    dt[7] = frame(obj(score=0.5), obj("Pedestrian", alpha=-10, bbox=(0, 0, 10, 50), score=0.1))
    r = evaluate_labels(gt, dt)
    assert all(ap(r, metric="aos", diff=d) is None for d in DIFFICULTIES)
    assert not r.evaluated["Car"]["aos"]
    assert r.curves["strict"]["Car"]["aos"] is None
    assert ap(r, metric="bbox") == pytest.approx(100.0)


# ---- what is evaluated at all ------------------------------------------------------------


def test_class_without_detections_is_not_evaluated():
    gt = [frame(obj(), obj("Pedestrian", x=3.0, bbox=(300, 100, 330, 170), dims=(1.7, 0.6, 0.8)))]
    dt = [frame(obj(score=0.9))]
    r = evaluate_labels(gt, dt)
    assert r.evaluated["Pedestrian"] == {"bbox": False, "bev": False, "3d": False, "aos": False}
    assert ap(r, cls="Pedestrian", metric="3d") is None
    assert r.num_valid_gt["Pedestrian"]["easy"] == 1
    assert r.evaluated["Car"]["3d"]


def test_detections_without_valid_fields_switch_metrics_off():
    gt, _ = perfect_frames(3)
    # 2D-only results: 3D fields -1000 and sizes -1, as KITTI writes missing values.
    dt = [parse_labels("Car -1 -1 0.0 100 100 200 160 -1 -1 -1 -1000 -1000 -1000 -10 0.5")
          for _ in range(3)]
    r = evaluate_labels(gt, dt, classes=("Car",))
    assert r.evaluated["Car"] == {"bbox": True, "bev": False, "3d": False, "aos": True}
    assert ap(r, metric="bev") is None and ap(r, metric="bbox", r="R40") == pytest.approx(5.0)
    # Boxes left of the image (x1 < 0) everywhere: no 2D evaluation.
    dt = [frame(obj(bbox=(-5.0, 100.0, 200.0, 160.0), score=0.5)) for _ in range(3)]
    r = evaluate_labels(gt, dt, classes=("Car",))
    assert r.evaluated["Car"]["bbox"] is False and ap(r, metric="aos") is None
    assert ap(r, metric="3d", r="R40") == pytest.approx(5.0)


def test_in_memory_input_errors():
    gt, dt = perfect_frames(2)
    with pytest.raises(ValueError, match="2 ground-truth frames but 1"):
        evaluate_labels(gt, dt[:1])
    with pytest.raises(ValueError, match="unknown class 'Van'"):
        evaluate_labels(gt, dt, classes=("Van",))
    with pytest.raises(ValueError, match="frame 1 lack a score"):
        evaluate_labels(gt, [dt[0], frame(obj())])
    with pytest.raises(ValueError, match="no classes"):
        evaluate_labels(gt, dt, classes=())


# ---- the result's layout and reporting ---------------------------------------------------


def test_json_layout():
    r = evaluate_labels(*perfect_frames(80))
    j = json.loads(json.dumps(r.to_json()))
    assert set(j) == {"ap", "num_valid_gt"}
    assert set(j["ap"]) == {"strict", "loose"}
    assert set(j["ap"]["strict"]) == set(CLASSES)
    assert set(j["ap"]["loose"]["Car"]) == {"bbox", "bev", "3d", "aos"}
    assert set(j["ap"]["loose"]["Car"]["3d"]) == {"R11", "R40"}
    assert set(j["ap"]["loose"]["Car"]["3d"]["R40"]) == {"easy", "moderate", "hard"}
    assert j["ap"]["strict"]["Car"]["3d"]["R40"]["hard"] == pytest.approx(100.0)
    # No Cyclist detections: the devkit evaluates nothing; the JSON keeps floats (0.0) and the
    # result remembers that it was not evaluated.
    assert j["ap"]["strict"]["Cyclist"]["3d"]["R40"]["hard"] == 0.0
    assert r.ap["strict"]["Cyclist"]["3d"]["R40"]["hard"] is None
    assert all(isinstance(v, float) for s in j["ap"].values() for c in s.values()
               for m in c.values() for rr in m.values() for v in rr.values())
    assert j["num_valid_gt"] == {"Car": {"easy": 80, "moderate": 80, "hard": 80},
                                 "Pedestrian": {"easy": 0, "moderate": 0, "hard": 0},
                                 "Cyclist": {"easy": 0, "moderate": 0, "hard": 0}}


# ---- the devkit's loops, transcribed literally, as a reference ---------------------------

_MIN_H, _MAX_OCC, _MAX_TR = (40, 25, 25), (0, 1, 2), (0.15, 0.3, 0.5)


def _ref_overlap(metric, d, g, criterion):
    """Overlap of detection d and box g (rows of Labels as dicts); shapely for polygons."""
    if metric == "bbox":
        x1, y1 = max(d["bbox"][0], g["bbox"][0]), max(d["bbox"][1], g["bbox"][1])
        x2, y2 = min(d["bbox"][2], g["bbox"][2]), min(d["bbox"][3], g["bbox"][3])
        w, h = x2 - x1, y2 - y1
        if w <= 0 or h <= 0:
            return 0.0
        inter = w * h
        area = lambda b: (b[2] - b[0]) * (b[3] - b[1])  # noqa: E731
        return inter / (area(d["bbox"]) if criterion == 0
                        else area(d["bbox"]) + area(g["bbox"]) - inter)
    pd, pg = Polygon(d["poly"]), Polygon(g["poly"])
    inter = pd.intersection(pg).area
    if metric == "bev":
        den = pd.area if criterion == 0 else pd.union(pg).area
        return inter / den if den > 0 else 0.0
    ymax = min(d["loc"][1], g["loc"][1])
    ymin = max(d["loc"][1] - d["dim"][0], g["loc"][1] - g["dim"][0])
    iv = inter * max(0.0, ymax - ymin)
    dv, gv = np.prod(d["dim"]), np.prod(g["dim"])
    den = dv if criterion == 0 else dv + gv - iv
    return iv / den if den != 0 else 0.0


def _rows(labels: Labels):
    corners = geometry.camera_box_corners(labels.location, np.abs(labels.dimensions),
                                          labels.rotation_y)
    return [dict(type=str(labels.type[i]).lower(), trunc=labels.truncated[i],
                 occ=labels.occluded[i], alpha=labels.alpha[i], bbox=labels.bbox[i],
                 loc=labels.location[i], dim=labels.dimensions[i], score=labels.score[i],
                 poly=corners[i, :4][:, [0, 2]]) for i in range(len(labels))]


def _ref_clean(cls, gt, det, diff):
    neighbour = {"car": "van", "pedestrian": "person_sitting"}.get(cls)
    ign_gt, n_gt = [], 0
    for g in gt:
        vc = 1 if g["type"] == cls else 0 if g["type"] == neighbour else -1
        ignore = (g["occ"] > _MAX_OCC[diff] or g["trunc"] > _MAX_TR[diff]
                  or g["bbox"][3] - g["bbox"][1] <= _MIN_H[diff])
        if vc == 1 and not ignore:
            ign_gt.append(0)
            n_gt += 1
        elif vc == 0 or (ignore and vc == 1):
            ign_gt.append(1)
        else:
            ign_gt.append(-1)
    dc = [g for g in gt if g["type"] == "dontcare"]
    ign_det = []
    for d in det:
        if int(abs(d["bbox"][1] - d["bbox"][3])) < _MIN_H[diff]:
            ign_det.append(1)
        else:
            ign_det.append(0 if d["type"] == cls else -1)
    return ign_gt, dc, ign_det, n_gt


def _ref_stats(gt, det, dc, ign_gt, ign_det, ov, ov_dc, thr, compute_fp, thresh, metric):
    assigned = [False] * len(det)
    below = [compute_fp and d["score"] < thresh for d in det]
    tp = fp = 0
    v, sim = [], 0.0
    for i in range(len(gt)):
        if ign_gt[i] == -1:
            continue
        det_idx, valid, max_ov, assigned_ignored = -1, -10000.0, 0.0, False
        for j in range(len(det)):
            if ign_det[j] == -1 or assigned[j] or below[j]:
                continue
            o = ov[j][i]
            if not compute_fp and o > thr and det[j]["score"] > valid:
                det_idx, valid = j, det[j]["score"]
            elif compute_fp and o > thr and (o > max_ov or assigned_ignored) and ign_det[j] == 0:
                max_ov, det_idx, valid, assigned_ignored = o, j, 1, False
            elif compute_fp and o > thr and valid == -10000.0 and ign_det[j] == 1:
                det_idx, valid, assigned_ignored = j, 1, True
        if valid == -10000.0:
            continue
        if ign_gt[i] == 1 or ign_det[det_idx] == 1:
            assigned[det_idx] = True
        else:
            tp += 1
            v.append(det[det_idx]["score"])
            sim += (1 + math.cos(gt[i]["alpha"] - det[det_idx]["alpha"])) / 2
            assigned[det_idx] = True
    if compute_fp:
        fp = sum(1 for j in range(len(det))
                 if not (assigned[j] or ign_det[j] != 0 or below[j]))
        stuff = 0
        for k in range(len(dc)):
            for j in range(len(det)):
                if assigned[j] or ign_det[j] != 0 or below[j]:
                    continue
                if ov_dc[j][k] > thr:
                    assigned[j] = True
                    stuff += 1
        fp -= stuff
    return tp, fp, v, sim


def _ref_thresholds(v, n_gt):
    v = sorted(v, reverse=True)
    t, cur = [], 0.0
    for i in range(len(v)):
        l_r = (i + 1) / n_gt
        r_r = (i + 2) / n_gt if i < len(v) - 1 else l_r
        if (r_r - cur) < (cur - l_r) and i < len(v) - 1:
            continue
        t.append(v[i])
        cur += 1.0 / 40.0
    return t


def _ref_eval_class(gts, dts, cls, metric, thr, diff):
    frames = []
    all_v, n_gt = [], 0
    for gt, det in zip(gts, dts):
        ign_gt, dc, ign_det, n = _ref_clean(cls, gt, det, diff)
        n_gt += n
        ov = [[_ref_overlap(metric, d, g, -1) for g in gt] for d in det]
        # The devkit checks DontCare regions with the metric's own overlap function.
        ov_dc = [[_ref_overlap(metric, d, c, 0) for c in dc] for d in det]
        frames.append((gt, det, dc, ign_gt, ign_det, ov, ov_dc))
        all_v += _ref_stats(gt, det, dc, ign_gt, ign_det, ov, ov_dc, thr, False, 0, metric)[2]
    thresholds = _ref_thresholds(all_v, n_gt)
    prec, aos = [0.0] * 41, [0.0] * 41
    for t_i, t in enumerate(thresholds):
        tp = fp = 0
        sim = 0.0
        for f in frames:
            a, b, _, s = _ref_stats(*f, thr, True, t, metric)
            tp, fp, sim = tp + a, fp + b, sim + s
        prec[t_i] = tp / (tp + fp)
        aos[t_i] = sim / (tp + fp)
    for i in range(len(thresholds)):
        prec[i], aos[i] = max(prec[i:]), max(aos[i:])
    return np.array(prec), np.array(aos)


def _random_scenes(rng, n_frames):
    """Crowded random frames: clusters of objects so detections compete for ground truths,
    neighbours, DontCare regions, small and occluded objects, tied scores."""
    types = ["Car", "Car", "Car", "Van", "Pedestrian", "Pedestrian", "Person_sitting",
             "Cyclist", "Truck"]
    size = {"Car": (1.5, 1.6, 4.0), "Van": (2.0, 1.9, 5.0), "Truck": (3.0, 2.5, 9.0),
            "Pedestrian": (1.7, 0.6, 0.8), "Person_sitting": (1.2, 0.6, 0.8),
            "Cyclist": (1.7, 0.6, 1.8)}
    gts, dts = [], []
    for _ in range(n_frames):
        g_lines, d_lines = [], []
        for _ in range(rng.integers(0, 4)):
            cx, cz = rng.uniform(-8, 8), rng.uniform(8, 40)
            spread = rng.choice([0.3, 1.0])  # tight clusters: several truths per detection
            for _ in range(rng.integers(1, 5)):
                t = str(rng.choice(types))
                h, w, l = np.array(size[t]) * rng.uniform(0.8, 1.2, 3)
                x, z = cx + rng.normal(0, spread), cz + rng.normal(0, 1.5 * spread)
                u = 600 + 700 * x / z
                hp = 700 * h / z * rng.uniform(0.8, 1.3)
                bbox = (u - 300 * w / z, 180 - hp / 2, u + 300 * w / z, 180 + hp / 2)
                ry = rng.uniform(-np.pi, np.pi)
                alpha = ry - np.arctan2(x, z)
                g_lines.append(obj(t, x=x, z=z, y=1.6, bbox=bbox, occ=int(rng.integers(0, 4)),
                                   trunc=float(rng.choice([0.0, 0.1, 0.2, 0.4, 0.6])),
                                   alpha=alpha, ry=ry, dims=(h, w, l)))
                for _ in range(rng.integers(0, 3)):
                    dt_type = t if rng.random() < 0.85 else str(rng.choice(types))
                    j = rng.normal(0, 1, 8) * 0.15
                    d_lines.append(obj(dt_type, x=x + j[0], z=z + j[1], y=1.6 + j[2] * 0.3,
                                       bbox=tuple(np.array(bbox) + rng.normal(0, 3, 4)),
                                       alpha=alpha + j[3], ry=ry + j[4],
                                       dims=(h * (1 + j[5]), w * (1 + j[6]), l * (1 + j[7])),
                                       score=round(float(rng.uniform(0, 1)), 1)))
        for _ in range(rng.integers(0, 3)):  # false detections
            x, z = rng.uniform(-10, 10), rng.uniform(8, 40)
            u, hp = 600 + 700 * x / z, rng.uniform(15, 90)
            d_lines.append(obj(str(rng.choice(types[:8])), x=x, z=z,
                               bbox=(u - 20, 180 - hp / 2, u + 20, 180 + hp / 2),
                               score=round(float(rng.uniform(0, 1)), 1)))
        if rng.random() < 0.5:
            u = rng.uniform(0, 1000)
            g_lines.append(dontcare((u, 100, u + rng.uniform(30, 200), 260)))
        gts.append(frame(*g_lines))
        dts.append(frame(*d_lines))
    return gts, dts


def test_batched_evaluation_equals_the_literal_devkit_loops():
    rng = np.random.default_rng(11)
    gts, dts = _random_scenes(rng, 40)
    result = evaluate_labels(gts, dts)
    g_rows, d_rows = [_rows(g) for g in gts], [_rows(d) for d in dts]
    checked = 0
    for cls in CLASSES:
        for s in SETS:
            for mi, metric in enumerate(("bbox", "bev", "3d")):
                thr = MIN_OVERLAP[s][cls][mi]
                for k in range(3):
                    prec, aos = _ref_eval_class(g_rows, d_rows, cls.lower(), metric, thr, k)
                    curve = result.curves[s][cls][metric]
                    np.testing.assert_allclose(curve.precision[k], prec, atol=1e-12,
                                               err_msg=f"{s} {cls} {metric} {k}")
                    if metric == "bbox":
                        np.testing.assert_allclose(result.curves[s][cls]["aos"].precision[k],
                                                   aos, atol=1e-12)
                    checked += int(prec[0] > 0)
    assert checked > 30  # most combinations have true positives, so the check has teeth


# ---- files -------------------------------------------------------------------------------


def _write_results(folder: Path, labels: dict[str, Labels]):
    folder.mkdir(parents=True, exist_ok=True)
    for fid, lab in labels.items():
        (folder / f"{fid}.txt").write_text(format_labels(lab))


def _as_prediction(labels: Labels) -> Labels:
    keep = labels[labels.type != "DontCare"]
    keep.score = np.full(len(keep), 0.8)
    return keep


def test_end_to_end_on_the_real_sample_labels(kitti_root, tmp_path):
    """The three real frames, copied 50 times (150 frames), predicted by their own labels:
    100 wherever the class has valid ground truths, 0 where it has none."""
    src = kitti_root / "training" / "label_2"
    root = tmp_path / "kitti"
    (root / "training" / "label_2").mkdir(parents=True)
    preds = {}
    for k in range(50):
        for i, p in enumerate(sorted(src.glob("*.txt"))):
            fid = f"{3 * k + i:06d}"
            shutil.copy(p, root / "training" / "label_2" / f"{fid}.txt")
            preds[fid] = _as_prediction(read_labels(p))
    _write_results(tmp_path / "pred", preds)
    r = evaluate(root, tmp_path / "pred")
    gt_all = [read_labels(p) for p in sorted(src.glob("*.txt"))]
    for cls in CLASSES:
        for d in DIFFICULTIES:
            n = r.num_valid_gt[cls][d]
            assert n % 50 == 0
            for s in SETS:
                for m in METRICS:
                    for rr in ("R11", "R40"):
                        value = r.ap[s][cls][m][rr][d]
                        if value is None:  # class never detected in these frames
                            assert not any((g.type == cls).any() for g in gt_all)
                            continue
                        assert value == pytest.approx(100.0 if n else 0.0), (cls, d, m)
    assert r.num_valid_gt["Car"]["moderate"] > 0 and r.num_valid_gt["Pedestrian"]["easy"] > 0

    # The split file selects frames; the three originals alone.
    split = tmp_path / "val.txt"
    split.write_text("000000\n000001\n000002\n")
    r3 = evaluate(root / "training" / "label_2", tmp_path / "pred", split_file=split)
    assert r3.num_frames == 3
    assert r3.num_valid_gt["Car"]["moderate"] == r.num_valid_gt["Car"]["moderate"] // 50
    # Or a split's name in the root's ImageSets/, as `yolo3d predict --split` takes it.
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "first.txt").write_text("000000\n000001\n")
    assert evaluate(root, tmp_path / "pred", split_file="first").num_frames == 2
    with pytest.raises(FileNotFoundError, match="split 'second': neither a file nor .*ImageSets/second.txt"):
        evaluate(root, tmp_path / "pred", split_file="second")


def test_empty_result_files(kitti_root, tmp_path):
    src = kitti_root / "training" / "label_2"
    pred = tmp_path / "pred"
    pred.mkdir()
    for p in src.glob("*.txt"):
        (pred / p.name).write_text("")
    r = evaluate(src, pred)
    assert r.num_dt == 0
    for cls in CLASSES:
        assert not any(r.evaluated[cls].values())
        assert ap(r, cls=cls, metric="3d") is None


def test_missing_result_file(kitti_root, tmp_path):
    src = kitti_root / "training" / "label_2"
    pred = tmp_path / "pred"
    _write_results(pred, {"000000": _as_prediction(read_labels(src / "000000.txt")),
                          "000002": _as_prediction(read_labels(src / "000002.txt"))})
    with pytest.raises(FileNotFoundError, match=r"000001\.txt: result file missing"):
        evaluate(src, pred)
    r = evaluate(src, pred, missing="empty")
    assert r.num_frames == 3
    assert r.num_dt == len(read_labels(pred / "000000.txt")) + len(read_labels(pred / "000002.txt"))
    with pytest.raises(ValueError, match="missing must be"):
        evaluate(src, pred, missing="skip")


def test_file_errors_name_the_file(kitti_root, tmp_path):
    src = kitti_root / "training" / "label_2"
    with pytest.raises(FileNotFoundError, match="no such result folder"):
        evaluate(src, tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="no such ground-truth folder"):
        evaluate(tmp_path / "nolabels", tmp_path)
    split = tmp_path / "val.txt"
    split.write_text("000000\n000042\n")
    pred = tmp_path / "pred"
    _write_results(pred, {"000000": _as_prediction(read_labels(src / "000000.txt"))})
    with pytest.raises(FileNotFoundError, match=r"000042\.txt: ground-truth label file missing"):
        evaluate(src, pred, split_file=split)
    # A result line without a score.
    (pred / "000000.txt").write_text((src / "000000.txt").read_text())
    split.write_text("000000\n")
    with pytest.raises(ValueError, match=r"000000\.txt: object 1 has no score"):
        evaluate(src, pred, split_file=split)
    # The devkit's results/SHA/data layout is accepted.
    data = tmp_path / "sha" / "data"
    _write_results(data, {"000000": _as_prediction(read_labels(src / "000000.txt"))})
    assert evaluate(src, tmp_path / "sha", split_file=split).num_frames == 1
