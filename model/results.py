"""Detections -> KITTI result files: the one path from a detector's boxes to what `yolo3d eval`
reads, shared by training-time validation (PyTorch), `yolo3d predict` (a checkpoint or a
bundle), the server's camera-frame answer and the benchmarks (onnxruntime). NumPy only: the
detector is passed in as a function."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from yolo3d.model import geometry, kitti
from yolo3d.model.config import Config
from yolo3d.model.nms import Detections

# points (N, 4) float32 -> Detections
Detector = Callable[[np.ndarray], Detections]


def detections_to_labels(det: Detections, config: Config, calib: kitti.Calib,
                         image_size: tuple[int, int]) -> kitti.Labels:
    """LiDAR-frame detections -> KITTI result Labels (camera frame, 2D box, alpha, score)."""
    names = np.array([config.classes[c] for c in det.classes], dtype=object)
    return geometry.lidar_boxes_to_labels(det.boxes, names, det.scores, calib, image_size)


def split_frame_ids(root: Path, split: str | Path) -> list[str]:
    """A split given as an ImageSets name ('val') or as the path of a list file."""
    path = Path(split)
    if not path.is_file():
        path = Path(root) / "ImageSets" / f"{split}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"split {split!r}: neither a file nor {path}")
    return kitti.read_image_set(path)


def predict_split(detect: Detector, root: Path, frame_ids: list[str], config: Config,
                  crop_to_fov: bool = False, progress: bool = False
                  ) -> tuple[list[kitti.Labels], list[kitti.Labels]]:
    """Run `detect` over frames of a KITTI-layout root -> (ground truth, results), one Labels
    per frame. crop_to_fov feeds only the points in camera 2's view (as training sees them)."""
    from tqdm import tqdm

    gts, dts = [], []
    for fid in tqdm(frame_ids, desc="predict", disable=not progress, leave=False, unit="frame"):
        paths = kitti.FramePaths(Path(root), fid)
        points = kitti.read_velodyne(paths.velodyne)
        calib = kitti.read_calib(paths.calib)
        size = paths.image_size()
        if crop_to_fov:
            points = points[geometry.in_camera_fov(points, calib, size)]
        dts.append(detections_to_labels(detect(points), config, calib, size))
        gts.append(kitti.read_labels(paths.label) if paths.label.exists() else kitti.Labels())
    return gts, dts


def write_results(out: Path, frame_ids: list[str], results: list[kitti.Labels]) -> None:
    """One KITTI result file per frame (an empty file for a frame without detections)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for fid, labels in zip(frame_ids, results):
        kitti.write_labels(out / f"{fid}.txt", labels)


def predict_to_dir(detect: Detector, root: Path, frame_ids: list[str], out: Path, config: Config,
                   crop_to_fov: bool = False, progress: bool = True) -> int:
    """Run `detect` over frames of a KITTI-layout root and write one result file per frame
    into `out`; returns the number of frames."""
    _, results = predict_split(detect, root, frame_ids, config, crop_to_fov, progress)
    write_results(out, frame_ids, results)
    return len(frame_ids)
