"""Time the KITTI evaluation on a KITTI-val-sized synthetic set.

    .venv/bin/python benchmarks/bench_eval.py [--frames 3769] [--runs 3] [--seed 0]
                                              [--table] [--plots DIR]

Each frame gets 10-30 ground truths (Car, Van, Pedestrian, Person_sitting, Cyclist, Truck,
Misc, DontCare regions) with 2D boxes projected from their 3D boxes through KITTI's camera, and
50-100 detections: noisy copies of most ground truths (some twice), the rest false detections
scattered over the scene. Prints the set's size and the seconds per stage of
`evaluate_labels` (3 classes x bbox / bev / 3d / aos, both overlap sets), median of the runs;
--table also prints the result table, --plots writes the precision-recall PNGs.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from pathlib import Path

from yolo3d.model.eval.evaluation import CLASSES, evaluate_labels
from yolo3d.model.eval.report import format_table, plot_pr_curves
from yolo3d.model.geometry import camera_box_corners
from yolo3d.model.kitti import Labels

# KITTI's P2, roughly: focal length and principal point in pixels.
_F, _CU, _CV = 721.5, 609.6, 172.9
_SIZE = (1242, 375)
_TYPES = np.array(["Car", "Van", "Pedestrian", "Person_sitting", "Cyclist", "Truck", "Misc"])
_TYPE_P = np.array([0.55, 0.07, 0.17, 0.02, 0.08, 0.05, 0.06])
_DIMS = {"Car": (1.5, 1.6, 3.9), "Van": (2.2, 1.9, 5.1), "Pedestrian": (1.75, 0.65, 0.85),
         "Person_sitting": (1.25, 0.6, 0.8), "Cyclist": (1.75, 0.6, 1.75),
         "Truck": (3.3, 2.6, 10.0), "Misc": (1.9, 1.5, 3.6)}


def _project(location, dimensions, rotation_y):
    """Camera boxes -> (bbox (N, 4) clipped to the image, truncation (N,))."""
    corners = camera_box_corners(location, dimensions, rotation_y)  # (N, 8, 3)
    z = np.maximum(corners[..., 2], 0.5)
    u = _F * corners[..., 0] / z + _CU
    v = _F * corners[..., 1] / z + _CV
    raw = np.stack([u.min(1), v.min(1), u.max(1), v.max(1)], axis=1)
    clipped = np.clip(raw, 0, [_SIZE[0], _SIZE[1], _SIZE[0], _SIZE[1]])
    area = lambda b: np.maximum(b[:, 2] - b[:, 0], 0) * np.maximum(b[:, 3] - b[:, 1], 0)  # noqa
    trunc = 1 - area(clipped) / np.maximum(area(raw), 1e-9)
    return clipped, np.clip(trunc, 0, 1)


def _objects(rng, types, x, z):
    """Random objects of the given types at (x, z) on the ground -> (dims, loc, ry)."""
    n = len(types)
    dims = np.array([_DIMS[t] for t in types]).reshape(n, 3) * rng.uniform(0.9, 1.1, (n, 3))
    loc = np.stack([x, np.full(n, 1.65), z], axis=1)
    return dims, loc, rng.uniform(-np.pi, np.pi, n)


def _image_fields(dims, loc, ry):
    bbox, trunc = _project(loc, dims, ry)
    return bbox, trunc, ry - np.arctan2(loc[:, 0], loc[:, 2])


def make_frame(rng):
    """One synthetic frame -> (ground truth Labels, detection Labels)."""
    n_gt = int(rng.integers(10, 31))
    types = rng.choice(_TYPES, n_gt, p=_TYPE_P)
    z = rng.uniform(5, 70, n_gt)
    x = z * rng.uniform(-0.7, 0.7, n_gt)
    dims, loc, ry = _objects(rng, types, x, z)
    bbox, trunc, alpha = _image_fields(dims, loc, ry)
    occ = rng.choice(4, n_gt, p=[0.5, 0.3, 0.15, 0.05])
    n_dc = int(rng.integers(0, 5))
    dc_u = rng.uniform(0, 1100, n_dc)
    dc_v = rng.uniform(140, 200, n_dc)
    dc_box = np.stack([dc_u, dc_v, dc_u + rng.uniform(20, 140, n_dc),
                       dc_v + rng.uniform(10, 40, n_dc)], axis=1)
    gt = Labels(
        type=np.concatenate([types, np.full(n_dc, "DontCare")]).astype(object),
        truncated=np.concatenate([trunc, np.full(n_dc, -1.0)]),
        occluded=np.concatenate([occ, np.full(n_dc, -1)]).astype(np.int64),
        alpha=np.concatenate([alpha, np.full(n_dc, -10.0)]),
        bbox=np.concatenate([bbox, dc_box]),
        dimensions=np.concatenate([dims, np.full((n_dc, 3), -1.0)]),
        location=np.concatenate([loc, np.full((n_dc, 3), -1000.0)]),
        rotation_y=np.concatenate([ry, np.full(n_dc, -10.0)]),
        score=np.full(n_gt + n_dc, np.nan),
    )

    # Detections: most objects found once with noise growing with distance, some twice.
    n_dt = int(rng.integers(50, 101))
    found = rng.random(n_gt) < 0.8
    twice = found & (rng.random(n_gt) < 0.15)
    src = np.concatenate([np.flatnonzero(found), np.flatnonzero(twice)])[:n_dt]
    # Noise grows with distance, as a LiDAR detector's does.
    s = (z[src] / 40)[:, None]
    k = src.size
    d_dims = dims[src] * (1 + rng.normal(0, 0.04, (k, 3)))
    d_loc = loc[src] + rng.normal(0, 1, (k, 3)) * np.array([0.1, 0.05, 0.2]) * s
    d_ry = ry[src] + rng.normal(0, 0.1, k)
    t_types = types[src].copy()
    confused = rng.random(k) < 0.05
    t_types[confused] = rng.choice(_TYPES[:5], confused.sum())
    d1 = (d_dims, d_loc, d_ry) + _image_fields(d_dims, d_loc, d_ry)
    # Confidence falls with distance; the second detection of an object scores lower.
    n_first = int(found.sum())
    score1 = rng.normal(0.9 - 0.5 * z[src] / 70, 0.12)
    score1[n_first:] *= 0.5
    score1 = np.clip(score1, 0.01, 1.0)
    n_false = n_dt - src.size
    f_types = rng.choice(_TYPES[:5], n_false, p=[0.6, 0.05, 0.2, 0.05, 0.1])
    fz = rng.uniform(5, 70, n_false)
    d2 = _objects(rng, f_types, fz * rng.uniform(-0.7, 0.7, n_false), fz)
    d2 = d2 + _image_fields(*d2)
    score2 = np.clip(rng.exponential(0.15, n_false), 0.01, 1.0)
    dt = Labels(
        type=np.concatenate([t_types, f_types]).astype(object),
        truncated=np.zeros(n_dt), occluded=np.zeros(n_dt, dtype=np.int64),
        alpha=np.concatenate([d1[5], d2[5]]),
        bbox=np.concatenate([d1[3], d2[3]]),
        dimensions=np.concatenate([d1[0], d2[0]]),
        location=np.concatenate([d1[1], d2[1]]),
        rotation_y=np.concatenate([d1[2], d2[2]]),
        score=np.round(np.concatenate([score1, score2]), 4),
    )
    return gt, dt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3769)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--table", action="store_true", help="print the AP table too")
    parser.add_argument("--plots", type=Path, default=None, help="write PR curves here")
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    frames = [make_frame(rng) for _ in range(args.frames)]
    gen = time.perf_counter() - t0
    gts = [f[0] for f in frames]
    dts = [f[1] for f in frames]
    n_gt = sum(len(g) for g in gts)
    n_dc = sum(int((g.type == "DontCare").sum()) for g in gts)
    n_dt = sum(len(d) for d in dts)

    runs = []
    for _ in range(args.runs):
        runs.append(evaluate_labels(gts, dts, CLASSES))
    med = {k: statistics.median(r.timings[k] for r in runs) for k in runs[0].timings}
    res = runs[-1]

    print(f"frames {args.frames}   ground truths {n_gt - n_dc} (+{n_dc} DontCare)   "
          f"detections {n_dt}   (generated in {gen:.1f} s)")
    print(f"classes {', '.join(CLASSES)}; metrics bbox, bev, 3d, aos; sets strict, loose; "
          f"median of {args.runs} run(s)")
    print(f"{'stage':<12}{'seconds':>10}")
    for k in ("prepare", "overlaps", "matching", "total"):
        print(f"{k:<12}{med[k]:>10.2f}")
    print("moderate AP_R40 (strict):  " + "   ".join(
        f"{c} 3d {res.ap['strict'][c]['3d']['R40']['moderate']:.2f}" for c in CLASSES))
    if args.table:
        print()
        print(format_table(res), end="")
    if args.plots:
        for path in plot_pr_curves(res, args.plots):
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
