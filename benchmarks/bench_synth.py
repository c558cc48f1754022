"""Speed of the synthetic world: seconds per frame and frames/s, in one process and with the
multiprocessing pool of `generate_dataset` (median of a few runs).

    .venv/bin/python benchmarks/bench_synth.py [--frames 8] [--runs 3] [--workers 2]
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from yolo3d.model.synth.dataset import generate_dataset
from yolo3d.model.synth.frame import frame_rng, generate_frame
from yolo3d.model.synth.sensor import SENSOR, cast
from yolo3d.model.synth.street import build_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()

    generate_frame(0, 0)  # warm caches and imports
    rows = []
    # Stages of one frame, in one process.
    scene_t, cast_t, frame_t = [], [], []
    for i in range(args.frames):
        t0 = time.perf_counter()
        rng = frame_rng(1, i)
        scene, *_ = build_scene(rng)
        t1 = time.perf_counter()
        cast(scene, SENSOR, rng)
        t2 = time.perf_counter()
        generate_frame(1, i)
        t3 = time.perf_counter()
        scene_t.append(t1 - t0)
        cast_t.append(t2 - t1)
        frame_t.append(t3 - t2)
    rows.append(("scene sampling (1 process)", statistics.median(scene_t)))
    rows.append(("ray casting (1 process)", statistics.median(cast_t)))
    rows.append(("generate_frame, all of it (1 process)", statistics.median(frame_t)))

    for workers in sorted({1, args.workers}):
        runs = []
        for r in range(args.runs):
            with tempfile.TemporaryDirectory() as tmp:
                s = generate_dataset(Path(tmp) / "d", frames=args.frames, seed=2 + r,
                                     workers=workers, progress=False)
                runs.append(s.seconds / s.frames)
        rows.append((f"generate_dataset, {workers} worker(s), written", statistics.median(runs)))

    print(f"| stage ({args.frames} frames, median of {args.runs} dataset runs) | s / frame | frames / s |")
    print("| --- | --- | --- |")
    for name, sec in rows:
        print(f"| {name} | {sec:.3f} | {1 / sec:.2f} |")


if __name__ == "__main__":
    main()
