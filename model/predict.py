"""Prediction with the PyTorch model: points -> Detections, with the same decoding and
selection as the server's pipeline, so that what training validates is what is served.

    yolo3d predict --checkpoint C --data DIR --split val --out DIR
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from yolo3d.model.checkpoint import model_from_checkpoint
from yolo3d.model.coding import decode_candidates, make_anchors
from yolo3d.model.config import Config
from yolo3d.model.ground import level_points, restore_boxes
from yolo3d.model.networks import with_batch_index
from yolo3d.model.nms import Detections, select_detections
from yolo3d.model.results import Detector, predict_split
from yolo3d.model.voxelize import voxelize


def resolve_device(name: str | None, local_rank: int = 0) -> torch.device:
    """--device as given, or cuda:local_rank when CUDA is available, else cpu. A device this
    machine lacks is a ValueError that says so (the command line prints it as one line)."""
    if name is None:
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device {name!r}: not a device (cpu, cuda or cuda:N)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {name}: CUDA is not available here (torch "
                             f"{torch.__version__})")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"--device {name}: this machine has {torch.cuda.device_count()} "
                             "CUDA device(s)")
    elif device.type != "cpu":
        raise ValueError(f"--device {name}: only cpu and cuda are supported")
    return device


@torch.no_grad()
def predict_points(model: nn.Module, points: np.ndarray, anchors: np.ndarray, config: Config,
                   device: torch.device, score_threshold: float) -> Detections:
    """points (N, 4) float32 -> Detections, with the PyTorch model (in eval mode)."""
    points, plane = level_points(points, config)
    vox = voxelize(points, config)
    coords = with_batch_index(vox.coords, 0)
    head = model(torch.from_numpy(vox.point_features).to(device),
                 torch.from_numpy(vox.num_points.astype(np.int64)).to(device),
                 torch.from_numpy(coords).to(device), 1)
    # the same decoding and selection as the server's pipeline
    boxes, objectness, probs = decode_candidates(head[0].float().cpu().numpy(), anchors, config,
                                                 score_threshold)
    det = select_detections(boxes, objectness, probs, score_threshold, config.nms_iou)
    det.boxes = restore_boxes(det.boxes, plane, config)
    return det


def predict_frames(model: nn.Module, root: Path, frame_ids: list[str], config: Config,
                   device: torch.device, score_threshold: float, progress: bool = False):
    """Run the model over frames -> (ground-truth Labels list, result Labels list). The points
    are cropped to the camera's view as in training (config.train.crop_to_fov)."""
    model.eval()
    anchors = make_anchors(config)
    return predict_split(
        lambda points: predict_points(model, points, anchors, config, device, score_threshold),
        Path(root), frame_ids, config, crop_to_fov=config.train.crop_to_fov, progress=progress)


def checkpoint_detector(checkpoint: Path, device: str | None = None,
                        score_threshold: float | None = None) -> tuple[Detector, Config]:
    """A checkpoint -> (points (N, 4) float32 -> Detections, the checkpoint's config). The
    threshold defaults to the config's eval_score_threshold, as validation uses."""
    dev = resolve_device(device)
    model, config, _ = model_from_checkpoint(Path(checkpoint), dev)
    model.eval()
    anchors = make_anchors(config)
    thr = config.eval_score_threshold if score_threshold is None else score_threshold
    return (lambda points: predict_points(model, points, anchors, config, dev, thr)), config
