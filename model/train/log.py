"""A run's logs: steps.csv and metrics.csv (appended as it goes, cut back on resume), the
loss curve loss.png, and the line printed after each epoch."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from yolo3d.model.train.loss import LOSS_TERMS


def format_epoch(row: dict) -> str:
    """A metrics.csv row -> the line printed after its epoch."""
    parts = [f"epoch {row['epoch']}", f"loss {row['total']:.4f}"]
    parts += [f"{k} {row[k]:.4f}" for k in LOSS_TERMS[:-1] if k in row]
    if "3d_R40_moderate" in row:
        parts.append("Car AP_BEV R40 e/m/h " + "/".join(f"{row[f'bev_R40_{d}']:.2f}" for d in ("easy", "moderate", "hard")))
        parts.append("AP_3D R40 e/m/h " + "/".join(f"{row[f'3d_R40_{d}']:.2f}" for d in ("easy", "moderate", "hard")))
    return ", ".join(parts)


def drop_rows_after(path: Path, column: str, last: int) -> None:
    """Keep only the rows of a CSV log whose `column` is at most `last`."""
    if not path.exists():
        return
    with open(path) as f:
        reader = csv.DictReader(f)
        keys, rows = reader.fieldnames or [], list(reader)
    kept = [r for r in rows if int(float(r[column])) <= last]
    if len(kept) < len(rows):
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(kept)


def append_csv(path: Path, row: dict) -> None:
    """One row onto a CSV log, its header written first (and the file rewritten when new
    columns appear)."""
    new = not path.exists()
    if not new:
        with open(path) as f:
            header = next(csv.reader(f), [])
        if header != list(row):
            # Columns changed (validation columns appear on the first validated epoch): rewrite.
            with open(path) as f:
                rows = list(csv.DictReader(f))
            keys = list(dict.fromkeys([*header, *row]))
            with open(path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=keys)
                w.writeheader()
                w.writerows(rows)
                w.writerow(row)
            return
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def plot_losses(steps_csv: Path, out: Path) -> None:
    """Every loss term of steps.csv against the step, smoothed, on a log scale -> a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(steps_csv) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    step = np.array([int(r["step"]) for r in rows])
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    for term in (k for k in LOSS_TERMS if k in rows[0]):
        y = np.array([float(r[term]) for r in rows])
        k = max(1, len(y) // 50)  # a running mean keeps the curve readable
        smooth = np.convolve(y, np.ones(k) / k, mode="valid")
        ax.plot(step[k - 1:], smooth, label=term, lw=2 if term == "total" else 1)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (per frame)")
    ax.legend(ncol=4, fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
