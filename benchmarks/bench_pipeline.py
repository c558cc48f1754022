"""Frames per second of the served pipeline's steps on this CPU, for a preset.

    .venv/bin/python benchmarks/bench_pipeline.py [--preset fast] [--checkpoint C] [--runs 20]

points (real KITTI frames) -> voxelize (NumPy) -> VFE (onnxruntime) -> scatter into a reused
BEV buffer (NumPy, clearing only the cells the last frame wrote) -> 3DNet (onnxruntime) ->
decode + score threshold + rotated NMS (NumPy): the steps the service runs, timed one by one
in the same loop, median ms per frame. The in-graph scatter and the bundle are the export
issue's; this measures what the preset costs.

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
    import torch

    from model.networks import Yolo3D

    model = Yolo3D(config).eval()
    if checkpoint:
        from model.train import model_from_checkpoint

        model, config, _ = model_from_checkpoint(Path(checkpoint))
    t = config.max_points_per_voxel
    vox = torch.zeros(100, t, 7)
    num = torch.full((100,), t, dtype=torch.int64)
    torch.onnx.export(model.fln, (vox, num), folder / "vfe.onnx", opset_version=17,
                      input_names=["voxels", "num_points"], output_names=["features"],
                      dynamic_axes={"voxels": {0: "N"}, "num_points": {0: "N"}, "features": {0: "N"}},
                      dynamo=False)
    w, h, _ = config.grid_size
    grid = torch.zeros(1, config.bev_channels, h, w)
    torch.onnx.export(model.net, (grid,), folder / "3dnet.onnx", opset_version=17,
                      input_names=["grid"], output_names=["head"], dynamo=False)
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
    w, h, d = config.grid_size
    c = config.fln_out
    buffer = np.zeros((1, c * d, h, w), dtype=np.float32)
    last = (np.zeros((0, c), np.int64),) * 3
    frames = [kitti.read_velodyne(SAMPLES / "training" / "velodyne" / f"{i:06d}.bin") for i in range(3)]
    stages = ("voxelize", "vfe", "scatter", "3dnet", "decode+nms", "total")
    times = {s: [] for s in stages}
    chan = np.arange(c)[None, :] * d
    for r in range(runs + 1):
        for points in frames:
            t0 = time.perf_counter()
            v = voxelize(points, config)
            t1 = time.perf_counter()
            feats = vfe.run(None, {"voxels": v.voxels, "num_points": v.num_points.astype(np.int64)})[0]
            t2 = time.perf_counter()
            buffer[0, last[0], last[1], last[2]] = 0.0  # only what the last frame wrote
            ch = chan + v.coords[:, 0:1].astype(np.int64)
            yi = np.broadcast_to(v.coords[:, 1:2], ch.shape)
            xi = np.broadcast_to(v.coords[:, 2:3], ch.shape)
            buffer[0, ch, yi, xi] = feats
            last = (ch, yi, xi)
            t3 = time.perf_counter()
            head = net.run(None, {"grid": buffer})[0]
            t4 = time.perf_counter()
            boxes, obj, probs = decode_head(head[0], anchors, config)
            select_detections(boxes, obj, probs, config.score_threshold, config.nms_iou)
            t5 = time.perf_counter()
            if r == 0:
                continue  # warm-up round
            for s, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t5 - t0)):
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
