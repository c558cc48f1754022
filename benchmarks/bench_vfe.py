"""vfe.onnx alone: every VFE graph given, on onnxruntime, at 1 and all intra-op threads.

    .venv/bin/python benchmarks/bench_vfe.py [--graph OLD.onnx ...] [--rounds 30]
    git show 1eafc9f:server/bundles/default/vfe.onnx > /tmp/vfe_padded.onnx   # the padded input
    git show 9e10bc3:server/bundles/default/vfe.openvino.onnx > /tmp/vfe_openvino.onnx
        # the same function as vfe.onnx in ops OpenVINO's reader takes (ScatterElements 'max')
    PYTHONPATH=. OV_ENV/bin/python benchmarks/bench_vfe.py --provider openvino --graph /tmp/vfe_openvino.onnx

The shipped bundle's vfe.onnx, plus any --graph, on the three real KITTI
frames of samples/ voxelized as the service does; every (graph, threads) pair runs once per
frame per round, in an order that rotates from round to round, so they share the machine's
state. Median ms per frame, after a warm-up round. The features are checked against vfe.onnx's on
the CPU EP (max abs difference printed). A graph of a bundle before format 2 (its input `voxels`,
the padded (V, T, 7) tensor) is fed that form; the time to pad is not counted.

--bucketed 1,2,4,8,16 also times a dense rewrite with no scatter and no gather, built here from
the shipped graph's weights: voxels grouped by point count into buckets of those sizes, each
bucket a (V_b, T_b, 7) tensor padded with repeats of its voxel's own points (which leaves every
max unchanged, so the features are exact), every max a ReduceMax over the slots and every
voxel term a broadcast Add. Its row is the graph alone; the NumPy bucketing it needs first is
the row after it.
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


def session(path: Path | bytes, provider: str, threads: int):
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
    return ort.InferenceSession(path if isinstance(path, bytes) else str(path), so,
                                providers=providers)


def bucketed_graph(vfe_path: Path, edges: list[int]) -> bytes:
    """The shipped VFE's function on bucketed input: pts{j} (V_j, edges[j], 7) float32 ->
    feat{j} (V_j, C), from vfe.onnx's own folded weights (vfe{i}_wx, _wp, _b; fc_*)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    src = onnx.load(str(vfe_path))
    weights = [t for t in src.graph.initializer if t.name.endswith(("_wx", "_wp", "_b"))]
    layers = sorted({t.name.split("_")[0] for t in weights if t.name.startswith("vfe")})
    width = {t.name: t.dims[-1] for t in weights}
    inits = [*weights, helper.make_tensor("slots", TensorProto.INT64, [1], [1])]
    nodes, ins, outs = [], [], []
    for j, t in enumerate(edges):
        x, pooled = f"pts{j}", None
        ins.append(helper.make_tensor_value_info(x, TensorProto.FLOAT, [f"V{j}", t, 7]))
        for name in layers:
            n = f"b{j}_{name}"
            nodes.append(helper.make_node("MatMul", [x, f"{name}_wx"], [n + "_mm"]))
            term = f"{name}_b"
            if pooled is not None:  # the voxel's term, broadcast over its slots
                nodes += [helper.make_node("Gemm", [pooled, f"{name}_wp", term], [n + "_vox"]),
                          helper.make_node("Unsqueeze", [n + "_vox", "slots"], [n + "_vox3"])]
                term = n + "_vox3"
            nodes += [helper.make_node("Add", [n + "_mm", term], [n + "_pre"]),
                      helper.make_node("Relu", [n + "_pre"], [n + "_out"]),
                      helper.make_node("ReduceMax", [n + "_out", "slots"], [n + "_max"],
                                       keepdims=0)]
            x, pooled = n + "_out", n + "_max"
        n = f"b{j}_fc"
        nodes += [helper.make_node("MatMul", [x, "fc_wx"], [n + "_mm"]),
                  helper.make_node("ReduceMax", [n + "_mm", "slots"], [n + "_max"], keepdims=0),
                  helper.make_node("Gemm", [pooled, "fc_wp", "fc_b"], [n + "_vox"]),
                  helper.make_node("Add", [n + "_max", n + "_vox"], [n + "_pre"]),
                  helper.make_node("Relu", [n + "_pre"], [f"feat{j}"])]
        outs.append(helper.make_tensor_value_info(f"feat{j}", TensorProto.FLOAT,
                                                  [f"V{j}", width["fc_b"]]))
    graph = helper.make_graph(nodes, "vfe_bucketed", ins, outs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    return model.SerializeToString()


def bucketed_feeds(vox, edges: list[int]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """A cloud's voxels as bucketed_graph's input, and order (V,): the voxel of each output row
    (the buckets' rows concatenated). Slot s of a voxel with n points holds its point s mod n."""
    num = vox.num_points.astype(np.int64)
    start = np.cumsum(num) - num
    bucket = np.searchsorted(np.asarray(edges), num)
    order = np.argsort(bucket, kind="stable")
    feeds = {}
    for j, t in enumerate(edges):
        sel = order[bucket[order] == j]
        feeds[f"pts{j}"] = vox.points[start[sel, None] + np.arange(t) % num[sel, None]]
    return feeds, order


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="bundle folder (default: the shipped one)")
    ap.add_argument("--graph", action="append", default=[], help="another VFE graph to time")
    ap.add_argument("--provider", default="cpu", choices=["cpu", "openvino"])
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--bucketed", default=None, metavar="SIZES",
                    help="also the dense bucketed rewrite with these bucket sizes (1,2,4,8,16)")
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
    # the reference: vfe.onnx on the CPU EP (OpenVINO's reader refuses it)
    reference = session(graphs["vfe.onnx"], "cpu", 1)
    ref = [reference.run(None, f)[0] for f in feeds["points"]]
    diff = {k: max(float(np.abs(runs[k].run(None, f)[0] - r).max())
                   for f, r in zip(feeds[form[k]], ref)) for k in keys}
    if args.bucketed:
        edges = [int(e) for e in args.bucketed.split(",")]
        t_max = bundle.config.max_points_per_voxel
        if edges != sorted(set(edges)) or edges[0] < 1 or edges[-1] < t_max:
            ap.error(f"--bucketed sizes must rise from >= 1 to >= T = {t_max}")
        k = ("bucketed " + args.bucketed, 1)
        runs[k] = session(bucketed_graph(graphs["vfe.onnx"], edges), args.provider, 1)
        keys.append(k)
        form[k] = "bucketed"
        feeds["bucketed"] = [bucketed_feeds(v, edges)[0] for v in voxels]
        orders = [bucketed_feeds(v, edges)[1] for v in voxels]
        padded = sum(sum(f.shape[0] * f.shape[1] for f in b.values()) for b in feeds["bucketed"])
        print(f"bucketed: {padded / sum(v.points_in_voxels for v in voxels):.2f}x the real points")
        got = []
        for f, o in zip(feeds["bucketed"], orders):
            out = np.concatenate(runs[k].run(None, f))
            got.append(np.empty_like(out))
            got[-1][o] = out
        diff[k] = max(float(np.abs(g - r).max()) for g, r in zip(got, ref))
    times = {k: [] for k in keys}
    prep = []
    for r in range(args.rounds + 1):
        order = keys[r % len(keys):] + keys[: r % len(keys)]
        for i in range(len(voxels)):
            for k in order:
                f = feeds[form[k]][i]
                t0 = time.perf_counter()
                runs[k].run(None, f)
                if r:
                    times[k].append((time.perf_counter() - t0) * 1e3)
            if args.bucketed:
                t0 = time.perf_counter()
                bucketed_feeds(voxels[i], edges)
                if r:
                    prep.append((time.perf_counter() - t0) * 1e3)
    print("| graph | threads | median ms | max abs diff vs vfe.onnx |\n| --- | ---: | ---: | ---: |")
    for k in keys:
        print(f"| {k[0]} | {k[1]} | {np.median(times[k]):.2f} | {diff[k]:.1e} |")
    if prep:
        print(f"| (its NumPy bucketing) | 1 | {np.median(prep):.2f} | |")
    print(f"\nload average {load_average()} at the end")
    print(json.dumps({f"{k[0]} t{k[1]}": round(float(np.median(v)), 3) for k, v in times.items()}))


if __name__ == "__main__":
    main()
