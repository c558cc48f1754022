"""Checkpoints: what a training run saves every epoch, and loading one safely.

A checkpoint is a dict of tensors and plain Python values (format, config, model and optimiser
state, gradient-scaler state, epoch, step, best score, the metrics history, the data root, the
torch version), so it loads with `torch.load(..., weights_only=True)`: a checkpoint file cannot
run code. Training writes them (yolo3d.model.train.loop); export and prediction only read them, and
import this module rather than the training loop.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from yolo3d.model.config import Config
from yolo3d.model.networks import Yolo3D

CHECKPOINT_FORMAT = "yolo3d-checkpoint-1"


def save_checkpoint(path: Path, model: nn.Module, optimizer, scaler, config: Config, epoch: int,
                    step: int, best: float, history: list[dict], data: str) -> None:
    """Write the run's state after `epoch` (of `step` optimiser steps) to `path`, atomically."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "config": config.to_dict(),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scaler": scaler.state_dict(),
        "epoch": epoch,
        "step": step,
        "best": best,
        "history": history,
        "data": data,
        "torch": str(torch.__version__),
    }
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # a crash mid-write never leaves a torn checkpoint


def load_checkpoint(path: Path, device: str | torch.device = "cpu") -> dict:
    """A checkpoint, loaded with weights_only=True; a clear error when it is not one of ours."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} not found")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # torch raises several types for a corrupt or foreign file
        raise ValueError(f"{path} is not a readable yolo3d checkpoint: {e}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a yolo3d checkpoint (format {CHECKPOINT_FORMAT})")
    return state


def model_from_checkpoint(path: Path, device: str | torch.device = "cpu"
                          ) -> tuple[Yolo3D, Config, dict]:
    """A checkpoint -> (the network in eval mode on `device`, its config, the whole state)."""
    state = load_checkpoint(path, device)
    config = Config.from_dict(state["config"])
    model = Yolo3D(config).to(device)
    model.load_state_dict(state["model"])
    return model.eval(), config, state
