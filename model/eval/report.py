"""The evaluation's report: the devkit's text table and precision-recall pictures."""
from __future__ import annotations

import math
from pathlib import Path

from yolo3d.model.eval.evaluation import DIFFICULTIES, METRICS, MIN_OVERLAP, SETS, EvalResult


def _fmt(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"


def format_table(result: EvalResult) -> str:
    """The results as text, in the layout the devkit's Python ports print and KITTI papers
    quote: per class and overlap set an "AP@" (R11) and an "AP_R40@" block, each with bbox /
    bev / 3d / aos rows of easy, moderate, hard AP in percent ("n/a": not evaluated)."""
    lines = [f"KITTI object evaluation: {result.num_frames} frames, {result.num_gt} labelled "
             f"objects, {result.num_dt} detections"]
    for cls in result.classes:
        n = result.num_valid_gt[cls]
        lines.append("")
        lines.append(f"{cls}: valid ground truths (easy, moderate, hard): {n['easy']}, "
                     f"{n['moderate']}, {n['hard']}")
        for s in SETS:
            thr = ", ".join(f"{t:.2f}" for t in MIN_OVERLAP[s][cls])
            for r, tag in (("R11", "AP"), ("R40", "AP_R40")):
                lines.append(f"{cls} {tag}@{thr}:")
                for m in METRICS:
                    vals = result.ap[s][cls][m][r]
                    lines.append(f"{m:<4} AP:" + ", ".join(_fmt(vals[d]) for d in DIFFICULTIES))
    return "\n".join(lines) + "\n"


def plot_pr_curves(result: EvalResult, out_dir: Path) -> list[Path]:
    """Precision-recall PNGs: per class and overlap set, BEV and 3D side by side, one curve per
    difficulty, on the devkit's recall axis (threshold i at i / 40). Returns the paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    colours = {"easy": "tab:green", "moderate": "tab:blue", "hard": "tab:red"}
    for cls in result.classes:
        for s in SETS:
            fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
            thr = MIN_OVERLAP[s][cls]
            for ax, metric, title, t in ((axes[0], "bev", "Bird's eye view", thr[1]),
                                         (axes[1], "3d", "3D", thr[2])):
                curve = result.curves[s][cls][metric]
                if curve is None:
                    ax.text(0.5, 0.5, "not evaluated\n(no valid detections of this class)",
                            ha="center", va="center", transform=ax.transAxes)
                else:
                    for k, dn in enumerate(DIFFICULTIES):
                        ap40 = result.ap[s][cls][metric]["R40"][dn]
                        ax.plot(curve.recall_axis, curve.precision[k], color=colours[dn],
                                lw=2, label=f"{dn.capitalize()} (AP_R40 {ap40:.2f})")
                    ax.legend(loc="lower left")
                ax.set_xlim(0, 1)
                ax.set_ylim(0, 1.02)
                ax.set_xlabel("Recall")
                ax.set_ylabel("Precision")
                ax.set_title(f"{cls}, {title} (IoU > {t:g})")
                ax.grid(alpha=0.3)
            fig.tight_layout()
            path = out_dir / f"pr_{cls.lower()}_{s}.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            paths.append(path)
    return paths
