"""The same synthetic street without and with street furniture (`yolo3d synth --furniture`),
side by side in the bird's-eye view: the furniture's points red, the labelled boxes green.

    .venv/bin/python benchmarks/synth_furniture.py [--seed 100] [--frames 24] [--frame I]
                                                   [--out docs/img/synth_furniture.png]

It also prints, for frames 0..--frames-1 of the seed, the furniture points in the model's view
per scene type (docs/synthetic.md quotes them).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from yolo3d import drawing  # noqa: E402
from yolo3d.model.config import get_config  # noqa: E402
from yolo3d.model.synth.frame import frame_rng, furniture_rng, generate_frame  # noqa: E402
from yolo3d.model.synth.street import build_scene  # noqa: E402
from yolo3d.model.synth.scene import FURNITURE  # noqa: E402

VIEW = {"x_range": (0.0, 45.0), "y_range": (-22.0, 22.0)}
Z_RANGE = (-2.2, 1.0)  # m, LiDAR frame: the road to a little above the sensor


def in_view(points: np.ndarray, config) -> np.ndarray:
    """points (N, >=2) -> (N,) bool: inside the model's x / y range."""
    (x0, x1), (y0, y1) = config.x_range, config.y_range
    return (points[:, 0] >= x0) & (points[:, 0] < x1) & (points[:, 1] >= y0) & (points[:, 1] < y1)


def figure(seed: int, index: int, out: Path) -> None:
    """Frame `index` of `seed` without and with furniture -> a PNG at `out`."""
    plt = drawing.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.4))
    for ax, furnished in zip(axes, (False, True)):
        fr = generate_frame(seed, index, furniture=furnished)
        mine = fr.point_object == FURNITURE
        drawing.draw_bev_points(ax, fr.points[~mine], VIEW["x_range"], VIEW["y_range"], Z_RANGE,
                                cmap="Greys", vmin=-0.6, vmax=1.0, background="white",
                                title=f"seed {seed} frame {index} ({fr.scene_type}), "
                                      + ("with --furniture (its points red)" if furnished
                                         else "as yolo3d synth writes it by default"))
        if mine.any():
            ax.scatter(fr.points[mine, 1], fr.points[mine, 0], s=2.5, c="#d62728", lw=0)
        labelled = fr.labels.type != "DontCare"
        boxes = fr.label_boxes
        drawing.draw_footprints(ax, boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4],
                                boxes[:, 6], "#2ca02c", list(fr.labels.type[labelled]), lw=1.0)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    print(f"wrote {out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--frame", type=int, default=None,
                    help="the frame drawn (default: the counted one with the most furniture pieces "
                         "in the picture)")
    ap.add_argument("--frames", type=int, default=24, help="frames counted")
    ap.add_argument("--out", default=str(REPO / "docs" / "img" / "synth_furniture.png"))
    args = ap.parse_args()
    config = get_config("fast")
    counts: dict[str, list[int]] = {}
    shown = []
    for i in range(args.frames):
        fr = generate_frame(args.seed, i, furniture=True)
        mine = fr.points[fr.point_object == FURNITURE]
        counts.setdefault(fr.scene_type, []).append(int(in_view(mine, config).sum()))
        # The pieces (boxes and cylinders) standing in the picture's view.
        scene = build_scene(frame_rng(args.seed, i), furniture=furniture_rng(args.seed, i))[0]
        centres = np.r_[scene.box_centre[scene.box_obj == FURNITURE, :2],
                        scene.cyl_centre[scene.cyl_obj == FURNITURE, :2]]
        (x0, x1), (y0, y1) = VIEW["x_range"], VIEW["y_range"]
        shown.append(int(((centres[:, 0] >= x0) & (centres[:, 0] < x1) & (centres[:, 1] >= y0)
                          & (centres[:, 1] < y1)).sum()))
    print(f"furniture points in the model's view, frames 0-{args.frames - 1} of seed {args.seed}:")
    print("| scene | frames | min | median | max |\n| --- | ---: | ---: | ---: | ---: |")
    for kind, c in sorted(counts.items()):
        print(f"| {kind} | {len(c)} | {min(c)} | {int(np.median(c))} | {max(c)} |")
    figure(args.seed, int(np.argmax(shown)) if args.frame is None else args.frame, Path(args.out))


if __name__ == "__main__":
    main()
