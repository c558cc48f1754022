"""Training data: KITTI-layout frames -> voxels and targets, as a PyTorch Dataset.

    velodyne + label_2 + calib  --load_frame-->  points (N, 4), boxes (M, 7), classes (M,)
      --augment--> --voxelize--> voxels (V, T, 7), num_points (V,), coords (V, 3)
      --assign_targets-->  obj / box / cls on the output grid

Objects of the config's classes are learnt; their KITTI neighbours (Van for Car,
Person_sitting for Pedestrian) and labelled objects without a single LiDAR point are boxes to
ignore: predictions on them are neither rewarded nor punished.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from yolo3d.model import geometry, kitti
from yolo3d.model.coding import make_anchors
from yolo3d.model.config import Config
from yolo3d.model.networks import with_batch_index
from yolo3d.model.train.augment import augment
from yolo3d.model.train.targets import assign_targets
from yolo3d.model.voxelize import voxelize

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


class KittiDataset(torch.utils.data.Dataset):
    """Frames of a KITTI-layout root for training or validation.

    Each item is a dict of NumPy arrays (see `collate`). Augmentation draws from an RNG seeded
    by (config.seed, epoch, index), so an epoch is the same whatever the workers, and a resumed
    run sees exactly the data it would have seen."""

    def __init__(self, root: Path, frame_ids: list[str], config: Config, train: bool):
        self.root = Path(root)
        self.frame_ids = list(frame_ids)
        self.config = config
        self.train = train
        self.epoch = 0
        self.anchors = make_anchors(config)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, index: int) -> dict:
        frame = load_frame(self.root, self.frame_ids[index], self.config)
        points, boxes = frame.points, np.concatenate([frame.boxes, frame.ignore])
        if self.train:
            rng = np.random.default_rng([self.config.seed, self.epoch, index])
            points, boxes = augment(points, boxes, rng, self.config.train)
        gt, ignore = boxes[: len(frame.boxes)], boxes[len(frame.boxes):]
        vox = voxelize(points, self.config)
        t = assign_targets(gt, frame.classes, self.anchors, self.config)
        return {
            "frame_id": frame.frame_id,
            "voxels": vox.point_features,
            "num_points": vox.num_points,
            "coords": vox.coords,
            "obj": t.obj,
            "box": t.box,
            "cls": t.cls,
            "gt_boxes": gt,
            "gt_classes": frame.classes,
            "ignore_boxes": ignore,
        }


def collate(items: list[dict]) -> dict:
    """A batch: voxels of all frames concatenated with coords (V, 4) = batch index, z, y, x;
    targets stacked (B, H, W, A, ...); boxes kept as per-frame lists."""
    coords = [with_batch_index(it["coords"], b) for b, it in enumerate(items)]
    return {
        "frame_id": [it["frame_id"] for it in items],
        "voxels": torch.from_numpy(np.concatenate([it["voxels"] for it in items])),
        "num_points": torch.from_numpy(np.concatenate([it["num_points"] for it in items]).astype(np.int64)),
        "coords": torch.from_numpy(np.concatenate(coords)),
        "obj": torch.from_numpy(np.stack([it["obj"] for it in items])),
        "box": torch.from_numpy(np.stack([it["box"] for it in items])),
        "cls": torch.from_numpy(np.stack([it["cls"] for it in items])),
        "gt_boxes": [it["gt_boxes"] for it in items],
        "gt_classes": [it["gt_classes"] for it in items],
        "ignore_boxes": [it["ignore_boxes"] for it in items],
        "batch_size": len(items),
    }
