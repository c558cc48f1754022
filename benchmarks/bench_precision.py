"""Speed and AP of a bundle's precisions and runtimes, on synthetic validation frames.

    .venv/bin/python benchmarks/bench_precision.py --data DIR [--model BUNDLE] [--frames 200]
        [--variants cpu:fp32 cpu:fp16 cpu:int8] [--json out.json]

    # the OpenVINO variants, from an environment holding onnxruntime-openvino (no torch needed):
    PYTHONPATH=. /work/ov-venv/bin/python benchmarks/bench_precision.py --data DIR \
        --variants openvino:fp32 openvino:bf16 openvino:int8

Each variant runs the served pipeline (`server.pipeline.Pipeline`) over the same frames at the
evaluation threshold, and the official protocol scores it (R40, moderate: Car AP_3D and AP_BEV
at 0.7, Pedestrian and Cyclist AP_3D at 0.5). Speed: median ms of the two graphs (vfe + 3dnet)
per frame, measured during the same pass. fp16 is a GPU precision; on the CPU EP it is run for
its AP only (its speed there means nothing).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

from yolo3d.model.eval.evaluation import evaluate_labels
from yolo3d.model.results import predict_split, split_frame_ids
from yolo3d.server.pipeline import Pipeline

COLUMNS = (("Car", "3d"), ("Car", "bev"), ("Pedestrian", "3d"), ("Cyclist", "3d"))


def run_variant(bundle: str | None, provider: str, precision: str, data: Path,
                ids: list[str]) -> dict:
    pipeline = Pipeline(bundle, provider=provider, precision=precision)
    graph_ms = []

    def detect(points):
        r = pipeline.detect(points, score_threshold=pipeline.config.eval_score_threshold)
        graph_ms.append(r.timings_ms["vfe"] + r.timings_ms["3dnet"])
        return r.detections

    gts, dts = predict_split(detect, data, ids, pipeline.config, progress=True)
    ap = evaluate_labels(gts, dts, classes=("Car", "Pedestrian", "Cyclist")).to_json()["ap"]["strict"]
    return {"runtime": pipeline.runtime, "graphs_ms": float(np.median(graph_ms[1:] or graph_ms)),
            **{f"{cls} {metric}": float(ap[cls][metric]["R40"]["moderate"])
               for cls, metric in COLUMNS}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="KITTI-layout root with ImageSets/val.txt")
    ap.add_argument("--split", default="val")
    ap.add_argument("--model", default=None, help="bundle folder (default: the shipped one)")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--variants", nargs="+", default=["cpu:fp32", "cpu:fp16", "cpu:int8"],
                    help="provider:precision pairs")
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args()
    ids = split_frame_ids(Path(args.data), args.split)[: args.frames]
    print(f"{len(ids)} frames of {args.data}, load average {os.getloadavg()[0]:.2f}")
    rows = []
    for variant in args.variants:
        provider, precision = variant.split(":")
        rows.append({"variant": variant, **run_variant(args.model, provider, precision,
                                                       Path(args.data), ids)})
    head = f"{'runtime':<34} {'graphs ms':>9} " + " ".join(f"{c + ' ' + m:>14}" for c, m in COLUMNS)
    print("AP: R40, moderate, official thresholds")
    print(head)
    for r in rows:
        print(f"{r['runtime']:<34} {r['graphs_ms']:>9.1f} "
              + " ".join(f"{r[c + ' ' + m]:>14.2f}" for c, m in COLUMNS))
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
