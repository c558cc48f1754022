"""Speed of one training step in each precision, on the same batches, side by side.

    .venv/bin/python benchmarks/bench_train_step.py --data DIR [--preset fast] [--rounds 8]
        [--batch-size 4] [--threads 2]

It collates a few training batches of DIR once (augmentation on, as in training), then runs
`model.train.loop.train_step` (forward under autocast or not, ignore mask, loss, backward, clipping,
AdamW) for fp32 and mixed in turn, round after round, from the same initial weights: each
precision gets its own copy of the model and optimiser. The table gives the median seconds per
step and the ratio, measured in the same run. Data loading is left out: in a real epoch the
DataLoader workers prepare batches beside the step, on the same cores.
"""
from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.common import cpu_name, load_average  # noqa: E402
from yolo3d.model.coding import make_anchors  # noqa: E402
from yolo3d.model.config import get_config  # noqa: E402
from yolo3d.model.networks import Yolo3D  # noqa: E402
from yolo3d.model.predict import resolve_device  # noqa: E402
from yolo3d.model.results import split_frame_ids  # noqa: E402
from yolo3d.model.train.dataset import KittiDataset, collate  # noqa: E402
from yolo3d.model.train.loop import (cpu_has_native_bf16, dtype_name, forward_dtype,  # noqa: E402
                                     grad_scaler, train_step)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path, help="KITTI-layout root (train split)")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--rounds", type=int, default=8, help="steps per precision (default 8)")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--batches", type=int, default=4, help="distinct batches, reused in turn")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    config = get_config(args.preset)
    ids = split_frame_ids(args.data, "train")[: args.batches * args.batch_size]
    if len(ids) < args.batch_size:
        print(f"{args.data}: fewer than {args.batch_size} training frames", file=sys.stderr)
        return 2
    dataset = KittiDataset(args.data, ids, config, train=True)
    batches = [collate([dataset[i] for i in range(b, min(b + args.batch_size, len(ids)))])
               for b in range(0, len(ids), args.batch_size)]
    anchors = make_anchors(config)

    torch.manual_seed(config.seed)
    base = Yolo3D(config).to(device).train()
    runs = {}
    for precision in ("fp32", "mixed"):
        model = copy.deepcopy(base)
        amp_dtype = forward_dtype(precision, device)
        runs[precision] = {
            "model": model, "amp_dtype": amp_dtype, "times": [], "losses": [],
            "optimizer": torch.optim.AdamW(model.parameters(), lr=config.train.lr,
                                           weight_decay=config.train.weight_decay),
            "scaler": grad_scaler(device, amp_dtype),
        }

    print(f"# bench_train_step: preset {args.preset}, batch {args.batch_size}, "
          f"{len(batches)} batches of {args.data}, {args.rounds} steps per precision")
    print(f"# {cpu_name()}, {args.threads} threads, torch "
          f"{torch.__version__}, device {device}; native bfloat16 on this CPU: "
          f"{cpu_has_native_bf16()}")
    print(f"# load average at start: {load_average()}")
    for r in range(args.rounds + 1):  # round 0 warms up (oneDNN picks its kernels)
        order = list(runs) if r % 2 else list(runs)[::-1]
        for precision in order:
            run = runs[precision]
            batch = batches[r % len(batches)]
            t0 = time.perf_counter()
            values = train_step(run["model"], run["optimizer"], run["scaler"], batch, anchors,
                                config, device, run["amp_dtype"])
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if r:
                run["times"].append(time.perf_counter() - t0)
                run["losses"].append(values["total"])
    print(f"# load average at end: {load_average()}")
    print()
    print("| precision | runs in | median s / step | vs fp32 | loss, first -> last step |")
    print("| --- | --- | ---: | ---: | --- |")
    ref = float(np.median(runs["fp32"]["times"]))
    for precision, run in runs.items():
        med = float(np.median(run["times"]))
        print(f"| {precision} | {dtype_name(run['amp_dtype'])} | {med:.3f} | {med / ref:.2f}x | "
              f"{run['losses'][0]:.2f} -> {run['losses'][-1]:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
