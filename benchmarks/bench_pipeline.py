"""Frames per second of the served pipeline, stage by stage, on this CPU.

    .venv/bin/python benchmarks/bench_pipeline.py [--model BUNDLE] [--provider cpu] [--runs 20]
    .venv/bin/python benchmarks/bench_pipeline.py --checkpoint C     # exported first (torch)
    .venv/bin/python benchmarks/bench_pipeline.py --preset paper     # an untrained model (torch)
    PYTHONPATH=. OV_ENV/bin/python benchmarks/bench_pipeline.py --provider openvino --precision bf16

server.pipeline.Pipeline, the object the service runs, on the three real KITTI frames (whole
clouds): voxelize (NumPy) -> vfe.onnx -> 3dnet.onnx -> decode + score threshold + rotated NMS,
each stage timed by the pipeline itself, median ms per frame after one warm-up round. With
--model (default: the shipped bundle) nothing needs torch, so an environment holding only
onnxruntime-openvino can time the OpenVINO EP.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from yolo3d.model import kitti  # noqa: E402
from yolo3d.server.pipeline import STAGES, Pipeline  # noqa: E402

SAMPLES = Path(__file__).resolve().parents[1] / "samples" / "kitti"


def export_temporary(checkpoint: str | None, preset: str, folder: Path) -> Path:
    """A bundle (fp32 only) of a checkpoint, or of an untrained model of `preset`, in folder."""
    import torch

    from yolo3d.export.bundle import export_bundle
    from yolo3d.model.checkpoint import save_checkpoint
    from yolo3d.model.config import get_config
    from yolo3d.model.networks import Yolo3D
    from yolo3d.model.train.loop import grad_scaler

    if checkpoint is None:
        config = get_config(preset)
        model = Yolo3D(config)
        checkpoint = folder / "untrained.pt"
        save_checkpoint(checkpoint, model, torch.optim.AdamW(model.parameters()),
                        grad_scaler(torch.device("cpu"), None), config, 0, 0, -1.0, [], "")
    export_bundle(Path(checkpoint), folder / "bundle", precisions=("fp32",))
    return folder / "bundle"


def time_pipeline(pipe: Pipeline, frames: list[np.ndarray], runs: int) -> dict[str, list[float]]:
    """runs rounds over the frames (after one warm-up round) -> ms per stage, one per frame."""
    times = {s: [] for s in (*STAGES, "total")}
    for r in range(runs + 1):
        for points in frames:
            ms = pipe.detect(points).timings_ms
            if r:
                for s in times:
                    times[s].append(ms[s])
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="bundle folder (default: the shipped one)")
    ap.add_argument("--checkpoint", default=None, help="export this checkpoint and time it")
    ap.add_argument("--preset", default=None, help="export an untrained model of this preset")
    ap.add_argument("--provider", default="cpu", help="auto, cuda, openvino or cpu (default cpu)")
    ap.add_argument("--precision", default="auto", help="auto, fp32, fp16, bf16 or int8")
    ap.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    ap.add_argument("--runs", type=int, default=20)
    args = ap.parse_args()
    if sum(x is not None for x in (args.model, args.checkpoint, args.preset)) > 1:
        ap.error("give one of --model, --checkpoint, --preset")

    frames = [kitti.read_velodyne(SAMPLES / "training" / "velodyne" / f"{i:06d}.bin")
              for i in range(3)]
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if args.checkpoint or args.preset:
            model = export_temporary(args.checkpoint, args.preset or "fast", Path(tmp))
        pipe = Pipeline(model, provider=args.provider, precision=args.precision,
                        threads=args.threads)
        times = time_pipeline(pipe, frames, args.runs)
    import onnxruntime as ort

    print(f"model {pipe.bundle.name} ({pipe.config.preset} preset) on {pipe.runtime}, onnxruntime "
          f"{ort.__version__}, load average {os.getloadavg()[0]:.2f}, {args.runs} rounds x 3 "
          f"real KITTI frames\n")
    print("| stage | median ms |\n| --- | ---: |")
    for s in times:
        print(f"| {s} | {np.median(times[s]):.1f} |")
    print(f"\nframes per second (median total): {1e3 / np.median(times['total']):.1f}")


if __name__ == "__main__":
    main()
