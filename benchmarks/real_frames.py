"""Synthetic to real: a bundle on the three real KITTI frames, through the served pipeline.

    .venv/bin/python benchmarks/real_frames.py [--model BUNDLE] [--pictures docs/img]

Prints three markdown tables: every labelled object with its best detection, the false
positives in the camera's view, and a probe that lifts or lowers the whole cloud (which shows
whether the model keys on the height the synthetic world put the ground at). With --pictures it
writes a BEV and a camera picture per frame (ground truth green, detections red).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from yolo3d.model import geometry, kitti, pictures  # noqa: E402
from yolo3d.model.iou import bev_iou_lidar, iou_2d  # noqa: E402
from yolo3d.model.nms import Detections  # noqa: E402
from yolo3d.model.results import detections_to_labels, write_results  # noqa: E402
from yolo3d.server.pipeline import Pipeline  # noqa: E402

ROOT = Path(__file__).resolve().parents[1] / "samples" / "kitti"
FRAMES = ("000000", "000001", "000002")
LOOSE_IOU = {"Car": 0.5, "Pedestrian": 0.25, "Cyclist": 0.25}  # KITTI's easier BEV thresholds
LOW_SCORE = 0.05  # what the evaluation traces its precision-recall curve down to
SHIFTS = (-0.4, -0.2, 0.0, 0.2, 0.4, 0.6)


def load(fid: str):
    """One real frame -> (points (N, 4), calib, image size, labelled objects, their LiDAR boxes
    (M, 7), DontCare 2D boxes (D, 4))."""
    paths = kitti.FramePaths(ROOT, fid)
    points = kitti.read_velodyne(paths.velodyne)
    calib = kitti.read_calib(paths.calib)
    labels = kitti.read_labels(paths.label)
    objects = labels[labels.type != "DontCare"]
    boxes = geometry.camera_to_lidar_boxes(objects.location, objects.dimensions,
                                           objects.rotation_y, calib)
    return points, calib, paths.image_size(), objects, boxes, labels[labels.type == "DontCare"].bbox


def above(det: Detections, threshold: float) -> Detections:
    """The detections scoring at least `threshold`. Equal to running the pipeline at that
    threshold: a box that suppresses another in the NMS always scores higher than it."""
    keep = det.scores >= threshold
    return Detections(det.boxes[keep], det.scores[keep], det.classes[keep])


def match(box: np.ndarray, cls: str, det, classes: tuple[str, ...]) -> tuple[int, float, bool]:
    """A labelled box (7,) against detections -> (index, BEV IoU, found). found: a detection of
    its class at the loose IoU (the best-scoring one is returned); else the most overlapping
    detection of any class (index -1 when none overlaps)."""
    if len(det) == 0:
        return -1, 0.0, False
    iou = bev_iou_lidar(box[None], det.boxes)[0]
    same = (iou >= LOOSE_IOU.get(cls, 1.1)) & (det.classes == (classes.index(cls) if cls in classes else -1))
    if same.any():
        j = int(np.flatnonzero(same)[np.argmax(det.scores[same])])
        return j, float(iou[j]), True
    j = int(np.argmax(iou))
    return (j if iou[j] > 0 else -1), float(iou[j]), False


def objects_table(pipe: Pipeline, frames, low: dict[str, Detections]) -> list[str]:
    cfg = pipe.config
    rows = ["| frame | object | distance | points | occluded | best detection (score >= 0.05) "
            "| BEV IoU | found |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for fid, (points, calib, size, objects, boxes, _) in frames.items():
        det = above(low[fid], LOW_SCORE)
        inside = geometry.points_in_boxes(points, boxes).sum(axis=0) if len(boxes) else []
        for k, (box, cls) in enumerate(zip(boxes, objects.type)):
            j, iou, found = match(box, cls, det, cfg.classes)
            name = cfg.classes[det.classes[j]] if j >= 0 else "-"
            in_range = (cfg.x_range[0] <= box[0] < cfg.x_range[1]
                        and cfg.y_range[0] <= box[1] < cfg.y_range[1])
            best = f"{name} {det.scores[j]:.2f}" if name != "-" else "none overlapping"
            rows.append(f"| {fid} | {cls} | {np.hypot(box[0], box[1]):.1f} m"
                        f"{'' if in_range else ' (out of range)'} | {inside[k]} | "
                        f"{objects.occluded[k]} | {best} | {iou:.2f} | {'yes' if found else 'no'} |")
    return rows


def false_positives_table(pipe: Pipeline, frames, low: dict[str, Detections],
                          thresholds=(0.5, 0.3)) -> list[str]:
    """Detections in the camera's view that overlap no labelled object; those inside a
    DontCare region are counted apart (KITTI's evaluation ignores them)."""
    cfg = pipe.config
    rows = ["| frame | score >= | detections in view | on a labelled object | in DontCare "
            "| false positives (class: count) |", "| --- | --- | --- | --- | --- | --- |"]
    for fid, (points, calib, size, objects, boxes, dontcare) in frames.items():
        for thr in thresholds:
            det = above(low[fid], thr)
            labels = detections_to_labels(det, cfg, calib, size)
            seen = (labels.location[:, 2] > 0) & (labels.bbox[:, 2] > labels.bbox[:, 0])
            hit = (bev_iou_lidar(det.boxes, boxes).max(axis=1) > 0.1 if len(boxes) and len(det)
                   else np.zeros(len(det), bool))
            in_dc = (iou_2d(labels.bbox, dontcare).max(axis=1) > 0.3 if len(dontcare) and len(det)
                     else np.zeros(len(det), bool))
            fp = seen & ~hit & ~in_dc
            names = [cfg.classes[c] for c in det.classes[fp]]
            counts = ", ".join(f"{c} {names.count(c)}" for c in dict.fromkeys(names)) or "-"
            rows.append(f"| {fid} | {thr} | {seen.sum()} | {(seen & hit).sum()} | "
                        f"{(seen & ~hit & in_dc).sum()} | {counts} |")
    return rows


def height_probe_table(pipe: Pipeline, frames, low: dict[str, Detections]) -> list[str]:
    """The best same-class score on each labelled object as the whole cloud moves up or down."""
    cfg = pipe.config
    rows = ["| frame | object | z of its bottom | " + " | ".join(f"dz {s:+.1f} m" for s in SHIFTS)
            + " |", "| --- | --- | --- | " + " | ".join("---" for _ in SHIFTS) + " |"]
    for fid, (points, calib, size, objects, boxes, _) in frames.items():
        scores = np.zeros((len(boxes), len(SHIFTS)))
        for i, dz in enumerate(SHIFTS):
            if dz:
                moved = points.copy()
                moved[:, 2] += dz
                det = pipe.detect(moved, score_threshold=LOW_SCORE).detections
            else:
                det = above(low[fid], LOW_SCORE)
            for k, (box, cls) in enumerate(zip(boxes, objects.type)):
                j, _, found = match(box, cls, det, cfg.classes)  # BEV: the shift changes no IoU
                scores[k, i] = det.scores[j] if found else 0.0
        for k, (box, cls) in enumerate(zip(boxes, objects.type)):
            if cls in cfg.classes:
                rows.append(f"| {fid} | {cls} at {np.hypot(box[0], box[1]):.0f} m | "
                            f"{box[2] - box[5] / 2:+.2f} m | "
                            + " | ".join(f"{s:.2f}" if s else "-" for s in scores[k]) + " |")
    return rows


def draw(pipe: Pipeline, frames, low: dict[str, Detections], out: Path, threshold: float,
         stem: str) -> None:
    cfg = pipe.config
    with tempfile.TemporaryDirectory() as tmp:
        results = []
        for fid, (points, calib, size, *_rest) in frames.items():
            det = above(low[fid], threshold)
            results.append(detections_to_labels(det, cfg, calib, size))
        write_results(Path(tmp), list(frames), results)
        for fid in frames:
            for path in pictures.render_frame(ROOT, fid, out / f"{stem}_{fid}.png",
                                              predictions=Path(tmp), config=cfg):
                print(f"wrote {path}", file=sys.stderr)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="bundle folder (default: the shipped one)")
    ap.add_argument("--pictures", type=Path, default=None, help="folder for the PNGs")
    ap.add_argument("--stem", default="real", help="file name prefix of the pictures")
    ap.add_argument("--threshold", type=float, default=0.3, help="score threshold of the pictures")
    ap.add_argument("--provider", default="cpu")
    args = ap.parse_args(argv)
    pipe = Pipeline(args.model, provider=args.provider)
    frames = {fid: load(fid) for fid in FRAMES}
    print(f"model {pipe.bundle.manifest.get('name')} ({pipe.runtime}); loose BEV IoU: "
          + ", ".join(f"{c} {v}" for c, v in LOOSE_IOU.items()) + "\n")
    # One run per frame at the lowest score serves every table and picture (above() cuts it).
    low = {fid: pipe.detect(f[0], score_threshold=min(LOW_SCORE, args.threshold)).detections
           for fid, f in frames.items()}
    for table in (objects_table, false_positives_table, height_probe_table):
        print("\n".join(table(pipe, frames, low)) + "\n")
    if args.pictures:
        draw(pipe, frames, low, args.pictures, args.threshold, args.stem)


if __name__ == "__main__":
    main()
