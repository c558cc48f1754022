"""How fast can 3DNet run on this CPU? Candidate `fast` configurations side by side.

Each candidate keeps the thesis' design (VFE + the 13-conv YOLO-style 3DNet, 1.6 m output
cells) and changes only widths, the voxel size or the number of pooling stages. Each 3DNet is
exported to ONNX and timed with onnxruntime's CPU execution provider (the fallback every machine
has), fp32, interleaved runs, median ms; GMACs from `model.model_info`.

    python benchmarks/bench_fast_preset.py [--runs 15] [--keep DIR]

With `--keep DIR` the graphs stay in DIR, and an environment holding onnxruntime-openvino
instead of onnxruntime can time them in bf16 (that package replaces onnxruntime, so it lives in
its own virtual environment, without torch):

    OV_ENV/bin/python benchmarks/bench_fast_preset.py --time DIR --openvino-bf16
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import json

import numpy as np
import onnxruntime as ort

from yolo3d.model.config import PAPER_3DNET, get_config
from yolo3d.model.model_info import layer_table


def scaled(layers, first_two: float, rest: float):
    out, conv = [], 0
    for layer in layers:
        if layer[0] == "conv":
            conv += 1
            f = first_two if conv <= 2 else rest
            out.append(("conv", layer[1], max(8, int(layer[2] * f))))
        else:
            out.append(layer)
    return tuple(out)


def without_first_pool(layers):
    i = next(k for k, layer in enumerate(layers) if layer[0] == "pool")
    return layers[:i] + layers[i + 1:]


CANDIDATES = {
    "SPEC fast row (z 0.4 m, widths 1/2)": dict(net_layers=scaled(PAPER_3DNET, 0.5, 0.5)),
    "z 0.4 m, widths 1/4": dict(net_layers=scaled(PAPER_3DNET, 0.25, 0.25)),
    "z 0.8 m, widths 1/2": dict(voxel_size=(0.2, 0.2, 0.8), net_layers=scaled(PAPER_3DNET, 0.5, 0.5)),
    "z 0.8 m, conv1-2 1/4, rest 1/2": dict(voxel_size=(0.2, 0.2, 0.8),
                                           net_layers=scaled(PAPER_3DNET, 0.25, 0.5)),
    "z 0.8 m, widths 1/4": dict(voxel_size=(0.2, 0.2, 0.8), net_layers=scaled(PAPER_3DNET, 0.25, 0.25)),
    "z 0.8 m, widths 1/4, C = 8": dict(voxel_size=(0.2, 0.2, 0.8), fln_out=8, vfe_widths=(8, 8, 8),
                                       net_layers=scaled(PAPER_3DNET, 0.25, 0.25)),
    # 0.4 m voxels with one pooling stage fewer keep the 1.6 m output cells.
    "0.4 x 0.4 x 0.4 m, stride 4, widths 1/2": dict(
        voxel_size=(0.4, 0.4, 0.4), net_layers=without_first_pool(scaled(PAPER_3DNET, 0.5, 0.5))),
    "0.4 x 0.4 x 0.8 m, stride 4, widths 1/2": dict(
        voxel_size=(0.4, 0.4, 0.8), net_layers=without_first_pool(scaled(PAPER_3DNET, 0.5, 0.5))),
}


def export_all(folder: str) -> list[dict]:
    import torch

    from yolo3d.model.networks import ThreeDNet

    rows = []
    for i, (name, over) in enumerate(CANDIDATES.items()):
        cfg = get_config("fast", **over)
        w, h, _ = cfg.grid_size
        x = torch.zeros(1, cfg.bev_channels, h, w)
        path = os.path.join(folder, f"{i}.onnx")
        torch.onnx.export(ThreeDNet(cfg).eval(), (x,), path, opset_version=17,
                          input_names=["grid"], output_names=["head"], dynamo=False)
        macs = sum(r.macs for r in layer_table(cfg) if r.name.startswith(("conv", "maxpool")))
        rows.append({"name": name, "path": path, "shape": list(x.shape), "macs": macs})
    with open(os.path.join(folder, "candidates.json"), "w") as f:
        json.dump(rows, f)
    return rows


def time_all(rows: list[dict], runs: int, openvino_bf16: bool) -> None:
    sessions = []
    for row in rows:
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if openvino_bf16:
            providers = [("OpenVINOExecutionProvider",
                          {"device_type": "CPU",
                           "load_config": json.dumps({"CPU": {"INFERENCE_PRECISION_HINT": "bf16"}})})]
        else:
            providers = ["CPUExecutionProvider"]
        sess = ort.InferenceSession(row["path"], so, providers=providers)
        shape = row["shape"]
        rng = np.random.default_rng(0)
        # A BEV grid is mostly empty: about 5 % of cells hold a voxel.
        grid = (rng.standard_normal(shape) * (rng.random(shape) < 0.05)).astype(np.float32)
        sess.run(None, {"grid": grid})  # warm-up
        sessions.append((row, sess, {"grid": grid}, []))
    provider = sessions[0][1].get_providers()[0]
    for _ in range(runs):  # interleaved, so a burst of load hits every candidate alike
        for _, sess, feed, times in sessions:
            t0 = time.perf_counter()
            sess.run(None, feed)
            times.append((time.perf_counter() - t0) * 1e3)
    label = "OpenVINO EP bf16" if openvino_bf16 else "CPU EP fp32"
    print(f"load average {os.getloadavg()[0]:.2f}, onnxruntime {ort.__version__}, "
          f"session provider {provider} ({label}), {runs} interleaved runs")
    print(f"\n{'candidate':<42} {'GMACs':>7} {'median ms':>10} {'x first':>8}")
    base = None
    for row, _, _, times in sessions:
        med = float(np.median(times))
        base = base or med
        print(f"{row['name']:<42} {row['macs'] / 1e9:>7.2f} {med:>10.1f} {med / base:>8.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--keep", default=None, help="export the graphs into this folder and keep them")
    ap.add_argument("--time", default=None, help="only time the graphs exported into this folder")
    ap.add_argument("--openvino-bf16", action="store_true",
                    help="time with the OpenVINO execution provider in bf16")
    args = ap.parse_args()
    if args.time:
        with open(os.path.join(args.time, "candidates.json")) as f:
            rows = json.load(f)
    else:
        folder = args.keep or tempfile.mkdtemp()
        os.makedirs(folder, exist_ok=True)
        rows = export_all(folder)
    time_all(rows, args.runs, args.openvino_bf16)


if __name__ == "__main__":
    main()
