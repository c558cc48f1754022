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
# What a frame's own files can be wrong with: missing or unreadable (OSError), truncated or
# malformed (kitti.KittiFormatError, a ValueError). `yolo3d predict` reports such a frame and
# goes on with the others; an error past the reading (the detector's) stops the run.
FRAME_ERRORS = (OSError, ValueError)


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


def read_frame(root: Path, frame_id: str) -> tuple[np.ndarray, kitti.Calib, tuple[int, int]]:
    """One frame of a KITTI-layout root -> (points (N, 4) float32 LiDAR frame, its calib,
    image 2's (width, height)). Raises FRAME_ERRORS for a missing or malformed file."""
    paths = kitti.FramePaths(Path(root), frame_id)
    return kitti.read_velodyne(paths.velodyne), kitti.read_calib(paths.calib), paths.image_size()


def frame_results(detect: Detector, points: np.ndarray, calib: kitti.Calib,
                  image_size: tuple[int, int], config: Config,
                  crop_to_fov: bool = False) -> kitti.Labels:
    """Run `detect` on one frame's points (N, 4) -> its result Labels (camera frame, 2D boxes
    in an image of image_size: width, height). crop_to_fov feeds only camera 2's view."""
    if crop_to_fov:
        points = points[geometry.in_camera_fov(points, calib, image_size)]
    return detections_to_labels(detect(points), config, calib, image_size)


def predict_split(detect: Detector, root: Path, frame_ids: list[str], config: Config,
                  crop_to_fov: bool = False, progress: bool = False
                  ) -> tuple[list[kitti.Labels], list[kitti.Labels]]:
    """Run `detect` over frames of a KITTI-layout root -> (ground truth, results), one Labels
    per frame. crop_to_fov feeds only the points in camera 2's view (as training sees them)."""
    from tqdm import tqdm

    gts, dts = [], []
    for fid in tqdm(frame_ids, desc="predict", disable=not progress, leave=False, unit="frame"):
        dts.append(frame_results(detect, *read_frame(root, fid), config, crop_to_fov))
        label = kitti.FramePaths(Path(root), fid).label
        gts.append(kitti.read_labels(label) if label.exists() else kitti.Labels())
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
    into `out`; returns the number of frames. A frame whose own files cannot be read
    (read_frame: FRAME_ERRORS) gets no result file and the others are still written;
    FramesFailed then names each such frame."""
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    failures = {}
    for fid in tqdm(frame_ids, desc="predict", disable=not progress, leave=False, unit="frame"):
        try:
            frame = read_frame(root, fid)
        except FRAME_ERRORS as e:
            failures[fid] = str(e)
            continue
        kitti.write_labels(out / f"{fid}.txt", frame_results(detect, *frame, config, crop_to_fov))
    if failures:
        raise FramesFailed(failures, len(frame_ids), out)
    return len(frame_ids)


class FramesFailed(ValueError):
    """Some frames of a run could not be read; the others' result files were written.
    `failures`: frame id -> the reason, in the order the frames were listed."""

    def __init__(self, failures: dict[str, str], total: int, out: Path):
        """failures: frame id -> reason; total: the frames of the run; out: the results' folder."""
        self.failures = dict(failures)
        reasons = "; ".join(f"{fid}: {why}" for fid, why in self.failures.items())
        super().__init__(f"{len(failures)} of {total} frames failed ({', '.join(failures)}); "
                         f"the other {total - len(failures)} result files are in {out}. "
                         f"{reasons}")
