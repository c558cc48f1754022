"""Pictures of a frame: the bird's-eye view and the camera view, with ground truth and predictions.

As the thesis' Figure 5.2: ground truth green, predictions red. The BEV shades each point by its
height and draws every box with a line from its centre to its front, so a wrong heading shows.
matplotlib is imported inside the functions (Agg backend), so importing this module is cheap.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from yolo3d import drawing
from yolo3d.model import geometry, kitti
from yolo3d.model.config import Config

GT_COLOUR = "#2ecc40"
PRED_COLOUR = "#ff2d2d"


def _labels(n: int, names=None, scores=None) -> list[str]:
    """n boxes' names (n,) and scores (n,) -> n labels "Car 0.87"; a NaN score (a label file's
    ground truth has none) is left out."""
    labels = []
    for i in range(n):
        text = [str(names[i])] if names is not None else []
        if scores is not None and np.isfinite(scores[i]):
            text.append(f"{scores[i]:.2f}")
        labels.append(" ".join(text))
    return labels


def _draw_boxes(ax, boxes: np.ndarray, colour: str, names=None, scores=None) -> None:
    """boxes (M, 7) LiDAR frame, names (M,), scores (M,), drawn onto an axes of `draw_bev`."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    drawing.draw_footprints(ax, boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 6],
                            colour, _labels(len(boxes), names, scores))


def draw_bev(ax, points: np.ndarray, gt_boxes: np.ndarray | None = None,
             pred_boxes: np.ndarray | None = None, *, config: Config | None = None,
             gt_names=None, pred_names=None, pred_scores=None, title: str | None = None) -> None:
    """Draw a BEV onto a matplotlib axes. points (N, >=3), boxes (M, 7) in the LiDAR frame,
    names and scores (M,) each; the view is the config's x/y range, shaded over its z range.

    The horizontal axis is y (left of the car on the left), the vertical axis x (forward up)."""
    cfg = config or Config()
    drawing.draw_bev_points(ax, points, cfg.x_range, cfg.y_range, cfg.z_range, cmap="viridis",
                            vmin=0.0, vmax=1.0, background="black", title=title)
    if gt_boxes is not None:
        _draw_boxes(ax, gt_boxes, GT_COLOUR, gt_names)
    if pred_boxes is not None:
        _draw_boxes(ax, pred_boxes, PRED_COLOUR, pred_names, pred_scores)


def draw_camera(ax, image: np.ndarray, calib: kitti.Calib, gt: kitti.Labels | None = None,
                pred: kitti.Labels | None = None, title: str | None = None) -> None:
    """Draw camera-frame boxes projected onto image 2. image (H, W, 3); labels in KITTI form."""
    height, width = image.shape[:2]
    ax.imshow(image)
    for labels, colour in ((gt, GT_COLOUR), (pred, PRED_COLOUR)):
        if labels is None or len(labels) == 0:
            continue
        labels = labels[labels.type != "DontCare"]
        corners = geometry.camera_box_corners(labels.location, labels.dimensions,
                                              labels.rotation_y)
        for c in corners:
            if (c[:, 2] < geometry.NEAR_PLANE).any():
                continue  # a box reaching behind the camera has no honest perspective drawing
            uv, _ = calib.rect_to_image(c)
            for a, b in geometry.BOX_EDGES:
                ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=colour, lw=0.9)
            # A cross on the front face shows the heading in the image too.
            for a, b in ((0, 7), (3, 4)):
                ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=colour, lw=0.6)
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=9)


def _lidar_boxes(labels: kitti.Labels, calib: kitti.Calib) -> tuple[np.ndarray, np.ndarray]:
    """Non-DontCare labels -> (LiDAR boxes (M, 7), class names (M,))."""
    objects = labels[labels.type != "DontCare"]
    boxes = geometry.camera_to_lidar_boxes(objects.location, objects.dimensions,
                                           objects.rotation_y, calib)
    return boxes, objects.type


def render_frame(root: Path, frame_id: str, out: Path, predictions: Path | None = None,
                 split: str = "training", camera: bool = True,
                 config: Config | None = None) -> list[Path]:
    """Render one KITTI-layout frame to PNGs: the BEV at `out` and, when the frame has an
    image_2 picture and `camera` is set, the camera view at `out` with a `_camera` suffix.

    `predictions` is a folder of KITTI result files (a missing file for this frame means no
    predictions). Returns the paths written."""
    plt = drawing.pyplot()
    paths = kitti.FramePaths(Path(root), frame_id, split)
    if not paths.velodyne.exists():
        raise FileNotFoundError(f"no velodyne scan {paths.velodyne}")
    points = kitti.read_velodyne(paths.velodyne)
    calib = kitti.read_calib(paths.calib)
    gt = kitti.read_labels(paths.label) if paths.label.exists() else kitti.Labels()
    pred = None
    if predictions is not None:
        pred_file = Path(predictions) / f"{frame_id}.txt"
        pred = kitti.read_labels(pred_file) if pred_file.exists() else kitti.Labels()

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    gt_boxes, gt_names = _lidar_boxes(gt, calib)
    pred_boxes, pred_names, pred_scores = None, None, None
    if pred is not None:
        pred_boxes, pred_names = _lidar_boxes(pred, calib)
        pred_scores = pred[pred.type != "DontCare"].score

    fig, ax = plt.subplots(figsize=(7, 6.6), dpi=130)
    draw_bev(ax, points, gt_boxes, pred_boxes, config=config, gt_names=gt_names,
             pred_names=pred_names, pred_scores=pred_scores,
             title=f"{Path(root).name} {frame_id}: {len(points)} points, "
                   f"{len(gt_boxes)} labelled objects (green)"
                   + (f", {len(pred_boxes)} predictions (red)" if pred is not None else ""))
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    written = [out]

    if camera and paths.image.exists():
        image = plt.imread(paths.image)
        fig, ax = plt.subplots(figsize=(12.4, 3.9), dpi=110)
        draw_camera(ax, image, calib, gt, pred, title=f"{frame_id}: camera 2")
        fig.tight_layout()
        cam_out = out.with_name(out.stem + "_camera" + out.suffix)
        fig.savefig(cam_out)
        plt.close(fig)
        written.append(cam_out)
    return written
