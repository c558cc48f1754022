"""Frames per second of the served pipeline's steps on this CPU, for a preset.

    .venv/bin/python benchmarks/bench_pipeline.py [--preset fast] [--checkpoint C] [--runs 20]

points (real KITTI frames) -> voxelize (NumPy) -> vfe.onnx -> 3dnet.onnx (the BEV scatter runs
inside it) -> decode + score threshold + rotated NMS (NumPy): the steps the service runs, with
the graphs `export.onnx_export` writes, timed one by one in the same loop, median ms per frame.

`--time DIR --openvino-bf16`, run from an environment holding onnxruntime-openvino (without
torch), times the graphs a previous run left in DIR (`--keep DIR`) with the OpenVINO EP in bf16.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from model import kitti
from model.coding import decode_head, make_anchors
from model.config import Config, get_config
from model.nms import select_detections
from model.voxelize import voxelize

SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "kitti_samples"


def export(config: Config, folder: Path, checkpoint: str | None) -> None:
    from export.onnx_export import export_graphs
    from model.networks import Yolo3D

    model = Yolo3D(config)
    if checkpoint:
        from model.train import model_from_checkpoint

        model, config, _ = model_from_checkpoint(Path(checkpoint))
    export_graphs(model.eval(), folder)
    (folder / "config.json").write_text(json.dumps(config.to_dict()))


def session(path: Path, openvino_bf16: bool) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    providers = ["CPUExecutionProvider"]
    if openvino_bf16:
        providers = [("OpenVINOExecutionProvider", {
            "device_type": "CPU",
            "load_config": json.dumps({"CPU": {"INFERENCE_PRECISION_HINT": "bf16"}})})]
    return ort.InferenceSession(str(path), so, providers=providers)


def run(folder: Path, runs: int, openvino_bf16: bool) -> None:
    config = Config.from_dict(json.loads((folder / "config.json").read_text()))
    vfe = session(folder / "vfe.onnx", openvino_bf16)
    net = session(folder / "3dnet.onnx", openvino_bf16)
    anchors = make_anchors(config)
    frames = [kitti.read_velodyne(SAMPLES / "training" / "velodyne" / f"{i:06d}.bin") for i in range(3)]
    stages = ("voxelize", "vfe", "3dnet", "decode+nms", "total")
    times = {s: [] for s in stages}
    for r in range(runs + 1):
        for points in frames:
            t0 = time.perf_counter()
            v = voxelize(points, config)
            t1 = time.perf_counter()
            feats = vfe.run(None, {"voxels": v.voxels, "num_points": v.num_points})[0]
            t2 = time.perf_counter()
            head = net.run(None, {"features": feats, "coords": v.coords})[0]
            t3 = time.perf_counter()
            boxes, obj, probs = decode_head(head[0], anchors, config)
            select_detections(boxes, obj, probs, config.score_threshold, config.nms_iou)
            t4 = time.perf_counter()
            if r == 0:
                continue  # warm-up round
            for s, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
                times[s].append(dt * 1e3)
    provider = net.get_providers()[0] + (" bf16" if openvino_bf16 else " fp32")
    print(f"preset {config.preset}, {provider}, onnxruntime {ort.__version__}, load average "
          f"{os.getloadavg()[0]:.2f}, {runs} rounds x 3 real KITTI frames")
    print(f"{'stage':<12} {'median ms':>10}")
    for s in stages:
        print(f"{s:<12} {np.median(times[s]):>10.1f}")
    print(f"frames per second (median total): {1e3 / np.median(times['total']):.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--checkpoint", default=None, help="time a trained model instead of a fresh one")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--keep", default=None, help="export into this folder and keep the graphs")
    ap.add_argument("--time", default=None, help="only time graphs exported earlier into this folder")
    ap.add_argument("--openvino-bf16", action="store_true")
    args = ap.parse_args()
    if args.time:
        folder = Path(args.time)
    else:
        import tempfile

        folder = Path(args.keep or tempfile.mkdtemp())
        folder.mkdir(parents=True, exist_ok=True)
        export(get_config(args.preset), folder, args.checkpoint)
    run(folder, args.runs, args.openvino_bf16)


if __name__ == "__main__":
    main()
