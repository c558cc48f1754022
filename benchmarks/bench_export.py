"""PyTorch eager vs onnxruntime (CPU EP, fp32), per graph and per preset, on real KITTI frames.

    .venv/bin/python benchmarks/bench_export.py [--presets fast paper] [--runs 5]
    .venv/bin/python benchmarks/bench_export.py --grid [--presets fast] [--runs 15]

For each preset a model is built (weights do not change the time), exported with
`export.onnx_export.export_graphs`, and each graph is timed on the same voxels in the same loop:
the VFE (voxels -> features) and 3DNet (features + coords -> head; for PyTorch the scatter into
the BEV grid is `networks.scatter_to_bev`, for onnxruntime it runs inside 3dnet.onnx). Median ms
per frame, single process, default thread counts (torch and onnxruntime both use every core).

`--grid` instead measures what the bird's-eye-view scatter costs in 3dnet.onnx: onnxruntime's
profiler splits each run into the sparse front (every node up to the first layer's output) and
the rest of the CNN; beside it, in the same loop, the same CNN exported with a dense grid input
is fed a grid built on the host (a fresh zeroed grid plus a NumPy scatter, timed apart).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from yolo3d.export.onnx_export import export_graphs
from yolo3d.model import kitti
from yolo3d.model.config import get_config
from yolo3d.model.networks import Yolo3D, scatter_to_bev, with_batch_index
from yolo3d.model.voxelize import voxelize
from yolo3d.server.pipeline import vfe_inputs

SAMPLES = Path(__file__).resolve().parents[1] / "samples" / "kitti"


def _median_ms(fn, runs: int) -> float:
    fn()  # warm-up: first calls pay for allocation and kernel selection
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def bench_preset(preset: str, runs: int) -> dict[str, float]:
    cfg = get_config(preset)
    torch.manual_seed(0)
    model = Yolo3D(cfg).eval()
    folder = Path(tempfile.mkdtemp())
    vfe_path, net_path, _ = export_graphs(model, folder)
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    vfe = ort.InferenceSession(str(vfe_path), so, providers=["CPUExecutionProvider"])
    net = ort.InferenceSession(str(net_path), so, providers=["CPUExecutionProvider"])
    points = kitti.read_velodyne(SAMPLES / "training" / "velodyne" / "000001.bin")
    v = voxelize(points, cfg)
    tv, tn = torch.from_numpy(v.point_features), torch.from_numpy(v.num_points.astype(np.int64))
    tc = torch.from_numpy(with_batch_index(v.coords, 0))
    features = vfe.run(None, vfe_inputs(v))[0]
    tf = torch.from_numpy(features)

    def torch_net():
        return model.net(scatter_to_bev(tf, tc, 1, cfg))

    with torch.inference_mode():
        out = {
            "torch vfe": _median_ms(lambda: model.fln(tv, tn), runs),
            "ort vfe": _median_ms(lambda: vfe.run(None, vfe_inputs(v)), runs),
            "torch 3dnet": _median_ms(torch_net, runs),
            "ort 3dnet": _median_ms(lambda: net.run(None, {"features": features,
                                                           "coords": v.coords}), runs),
        }
    out["voxels"] = len(v.coords)
    return out


def bench_grid(preset: str, runs: int) -> dict[str, float]:
    import io
    import json

    cfg = get_config(preset)
    torch.manual_seed(0)
    model = Yolo3D(cfg).eval()
    folder = Path(tempfile.mkdtemp())
    vfe_path, net_path, _ = export_graphs(model, folder)
    w, h, d = cfg.grid_size
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        torch.onnx.export(model.net, (torch.zeros(1, cfg.bev_channels, h, w),), buffer,
                          opset_version=17, input_names=["grid"], output_names=["head"],
                          dynamo=False)
    so = ort.SessionOptions()
    so.enable_profiling = True
    so.profile_file_prefix = str(folder / "profile")
    sparse = ort.InferenceSession(str(net_path), so, providers=["CPUExecutionProvider"])
    dense = ort.InferenceSession(buffer.getvalue(), providers=["CPUExecutionProvider"])
    vfe = ort.InferenceSession(str(vfe_path), providers=["CPUExecutionProvider"])
    points = kitti.read_velodyne(SAMPLES / "training" / "velodyne" / "000001.bin")
    v = voxelize(points, cfg)
    features = vfe.run(None, vfe_inputs(v))[0]
    c = cfg.fln_out

    def host_grid():
        grid = np.zeros((1, c * d, h, w), np.float32)
        z, y, x = v.coords.T.astype(np.int64)
        grid[0, np.arange(c)[None, :] * d + z[:, None], y[:, None], x[:, None]] = features
        return grid

    times = {"sparse": [], "dense": [], "grid": []}
    for r in range(runs + 1):
        t0 = time.perf_counter()
        sparse.run(None, {"features": features, "coords": v.coords})
        t1 = time.perf_counter()
        grid = host_grid()
        t2 = time.perf_counter()
        dense.run(None, {"grid": grid})
        t3 = time.perf_counter()
        if r:
            times["sparse"].append((t1 - t0) * 1e3)
            times["grid"].append((t2 - t1) * 1e3)
            times["dense"].append((t3 - t2) * 1e3)
    events = json.loads(Path(sparse.end_profiling()).read_text())
    per_run: dict[int, list[float]] = {"front": [], "rest": []}
    runs_seen = [e for e in events if e.get("name") == "model_run"]
    for run in runs_seen[1:]:
        lo, hi = run["ts"], run["ts"] + run["dur"]
        nodes = [e for e in events if e.get("cat") == "Node" and lo <= e["ts"] <= hi
                 and e["name"].endswith("_kernel_time")]
        front = sum(e["dur"] for e in nodes if e["name"].startswith("sparse_front/"))
        per_run["front"].append(front / 1e3)
        per_run["rest"].append((sum(e["dur"] for e in nodes) - front) / 1e3)
    return {"voxels": len(v.coords), **{k: float(np.median(t)) for k, t in times.items()},
            **{k: float(np.median(t)) for k, t in per_run.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["fast", "paper"])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--grid", action="store_true", help="the cost of the BEV scatter instead")
    args = ap.parse_args()
    if args.grid:
        print(f"onnxruntime {ort.__version__} CPU EP, load average {os.getloadavg()[0]:.2f}, real "
              f"KITTI frame 000001, median of {args.runs}")
        print(f"{'preset':<7} {'voxels':>7} {'3dnet.onnx':>11} {'of it front':>12} {'rest':>7} "
              f"{'dense CNN':>10} {'host grid':>10}")
        for preset in args.presets:
            r = bench_grid(preset, args.runs)
            print(f"{preset:<7} {r['voxels']:>7} {r['sparse']:>11.1f} {r['front']:>12.1f} "
                  f"{r['rest']:>7.1f} {r['dense']:>10.1f} {r['grid']:>10.1f}")
        print(f"load average at the end {os.getloadavg()[0]:.2f}")
        return
    print(f"torch {torch.__version__} ({torch.get_num_threads()} threads), onnxruntime "
          f"{ort.__version__}, load average {os.getloadavg()[0]:.2f}, real KITTI frame 000001, "
          f"median of {args.runs}")
    print(f"{'preset':<7} {'voxels':>7} {'graph':<6} {'torch ms':>10} {'ort ms':>10} {'torch/ort':>10}")
    for preset in args.presets:
        r = bench_preset(preset, args.runs)
        for graph in ("vfe", "3dnet"):
            t, o = r[f"torch {graph}"], r[f"ort {graph}"]
            print(f"{preset:<7} {r['voxels']:>7} {graph:<6} {t:>10.1f} {o:>10.1f} {t / o:>10.2f}")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
