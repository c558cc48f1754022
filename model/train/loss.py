"""The 3D YOLO loss (docs/design.md §4: thesis section 4.2 plus the yaw term), in PyTorch.

Per responsible predictor (obj) and per other predictor (noobj, minus the ignored ones):

    coord = lambda_coord * sum_obj (t_x - t^_x)^2 + (t_y - t^_y)^2 + (t_z - t^_z)^2
    size  = lambda_coord * sum_obj (t_w - t^_w)^2 + (t_l - t^_l)^2 + (t_h - t^_h)^2
    yaw   = lambda_coord * sum_obj (t_yaw - t^_yaw)^2    target wrapped to [-pi/2, pi/2)
    obj   =                sum_obj (C - 1)^2             C = sigmoid(c)
    noobj = lambda_noobj * sum_noobj C^2
    cls   =                sum_obj sum_k (p_k - [k = class])^2    p = softmax over K
    hard  = lambda_hard  * sum_frames sum_topk(noobj) C^2      (only with hard_negatives = k:
                           the k no-object predictors of highest C in each frame, again)

Every term is summed over the batch and divided by the batch size, and returned by name so that
the training log shows each one.
"""
from __future__ import annotations

import torch

from yolo3d.model.coding import BOX_CODE
from yolo3d.model.config import Config


# The terms `yolo_loss` can return, in the order the logs write them ("dir" only with
# direction bins, "hard" only with hard negatives).
LOSS_TERMS = ("coord", "size", "yaw", "obj", "noobj", "cls", "dir", "hard", "total")


def loss_terms(config: Config) -> tuple[str, ...]:
    """The terms `yolo_loss` returns for this config."""
    return tuple(k for k in LOSS_TERMS
                 if (k != "dir" or config.direction_bins) and (k != "hard" or config.hard_negatives))


def hardest_negatives(conf: torch.Tensor, noobj: torch.Tensor, k: int) -> torch.Tensor:
    """conf (B, H, W, A) confidences, noobj (B, H, W, A) bool -> (B, k) the k highest
    confidences among each frame's no-object predictors (0 where a frame has fewer)."""
    flat = torch.where(noobj, conf, torch.zeros_like(conf)).flatten(1)
    return flat.topk(min(k, flat.shape[1]), dim=1).values


def split_head(head: torch.Tensor, config: Config) -> torch.Tensor:
    """head (B, A*(8+K+D), H, W) -> (B, H, W, A, 8+K+D): per anchor t_x..t_yaw, c, p_1..p_K,
    d_1..d_D."""
    b, _, h, w = head.shape
    a = config.num_anchors_per_cell
    return head.view(b, a, config.anchor_channels, h, w).permute(0, 3, 4, 1, 2)


def yolo_loss(head: torch.Tensor, obj: torch.Tensor, box: torch.Tensor, cls: torch.Tensor,
              ignore: torch.Tensor, config: Config,
              direction: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """head (B, A*(8+K+D), H, W); obj (B, H, W, A) bool; box (B, H, W, A, 7) float targets;
    cls (B, H, W, A) int64 (-1 where no object); ignore (B, H, W, A) bool: predictors left out
    of the no-object term; direction (B, H, W, A) int64 bins (-1 where no object), needed
    with direction bins. Returns `loss_terms(config)` by name."""
    pred = split_head(head, config).float()
    batch = head.shape[0]
    o = pred[obj]  # (P, 8+K+D) responsible predictors
    t = box[obj].to(o.dtype)
    conf = torch.sigmoid(pred[..., BOX_CODE])
    noobj = ~obj & ~ignore
    k = len(config.classes)
    onehot = torch.nn.functional.one_hot(cls[obj].clamp(min=0), k).to(o.dtype)
    terms = {
        "coord": config.lambda_coord * ((o[:, 0:3] - t[:, 0:3]) ** 2).sum(),
        "size": config.lambda_coord * ((o[:, 3:6] - t[:, 3:6]) ** 2).sum(),
        "yaw": config.lambda_coord * ((o[:, 6] - t[:, 6]) ** 2).sum(),
        "obj": ((conf[obj] - 1.0) ** 2).sum(),
        "noobj": config.lambda_noobj * (conf[noobj] ** 2).sum(),
        "cls": ((torch.softmax(o[:, BOX_CODE + 1:BOX_CODE + 1 + k], dim=-1) - onehot) ** 2).sum(),
    }
    if config.direction_bins:
        # As the class term, squared error on the softmax: the bins are a two-way class.
        bins = torch.nn.functional.one_hot(direction[obj].clamp(min=0),
                                           config.direction_bins).to(o.dtype)
        d = torch.softmax(o[:, BOX_CODE + 1 + k:], dim=-1)
        terms["dir"] = config.lambda_direction * ((d - bins) ** 2).sum()
    if config.hard_negatives:
        terms["hard"] = config.lambda_hard * (
            hardest_negatives(conf, noobj, config.hard_negatives) ** 2).sum()
    terms = {name: value / batch for name, value in terms.items()}
    terms["total"] = sum(terms.values())
    return terms
