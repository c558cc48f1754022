"""The 3D YOLO loss (docs/design.md §4: thesis section 4.2 plus the yaw term), in PyTorch.

Per responsible predictor (obj) and per other predictor (noobj, minus the ignored ones):

    coord = lambda_coord * sum_obj (t_x - t^_x)^2 + (t_y - t^_y)^2 + (t_z - t^_z)^2
    size  = lambda_coord * sum_obj (t_w - t^_w)^2 + (t_l - t^_l)^2 + (t_h - t^_h)^2
    yaw   = lambda_coord * sum_obj (t_yaw - t^_yaw)^2    target wrapped to [-pi/2, pi/2)
    obj   =                sum_obj (C - 1)^2             C = sigmoid(c)
    noobj = lambda_noobj * sum_noobj C^2
    cls   =                sum_obj sum_k (p_k - [k = class])^2    p = softmax over K

Every term is summed over the batch and divided by the batch size, and returned by name so that
the training log shows each one.
"""
from __future__ import annotations

import torch

from yolo3d.model.coding import BOX_CODE
from yolo3d.model.config import Config


# The terms `yolo_loss` returns, in the order the logs write them.
LOSS_TERMS = ("coord", "size", "yaw", "obj", "noobj", "cls", "total")

def split_head(head: torch.Tensor, config: Config) -> torch.Tensor:
    """head (B, A*(8+K), H, W) -> (B, H, W, A, 8+K): per anchor t_x..t_yaw, c, p_1..p_K."""
    b, _, h, w = head.shape
    a = config.num_anchors_per_cell
    return head.view(b, a, 8 + len(config.classes), h, w).permute(0, 3, 4, 1, 2)


def yolo_loss(head: torch.Tensor, obj: torch.Tensor, box: torch.Tensor, cls: torch.Tensor,
              ignore: torch.Tensor, config: Config) -> dict[str, torch.Tensor]:
    """head (B, A*(8+K), H, W); obj (B, H, W, A) bool; box (B, H, W, A, 7) float targets;
    cls (B, H, W, A) int64 (-1 where no object); ignore (B, H, W, A) bool: predictors left out
    of the no-object term. Returns {"coord", "size", "yaw", "obj", "noobj", "cls", "total"}."""
    pred = split_head(head, config).float()
    batch = head.shape[0]
    o = pred[obj]  # (P, 8+K) responsible predictors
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
        "cls": ((torch.softmax(o[:, BOX_CODE + 1:], dim=-1) - onehot) ** 2).sum(),
    }
    terms = {name: value / batch for name, value in terms.items()}
    terms["total"] = sum(terms.values())
    return terms
