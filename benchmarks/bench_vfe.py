"""vfe.onnx alone: every VFE graph given, on onnxruntime, at 1 and all intra-op threads.

    .venv/bin/python benchmarks/bench_vfe.py [--graph OLD.onnx ...] [--rounds 30]
    git show 1eafc9f:server/bundles/default/vfe.onnx > /tmp/vfe_padded.onnx   # the padded input
    git show 9e10bc3:server/bundles/default/vfe.openvino.onnx > /tmp/vfe_openvino.onnx
        # the same function as vfe.onnx in ops OpenVINO's reader takes (ScatterElements 'max')
    PYTHONPATH=. OV_ENV/bin/python benchmarks/bench_vfe.py --provider openvino --graph /tmp/vfe_openvino.onnx

The shipped bundle's vfe.onnx, plus any --graph, on the three real KITTI
frames of samples/ voxelized as the service does; every (graph, threads) pair runs once per
frame per round, in an order that rotates from round to round, so they share the machine's
state. Median ms per frame, after a warm-up round. The features are checked against the first
graph's (max abs difference printed). A graph of a bundle before format 2 (its input `voxels`,
the padded (V, T, 7) tensor) is fed that form; the time to pad is not counted.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import cpu_name, load_average  # noqa: E402
from yolo3d.model import kitti  # noqa: E402
from yolo3d.server.bundle import load_bundle  # noqa: E402
from yolo3d.server.pipeline import Pipeline, vfe_inputs  # noqa: E402

SAMPLES = Path(__file__).resolve().parents[1] / "samples" / "kitti" / "training" / "velodyne"


def session(path: Path, provider: str, threads: int):
    """A session of `path` with exactly `threads` intra-op threads (not graph_session's rule:
    here the thread count is what is measured)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.log_severity_level = 3
    if provider == "openvino":
        providers = [("OpenVINOExecutionProvider", {"device_type": "CPU",
                                                    "num_of_threads": str(threads)})]
    else:
        providers = ["CPUExecutionProvider"]
    return ort.InferenceSession(str(path), so, providers=providers)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="bundle folder (default: the shipped one)")
    ap.add_argument("--graph", action="append", default=[], help="another VFE graph to time")
    ap.add_argument("--provider", default="cpu", choices=["cpu", "openvino"])
    ap.add_argument("--rounds", type=int, default=30)
    args = ap.parse_args()
    bundle = load_bundle(args.model)
    graphs = {"vfe.onnx": bundle.graph("fp32", "vfe")}
    graphs.update({Path(g).name: Path(g) for g in args.graph})
    pipe = Pipeline(bundle, provider="cpu")
    voxels = [pipe.prepare(kitti.read_velodyne(SAMPLES / f"{i:06d}.bin")).voxels for i in range(3)]
    feeds = {"points": [vfe_inputs(v) for v in voxels],
             "voxels": [{"voxels": v.point_features, "num_points": v.num_points} for v in voxels]}
    threads = sorted({1, os.cpu_count() or 1})
    runs = {}
    for name, path in graphs.items():
        for t in threads:
            try:
                runs[(name, t)] = session(path, args.provider, t)
            except Exception as e:  # e.g. OpenVINO's reader refusing ScatterND 'max'
                print(f"{name} on {args.provider}: cannot load ({str(e).splitlines()[0][:160]})")
    print(f"{cpu_name()}, {os.cpu_count()} CPUs; load average {load_average()} at the start; "
          f"provider {args.provider}; {args.rounds} rounds x 3 real frames "
          f"({', '.join(str(v.num_voxels) for v in voxels)} voxels; "
          f"{', '.join(str(v.points_in_voxels) for v in voxels)} points)\n")
    keys = list(runs)
    form = {k: runs[k].get_inputs()[0].name for k in keys}  # "points", or "voxels" (padded)
    ref = [runs[keys[0]].run(None, f)[0] for f in feeds[form[keys[0]]]]
    diff = {k: max(float(np.abs(runs[k].run(None, f)[0] - r).max())
                   for f, r in zip(feeds[form[k]], ref)) for k in keys}
    times = {k: [] for k in keys}
    for r in range(args.rounds + 1):
        order = keys[r % len(keys):] + keys[: r % len(keys)]
        for i in range(len(voxels)):
            for k in order:
                f = feeds[form[k]][i]
                t0 = time.perf_counter()
                runs[k].run(None, f)
                if r:
                    times[k].append((time.perf_counter() - t0) * 1e3)
    print("| graph | threads | median ms | max abs diff vs first |\n| --- | ---: | ---: | ---: |")
    for k in keys:
        print(f"| {k[0]} | {k[1]} | {np.median(times[k]):.2f} | {diff[k]:.1e} |")
    print(f"\nload average {load_average()} at the end")
    print(json.dumps({f"{k[0]} t{k[1]}": round(float(np.median(v)), 3) for k, v in times.items()}))


if __name__ == "__main__":
    main()
