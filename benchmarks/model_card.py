"""The model card's numbers: a bundle on a validation set through the served pipeline, the
official KITTI evaluation of all three classes, and the training run's learning curve.

    .venv/bin/python benchmarks/model_card.py --data data/synth_val300 \
        [--model BUNDLE] [--run checkpoints/default_fast] [--plots docs/img] [--stem model_card]

Prints markdown: one AP table per class and overlap set (bbox, BEV, 3D, AOS rows; easy /
moderate / hard, R11 and R40 columns), then the learning curve's table when --run is given.
--plots writes the precision-recall curves and the learning curve as PNGs.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from yolo3d.model.eval.evaluation import DIFFICULTIES, METRICS, MIN_OVERLAP, SETS, evaluate_labels  # noqa: E402
from yolo3d.model.eval.report import plot_pr_curves  # noqa: E402
from yolo3d.model.results import predict_split, split_frame_ids  # noqa: E402
from yolo3d.server.pipeline import Pipeline  # noqa: E402

CLASSES = ("Car", "Pedestrian", "Cyclist")
# What the default-model issue asks of the shipped model (R40, moderate, strict overlaps).
GOALS = {"Car": 80.0, "Pedestrian": 50.0, "Cyclist": 50.0}


def ap_tables(result) -> list[str]:
    ap, n = result.to_json()["ap"], result.num_valid_gt
    lines = []
    for cls in result.classes:
        for s in SETS:
            thr = MIN_OVERLAP[s][cls]
            lines += [f"**{cls}**, {s} overlaps (bbox {thr[0]}, BEV {thr[1]}, 3D {thr[2]}); valid "
                      f"ground truths e/m/h {n[cls]['easy']} / {n[cls]['moderate']} / {n[cls]['hard']}",
                      "", "| metric | R11 easy | R11 moderate | R11 hard | R40 easy | R40 moderate "
                      "| R40 hard |", "| --- | --- | --- | --- | --- | --- | --- |"]
            for m in METRICS:
                vals = [ap[s][cls][m][r][d] for r in ("R11", "R40") for d in DIFFICULTIES]
                lines.append(f"| {m} | " + " | ".join("n/a" if v is None else f"{v:.2f}"
                                                       for v in vals) + " |")
            lines.append("")
    lines += ["| goal (3D, R40 moderate, strict) | wanted | reached |", "| --- | --- | --- |"]
    for cls in result.classes:
        got = ap["strict"][cls]["3d"]["R40"]["moderate"]
        lines.append(f"| {cls} | {GOALS[cls]:.0f} | {got:.2f} |")
    return lines


def learning_curve(run: Path, out: Path | None) -> list[str]:
    """metrics.csv of a training run -> a markdown table (and a PNG at `out`)."""
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    keys = ("bev_R40_moderate", "3d_R40_moderate")
    lines = ["| epoch | lr at its end | mean loss | Car BEV R40 mod | Car 3D R40 mod |",
             "| --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['epoch']} | {float(r['lr']):.2e} | {float(r['total']):.3f} | "
                     + " | ".join(f"{float(r[k]):.2f}" if r.get(k) else "-" for k in keys) + " |")
    if out is not None:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        epochs = [int(r["epoch"]) for r in rows]
        fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
        a.plot(epochs, [float(r["total"]) for r in rows], "o-")
        a.set_xlabel("epoch")
        a.set_ylabel("mean training loss")
        a.set_yscale("log")
        for k, name in zip(keys, ("BEV", "3D")):
            b.plot(epochs, [float(r[k]) if r.get(k) else float("nan") for r in rows], "o-",
                   label=f"Car AP_{name} R40 moderate")
        b.set_xlabel("epoch")
        b.set_ylabel("AP (%), held-out synthetic seed")
        b.set_ylim(0, 100)
        b.legend(loc="upper left")
        fig.tight_layout()
        fig.savefig(out, dpi=110)
        plt.close(fig)
        print(f"wrote {out}", file=sys.stderr)
    return lines


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="KITTI-layout validation root")
    ap.add_argument("--split", default="val")
    ap.add_argument("--model", default=None, help="bundle folder (default: the shipped one)")
    ap.add_argument("--provider", default="cpu")
    ap.add_argument("--run", type=Path, default=None, help="training run folder (metrics.csv)")
    ap.add_argument("--plots", type=Path, default=None, help="folder for the PNGs")
    ap.add_argument("--stem", default="model_card")
    args = ap.parse_args(argv)

    pipe = Pipeline(args.model, provider=args.provider)
    cfg = pipe.config
    ids = split_frame_ids(args.data, args.split)
    gts, dts = predict_split(
        lambda pts: pipe.detect(pts, score_threshold=cfg.eval_score_threshold).detections,
        args.data, ids, cfg, progress=True)
    result = evaluate_labels(gts, dts, CLASSES)
    print(f"model {pipe.bundle.name} ({pipe.bundle.hash}) on {pipe.runtime}: {len(ids)} frames of "
          f"{args.data}, score threshold {cfg.eval_score_threshold}\n")
    print("\n".join(ap_tables(result)) + "\n")
    if args.plots:
        args.plots.mkdir(parents=True, exist_ok=True)
        for p in plot_pr_curves(result, args.plots / f"{args.stem}_pr"):
            print(f"wrote {p}", file=sys.stderr)
    if args.run:
        curve = args.plots / f"{args.stem}_learning_curve.png" if args.plots else None
        print("\n".join(learning_curve(args.run, curve)))


if __name__ == "__main__":
    main()
