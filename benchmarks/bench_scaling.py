"""Time and memory of the served pipeline against the points in a frame, from 20k to 2M.

    .venv/bin/python benchmarks/bench_scaling.py [--runs 5] [--model BUNDLE] [--threads T]

Clouds below a real KITTI frame's ~120k points are random subsets of one (000001); above it,
several real frames of different drives (../shared/kitti_real, else samples/kitti) are stacked
into one cloud, as a denser (128-beam-like) sensor would see the scene, then subset to the size.
2M is the service's max_points: past it `/v1/detect` answers 413 before reading the body.

Each size runs in a fresh process (so its peak RSS, getrusage's ru_maxrss, is its own): the
bundle is loaded, one warm-up run, then --runs runs of Pipeline.run; the table gives the
median of each stage (voxelize includes the ground fit), ms per 100k points, the voxels kept
(the voxelizer caps them at config.max_voxels) and the process's peak RSS.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from benchmarks.common import cpu_name, load_average  # noqa: E402

SIZES = (20_000, 60_000, 120_000, 250_000, 500_000, 1_000_000, 2_000_000)
SHARED = REPO.parent / "shared" / "kitti_real"
SAMPLES = REPO / "samples" / "kitti"

CHILD = r"""
import json, resource, statistics, sys, time
import numpy as np
from pathlib import Path
from yolo3d.model import kitti
from yolo3d.server.pipeline import Pipeline

size, runs, model, threads, roots = (int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] or None,
                                     int(sys.argv[4]) or None, sys.argv[5:])
frames = [kitti.read_velodyne(p) for r in roots
          for p in sorted(Path(r, "training", "velodyne").glob("*.bin"))]
rng = np.random.default_rng(0)
base = frames[1 % len(frames)]
if size <= len(base):
    cloud = base[rng.choice(len(base), size, replace=False)]
else:
    order = rng.permutation(len(frames))
    stack, n = [], 0
    for i in order:
        stack.append(frames[i]); n += len(frames[i])
        if n >= size:
            break
    stack = np.concatenate(stack)
    if len(stack) < size:
        raise SystemExit(f"only {len(stack)} points in all the frames, {size} asked")
    cloud = stack[rng.choice(len(stack), size, replace=False)]
cloud = np.ascontiguousarray(cloud, dtype=np.float32)
pipeline = Pipeline(model, provider="cpu", threads=threads)
options = pipeline.options()
pipeline.run(cloud, options)
times = [pipeline.run(cloud, options) for _ in range(runs)]
stages = {k: statistics.median(r.timings_ms[k] for r in times)
          for k in ("voxelize", "vfe", "3dnet", "decode_nms", "total")}
print(json.dumps({"points": size, "voxels": len(times[-1].voxels.coords), **stages,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--model", default="", help="bundle folder (default: the shipped one)")
    ap.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: all cores)")
    ap.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    args = ap.parse_args()
    roots = [str(SHARED)] if SHARED.is_dir() else [str(SAMPLES)]
    print(f"{cpu_name()}, {os.cpu_count()} CPUs; load average at start {load_average()}; "
          f"frames from {', '.join(roots)}; CPU EP fp32, threads {args.threads or 'all'}; "
          f"median of {args.runs} runs")
    rows = []
    for size in args.sizes:
        r = subprocess.run([sys.executable, "-c", CHILD, str(size), str(args.runs), args.model,
                            str(args.threads), *roots], cwd=REPO, capture_output=True, text=True,
                           env={**os.environ, "PYTHONPATH": str(REPO)})
        if r.returncode != 0:
            sys.exit(f"size {size}: {r.stderr.strip().splitlines()[-1]}")
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
    cols = ("points", "voxels", "voxelize ms", "vfe ms", "3dnet ms", "decode+NMS ms", "total ms",
            "ms / 100k points", "peak RSS MB")
    print("| " + " | ".join(cols) + " |")
    print("| " + " | ".join("---:" for _ in cols) + " |")
    for row in rows:
        print("| " + " | ".join([
            f"{row['points']:,}", f"{row['voxels']:,}", f"{row['voxelize']:.1f}",
            f"{row['vfe']:.1f}", f"{row['3dnet']:.1f}", f"{row['decode_nms']:.1f}",
            f"{row['total']:.1f}", f"{row['total'] / row['points'] * 1e5:.1f}",
            f"{row['peak_rss_mb']:.0f}"]) + " |")
    print(f"load average at end {load_average()}")


if __name__ == "__main__":
    main()
