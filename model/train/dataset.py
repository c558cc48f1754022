"""Training data: KITTI-layout frames -> voxels and targets, as a PyTorch Dataset.

    velodyne + label_2 + calib  --load_frame-->  points (N, 4), boxes (M, 7), classes (M,)
      --paste (ground-truth sampling, when a database is given)--> --augment-->
      --voxelize--> point_features (V, T, 7), num_points (V,), coords (V, 3)
      --assign_targets-->  obj / box / cls on the output grid
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from yolo3d.model.coding import make_anchors
from yolo3d.model.config import Config
from yolo3d.model.ground import level_boxes, level_points
from yolo3d.model.networks import with_batch_index
from yolo3d.model.train.augment import augment
from yolo3d.model.train.frames import load_frame
from yolo3d.model.train.gt_database import Database, paste
from yolo3d.model.train.targets import assign_targets
from yolo3d.model.voxelize import voxelize

class KittiDataset(torch.utils.data.Dataset):
    """Frames of a KITTI-layout root for training or validation.

    Each item is a dict of NumPy arrays (see `collate`). Augmentation draws from an RNG seeded
    by (config.seed, epoch, index), so an epoch is the same whatever the workers, and a resumed
    run sees exactly the data it would have seen."""

    def __init__(self, root: Path, frame_ids: list[str], config: Config, train: bool,
                 source: int = 0, *, database: Database | None = None):
        self.root = Path(root)
        self.frame_ids = list(frame_ids)
        self.config = config
        self.train = train
        # Which of a run's data roots this is: it keys the augmentation draws, so that frame i
        # of two roots is not augmented alike (root 0 keeps the draws of a one-root run).
        self.source = source
        # Objects to paste into training frames (ground-truth sampling), or None: no pasting.
        self.database = database
        self.epoch = 0
        self.anchors = make_anchors(config)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, index: int) -> dict:
        frame = load_frame(self.root, self.frame_ids[index], self.config)
        points, gt, classes = frame.points, frame.boxes, frame.classes
        boxes = np.concatenate([gt, frame.ignore])
        if self.train:
            key = [self.config.seed, self.epoch, index] + ([self.source] if self.source else [])
            rng = np.random.default_rng(key)
            if self.database is not None:
                # From a child stream: spawning takes nothing from rng's, so with nothing
                # pasted the augmentation draws exactly what it draws without a database.
                points, gt, classes = paste(points, gt, classes, frame.ignore, self.database,
                                            rng.spawn(1)[0], self.config)
                boxes = np.concatenate([gt, frame.ignore])
            points, boxes = augment(points, boxes, rng, self.config.train)
        points, plane = level_points(points, self.config)  # as served (config.level_ground)
        boxes = level_boxes(boxes, plane, self.config)
        gt, ignore = boxes[: len(gt)], boxes[len(gt):]
        vox = voxelize(points, self.config)
        t = assign_targets(gt, classes, self.anchors, self.config)
        return {
            "frame_id": frame.frame_id,
            "voxels": vox.point_features,
            "num_points": vox.num_points,
            "coords": vox.coords,
            "obj": t.obj,
            "box": t.box,
            "cls": t.cls,
            "direction": t.direction,
            "gt_boxes": gt,
            "gt_classes": classes,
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
        "direction": torch.from_numpy(np.stack([it["direction"] for it in items])),
        "gt_boxes": [it["gt_boxes"] for it in items],
        "gt_classes": [it["gt_classes"] for it in items],
        "ignore_boxes": [it["ignore_boxes"] for it in items],
        "batch_size": len(items),
    }
