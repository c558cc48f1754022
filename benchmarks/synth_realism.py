"""How KITTI-like is the synthetic world? Compares synthetic frames with the three real KITTI
frames in samples/kitti: points per frame, range, height and reflectance histograms,
points per beam ring, points on cars by range, and a bird's-eye view of each.

    .venv/bin/python benchmarks/synth_realism.py [--frames 8] [--seed 0] [--out docs/img/synth_vs_real.png]

Prints a table and writes the figure. matplotlib is used here only.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from yolo3d.model import geometry, kitti
from yolo3d.model.synth.frame import generate_frame
from yolo3d.model.synth.sensor import infer_rings

REPO = Path(__file__).resolve().parents[1]
REAL = REPO / "samples" / "kitti"
RANGE_BINS = np.arange(0, 82, 2.0)
Z_BINS = np.arange(-3.0, 3.01, 0.1)
REFL_BINS = np.linspace(0, 1, 51)
CAR_RANGES = (10.0, 20.0, 40.0)


def real_frames():
    """-> list of (points (N, 4), boxes (M, 7), types (M,)) for the real frames."""
    out = []
    for fid in kitti.frame_ids(REAL):
        fp = kitti.FramePaths(REAL, fid)
        pts = kitti.read_velodyne(fp.velodyne)
        lab = kitti.read_labels(fp.label)
        cal = kitti.read_calib(fp.calib)
        keep = lab.type != "DontCare"
        boxes = geometry.camera_to_lidar_boxes(lab.location[keep], lab.dimensions[keep],
                                               lab.rotation_y[keep], cal)
        out.append((pts, boxes, lab.type[keep]))
    return out


def stats(points: np.ndarray) -> dict:
    r = np.linalg.norm(points[:, :3], axis=1)
    rings = infer_rings(points)
    per_ring = np.bincount(rings)
    return {
        "points": len(points),
        "rings": len(per_ring),
        "ring_median": float(np.median(per_ring)),
        "r50": float(np.median(r)),
        "r90": float(np.percentile(r, 90)),
        "far40": float((r > 40).mean()),
        "z10": float(np.percentile(points[:, 2], 10)),
        "z50": float(np.median(points[:, 2])),
        "z90": float(np.percentile(points[:, 2], 90)),
        "refl50": float(np.median(points[:, 3])),
        "refl0": float((points[:, 3] == 0).mean()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(REPO / "docs" / "img" / "synth_vs_real.png"))
    args = ap.parse_args()

    real = real_frames()
    synth = [generate_frame(args.seed, i) for i in range(args.frames)]

    rows = [("real " + str(i), stats(p)) for i, (p, _, _) in enumerate(real)]
    rows += [(f"synth {i} {f.scene_type[:4]}", stats(f.points)) for i, f in enumerate(synth)]
    keys = list(rows[0][1])
    print("| frame | " + " | ".join(keys) + " |")
    print("| --- " * (len(keys) + 1) + "|")
    for name, st in rows:
        print(f"| {name} | " + " | ".join(f"{st[k]:.3g}" if isinstance(st[k], float) else str(st[k])
                                          for k in keys) + " |")

    # Points on cars by range: synthetic cars with at most partial occlusion, binned +-3 m.
    dist, npts = [], []
    for f in synth:
        m = (f.classes == "Car") & (np.nan_to_num(f.visible_share) >= 0.8)
        dist.append(np.hypot(f.boxes[m, 0], f.boxes[m, 1]))
        npts.append(f.object_points[m])
    dist, npts = np.concatenate(dist), np.concatenate(npts)
    print("\npoints on a fully visible synthetic car (median, n) by range:")
    for r0 in CAR_RANGES:
        sel = np.abs(dist - r0) <= 3
        med = float(np.median(npts[sel])) if sel.any() else float("nan")
        print(f"  {r0:4.0f} m: {med:7.0f} (n={sel.sum()})")
    print("real labelled objects (points in box):")
    real_obj = []
    for p, boxes, types in real:
        inb = geometry.points_in_boxes(p, boxes).sum(axis=0)
        for b, t, n in zip(boxes, types, inb):
            d = float(np.hypot(b[0], b[1]))
            real_obj.append((d, int(n), str(t)))
            print(f"  {t:10s} {d:5.1f} m: {n}")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 3, figsize=(17, 14))
    colors = {"real": "tab:red", "synth": "tab:blue"}

    def hist(a, data, bins, label, color, log=False):
        h, e = np.histogram(data, bins=bins, density=True)
        a.step(e[:-1], h, where="post", color=color, alpha=0.75, lw=1.2, label=label)
        if log:
            a.set_yscale("log")

    for k, (p, _, _) in enumerate(real):
        lab = "real KITTI" if k == 0 else None
        r = np.linalg.norm(p[:, :3], axis=1)
        hist(ax[0, 1], r, RANGE_BINS, lab, colors["real"], log=True)
        hist(ax[0, 2], p[:, 2], Z_BINS, lab, colors["real"], log=True)
        hist(ax[1, 0], p[:, 3], REFL_BINS, lab, colors["real"])
        ax[1, 1].plot(np.bincount(infer_rings(p)), color=colors["real"], lw=1.2, label=lab)
    for k, f in enumerate(synth):
        lab = "synthetic" if k == 0 else None
        p = f.points
        r = np.linalg.norm(p[:, :3], axis=1)
        hist(ax[0, 1], r, RANGE_BINS, lab, colors["synth"], log=True)
        hist(ax[0, 2], p[:, 2], Z_BINS, lab, colors["synth"], log=True)
        hist(ax[1, 0], p[:, 3], REFL_BINS, lab, colors["synth"])
        ax[1, 1].plot(np.bincount(infer_rings(p)), color=colors["synth"], lw=0.8, alpha=0.6, label=lab)
    n_real = [len(p) for p, _, _ in real]
    n_syn = [len(f.points) for f in synth]
    ax[0, 0].bar(range(len(n_real)), n_real, color=colors["real"], label="real KITTI")
    ax[0, 0].bar(range(len(n_real), len(n_real) + len(n_syn)), n_syn, color=colors["synth"],
                 label="synthetic")
    ax[0, 0].set_title("points per frame")
    ax[0, 0].set_ylim(0, 140000)
    ax[0, 0].legend()
    ax[0, 1].set_title("range histogram (density)")
    ax[0, 1].set_xlabel("range m")
    ax[0, 2].set_title("height histogram (density)")
    ax[0, 2].set_xlabel("z m (LiDAR frame)")
    ax[1, 0].set_title("reflectance histogram (density)")
    ax[1, 1].set_title("points per beam ring (ring from the azimuth wrap)")
    ax[1, 1].set_xlabel("ring (0 = top beam)")
    for a in (ax[0, 1], ax[0, 2], ax[1, 0], ax[1, 1]):
        a.legend()

    a = ax[1, 2]
    a.scatter(dist, np.maximum(npts, 0.8), s=8, alpha=0.5, color=colors["synth"],
              label="synthetic Car (visible share >= 0.8)")
    for d, n, t in real_obj:
        a.scatter([d], [max(n, 0.8)], s=60, marker="*", color=colors["real"])
        a.annotate(f"real {t}", (d, max(n, 0.8)), fontsize=8)
    for r0 in CAR_RANGES:
        sel = np.abs(dist - r0) <= 3
        if sel.any():
            a.scatter([r0], [np.median(npts[sel])], s=90, marker="s", color="k")
    a.set_yscale("log")
    a.set_xlabel("range m")
    a.set_title("points on an object (black: synthetic car median at 10/20/40 m)")
    a.legend(fontsize=8)

    def bev(a, p, boxes, title):
        m = (np.abs(p[:, 0]) < 60) & (np.abs(p[:, 1]) < 40)
        a.scatter(p[m, 0], p[m, 1], s=0.05, c=p[m, 2], cmap="viridis", vmin=-2.2, vmax=1.5)
        for c in geometry.bev_corners(boxes):
            c = np.vstack([c, c[:1]])
            a.plot(c[:, 0], c[:, 1], color="r", lw=0.8)
        a.set_aspect("equal")
        a.set_xlim(-60, 60)
        a.set_ylim(-40, 40)
        a.set_title(title)

    bev(ax[2, 0], real[1][0], real[1][1], "real KITTI 000001 (bird's-eye, colour = z)")
    bev(ax[2, 1], real[2][0], real[2][1], "real KITTI 000002")
    f = synth[0]
    bev(ax[2, 2], f.points, f.label_boxes, f"synthetic seed {args.seed} frame 0 ({f.scene_type}), "
                                           "labelled boxes")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
