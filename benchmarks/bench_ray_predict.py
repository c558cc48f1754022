"""Frames per second of `yolo3d predict`: the plain loop against Ray Data with 1 and 2 replicas.

    .venv/bin/python benchmarks/bench_ray_predict.py [--data ../shared/kitti_real]
        [--split trainval] [--runs 3] [--provider cpu]

Each configuration writes the KITTI result files of every frame of the split, as the command
does, `--runs` times; the table gives the median wall time and frames per second, and the
spread of the runs. Plain: Pipeline load + model.results.predict_to_dir in this process
(onnxruntime on all cores, as `yolo3d predict --model`; and on one thread, the speed one
single-CPU replica can reach). Ray: yolo3d.ray_predict.predict_on_ray on one local Ray started
once for all runs (its start is timed apart): the Dataset, the actors' start and model load,
the frames and the writing, every run. One untimed plain run comes first (the frames into the
page cache). Every run's files are checked to be the plain run's, byte for byte. The load
average is printed before and after: run it on an otherwise idle machine.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.common import cpu_name, load_average  # noqa: E402
from yolo3d.model.results import predict_to_dir, split_frame_ids  # noqa: E402
from yolo3d.ray_cluster import connected, local_cpus  # noqa: E402
from yolo3d.ray_predict import predict_on_ray  # noqa: E402
from yolo3d.server.pipeline import Pipeline  # noqa: E402


def files(folder: Path) -> dict[str, bytes]:
    """A folder's result files -> {name: bytes}."""
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.txt"))}


def plain_run(root: Path, ids: list[str], out: Path, provider: str, threads: int | None) -> None:
    """One plain `yolo3d predict --model` run into `out`: the pipeline loaded, every frame
    detected and written (threads None: onnxruntime's default, all cores) -> None."""
    pipeline = Pipeline(provider=provider, threads=threads)
    thr = pipeline.config.eval_score_threshold
    predict_to_dir(lambda points: pipeline.detect(points, score_threshold=thr).detections,
                   root, ids, out, pipeline.config, progress=False)


def timed(run, runs: int, reference: dict[str, bytes] | None) -> tuple[list[float], dict]:
    """Call run(out_folder) `runs` times -> (wall seconds of each, the last run's files);
    AssertionError when a run's files are not `reference`'s (when given)."""
    seconds, last = [], {}
    for _ in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            run(Path(tmp))
            seconds.append(time.perf_counter() - t0)
            last = files(Path(tmp))
        if reference is not None and last != reference:
            raise AssertionError("a run's result files differ from the plain run's")
    return seconds, last


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "kitti_real"),
                    help="KITTI-layout root (default ../shared/kitti_real)")
    ap.add_argument("--split", default="trainval", help="ImageSets name or list file")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--provider", default="cpu", help="auto, cuda, openvino or cpu (default cpu)")
    args = ap.parse_args()
    root = Path(args.data)
    ids = split_frame_ids(root, args.split)
    cpus = local_cpus()
    load_before = load_average()
    rows = []  # (configuration, replicas x CPUs, seconds of each run)

    with tempfile.TemporaryDirectory() as tmp:  # untimed: the files into the page cache
        plain_run(root, ids, Path(tmp), args.provider, None)
    reference = None
    for label, threads in (("plain", None), ("plain, 1 thread", 1)):
        secs, got = timed(lambda out, t=threads: plain_run(root, ids, out, args.provider, t),
                          args.runs, reference)
        reference = reference or got
        rows.append((label, f"1 x {threads or cpus}", secs))

    t0 = time.perf_counter()
    with connected("local", ("data",), log_to_driver=False) as cluster:
        ray_start = time.perf_counter() - t0
        for replicas, per in ((1, 1), (1, cpus), (cpus, 1)):
            secs, _ = timed(lambda out, n=replicas, c=per: predict_on_ray(
                root, ids, out, provider=args.provider, replicas=n, cpus_per_replica=c,
                progress=False), args.runs, reference)
            rows.append(("Ray Data", f"{replicas} x {per}", secs))

    print(f"{len(ids)} frames of {root} ({args.split}), {args.runs} runs each, provider "
          f"{args.provider}, on {cpu_name()} ({cpus} CPUs); Ray {cluster.ray.__version__}, "
          f"local, started in {ray_start:.1f} s (not in the runs)")
    print(f"load average before: {load_before}; after: {load_average()}\n")
    print("| configuration | replicas x CPUs | median s | frames/s (median) | frames/s (runs) |")
    print("| --- | --- | ---: | ---: | --- |")
    for label, size, secs in rows:
        med = statistics.median(secs)
        spread = ", ".join(f"{len(ids) / s:.2f}" for s in sorted(secs, reverse=True))
        print(f"| {label} | {size} | {med:.1f} | {len(ids) / med:.2f} | {spread} |")
    print("\nevery run's result files are byte-identical to the plain run's")


if __name__ == "__main__":
    main()
