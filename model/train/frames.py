"""A labelled frame as training sees it (NumPy only): the points, the boxes to learn and the
boxes to ignore.

Objects of the config's classes are learnt; their KITTI neighbours (Van for Car,
Person_sitting for Pedestrian) and labelled objects without a single LiDAR point are boxes to
ignore: predictions on them are neither rewarded nor punished.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from yolo3d.model import geometry, kitti
from yolo3d.model.config import Config

NEIGHBOURS = {"Van": "Car", "Person_sitting": "Pedestrian"}


@dataclass
class Frame:
    """One frame ready for training: points (N, 4) float32; boxes (M, 7) LiDAR boxes of the
    config's classes with classes (M,) int; ignore (I, 7) boxes to ignore; the frame's calib
    and its label file as read (DontCare included), for evaluation."""

    frame_id: str
    points: np.ndarray
    boxes: np.ndarray
    classes: np.ndarray
    ignore: np.ndarray
    calib: kitti.Calib
    labels: kitti.Labels


def load_frame(root: Path, frame_id: str, config: Config) -> Frame:
    """Read a KITTI-layout frame and sort its labels into boxes to learn and boxes to ignore.
    With config.train.crop_to_fov the points are cut to camera 2's view, where labels exist."""
    paths = kitti.FramePaths(Path(root), frame_id)
    points = kitti.read_velodyne(paths.velodyne)
    calib = kitti.read_calib(paths.calib)
    all_labels = kitti.read_labels(paths.label) if paths.label.exists() else kitti.Labels()
    if config.train.crop_to_fov:
        points = points[geometry.in_camera_fov(points, calib, paths.image_size())]
    labels = all_labels[all_labels.type != "DontCare"]
    boxes = geometry.camera_to_lidar_boxes(labels.location, labels.dimensions, labels.rotation_y,
                                           calib)
    names = [str(t) for t in labels.type]
    learn = np.array([n in config.classes for n in names], dtype=bool)
    neighbour = np.array([NEIGHBOURS.get(n) in config.classes for n in names], dtype=bool)
    if len(boxes):
        has_points = geometry.points_in_boxes(points, boxes).any(axis=0)
    else:
        has_points = np.zeros(0, dtype=bool)
    keep = learn & has_points
    ignore = neighbour | (learn & ~has_points)
    classes = np.array([config.classes.index(n) for n, k in zip(names, keep) if k], dtype=np.int64)
    return Frame(frame_id, points, boxes[keep], classes, boxes[ignore], calib, all_labels)
