"""The loss terms (docs/design.md §4) and the head layout shared with decoding."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from yolo3d.model import coding
from yolo3d.model.config import get_config
from yolo3d.model.train.loss import split_head, yolo_loss
from yolo3d.model.train.targets import assign_targets

CFG = get_config("fast")
ANCHORS = coding.make_anchors(CFG)
H, W = CFG.output_grid
A, K = CFG.num_anchors_per_cell, len(CFG.classes)


def _scene():
    boxes = np.array([[20.3, 5.1, -0.9, 4.2, 1.7, 1.5, 0.1], [35.0, -8.0, -0.7, 0.8, 0.6, 1.7, 1.5]])
    t = assign_targets(boxes, np.array([0, 1]), ANCHORS, CFG)
    return boxes, t


def _perfect_head(t, batch=2):
    """A head (B, A*(8+K), H, W) that predicts exactly the targets."""
    head = torch.zeros(batch, A, 8 + K, H, W)
    for b in range(batch):
        per = head[b].permute(2, 3, 0, 1)  # (H, W, A, 8+K) view
        per[..., :7] = torch.from_numpy(t.box)
        per[..., 7] = torch.where(torch.from_numpy(t.obj), 30.0, -30.0)
        cls = torch.from_numpy(t.cls).clamp(min=0)
        per[..., 8:] = torch.nn.functional.one_hot(cls, K) * 30.0
    return head.reshape(batch, A * (8 + K), H, W)


def _batch(t, batch=2):
    obj = torch.from_numpy(np.stack([t.obj] * batch))
    box = torch.from_numpy(np.stack([t.box] * batch))
    cls = torch.from_numpy(np.stack([t.cls] * batch))
    return obj, box, cls, torch.zeros_like(obj)


def test_perfect_prediction_has_zero_loss():
    _, t = _scene()
    terms = yolo_loss(_perfect_head(t), *_batch(t), CFG)
    assert set(terms) == {"coord", "size", "yaw", "obj", "noobj", "cls", "total"}
    for name, value in terms.items():
        assert float(value) == pytest.approx(0.0, abs=1e-6), name


def test_terms_are_weighted_as_spec():
    _, t = _scene()
    head = _perfect_head(t)
    obj, box, cls, ignore = _batch(t)
    per = split_head(head, CFG)
    r, c, a = np.argwhere(t.obj)[0]
    per[0, r, c, a, 0] += 0.5     # t_x off by 0.5 in one frame of two
    per[1, r, c, a, 4] += 0.2     # t_l off by 0.2
    per[1, r, c, a, 6] += 0.3     # yaw off by 0.3
    per[0, 0, 0, 0, 7] = 0.0      # one empty predictor at C = 0.5
    per[0, r, c, a, 7] = 0.0      # one responsible predictor at C = 0.5
    terms = yolo_loss(head, obj, box, cls, ignore, CFG)
    assert float(terms["coord"]) == pytest.approx(5 * 0.25 / 2, rel=1e-4)
    assert float(terms["size"]) == pytest.approx(5 * 0.04 / 2, rel=1e-4)
    assert float(terms["yaw"]) == pytest.approx(5 * 0.09 / 2, rel=1e-4)
    assert float(terms["obj"]) == pytest.approx(0.25 / 2, rel=1e-4)
    assert float(terms["noobj"]) == pytest.approx(0.5 * 0.25 / 2, rel=1e-4)
    total = sum(float(v) for k, v in terms.items() if k != "total")
    assert float(terms["total"]) == pytest.approx(total)
    # An ignored predictor leaves the no-object term.
    ignore[0, 0, 0, 0] = True
    assert float(yolo_loss(head, obj, box, cls, ignore, CFG)["noobj"]) == pytest.approx(0, abs=1e-9)


def test_class_term_and_gradients():
    _, t = _scene()
    head = _perfect_head(t).requires_grad_(True)
    obj, box, cls, ignore = _batch(t)
    wrong = cls.clone()
    wrong[obj] = (wrong[obj] + 1) % K
    terms = yolo_loss(head, obj, box, wrong, ignore, CFG)
    assert float(terms["cls"].detach()) == pytest.approx(2 * 2 * 2 / 2, rel=1e-3)  # 2 objects, 2 frames
    terms["total"].backward()
    assert head.grad is not None and head.grad.abs().sum() > 0


def test_decode_head_reads_the_same_layout():
    boxes, t = _scene()
    head = _perfect_head(t, batch=1)[0].numpy()
    decoded, objectness, probs = coding.decode_head(head, ANCHORS, CFG)
    assert decoded.shape == (H, W, A, 7) and objectness.shape == (H, W, A) and probs.shape == (H, W, A, K)
    for r, c, a in np.argwhere(t.obj):
        i = t.gt_index[r, c, a]
        assert np.allclose(decoded[r, c, a, :6], boxes[i, :6], atol=1e-5)
        assert objectness[r, c, a] > 0.99 and probs[r, c, a].argmax() == t.cls[r, c, a]
    assert (objectness[~t.obj] < 1e-6).all()


def test_the_direction_term_with_direction_bins():
    """With two bins a head that says the right way costs nothing, the wrong way costs
    lambda_direction per object (softmax saturated), and the other terms do not move."""
    cfg = get_config("fast", direction_bins=2)
    anchors = coding.make_anchors(cfg)
    boxes = np.array([[20.3, 5.1, -0.9, 4.2, 1.7, 1.5, 0.1 + np.pi],
                      [35.0, -8.0, -0.7, 0.8, 0.6, 1.7, 1.5]])
    t = assign_targets(boxes, np.array([0, 1]), anchors, cfg)
    assert sorted(t.direction[t.obj].tolist()) == [0, 1]  # the car faces away from its anchor
    a, c = cfg.num_anchors_per_cell, cfg.anchor_channels
    head = torch.zeros(1, a, c, H, W)
    per = head[0].permute(2, 3, 0, 1)
    per[..., :7] = torch.from_numpy(t.box)
    per[..., 7] = torch.where(torch.from_numpy(t.obj), 30.0, -30.0)
    per[..., 8:11] = torch.nn.functional.one_hot(torch.from_numpy(t.cls).clamp(min=0), 3) * 30.0
    direction = torch.from_numpy(t.direction)
    per[..., 11:] = torch.nn.functional.one_hot(direction.clamp(min=0), 2) * 30.0
    batch = (torch.from_numpy(t.obj)[None], torch.from_numpy(t.box)[None],
             torch.from_numpy(t.cls)[None], torch.zeros(1, H, W, a, dtype=torch.bool))
    right = yolo_loss(head.reshape(1, a * c, H, W), *batch, cfg, direction[None])
    assert set(right) == {"coord", "size", "yaw", "obj", "noobj", "cls", "dir", "total"}
    assert float(right["total"]) == pytest.approx(0.0, abs=1e-6)
    per[..., 11:] = per[..., 11:].flip(-1)  # both objects the wrong way round
    wrong = yolo_loss(head.reshape(1, a * c, H, W), *batch, cfg, direction[None])
    assert float(wrong["dir"]) == pytest.approx(2 * 2 * cfg.lambda_direction, rel=1e-6)
    assert float(wrong["cls"]) == pytest.approx(0.0, abs=1e-6)
    assert "dir" not in yolo_loss(_perfect_head(t := assign_targets(boxes, np.array([0, 1]),
                                                                      ANCHORS, CFG)),
                                  *_batch(t), CFG)


def test_hard_negatives_count_the_most_confident_empty_predictors_again():
    _, t = _scene()
    head = _perfect_head(t)
    obj, box, cls, ignore = _batch(t)
    per = split_head(head, CFG)
    r, c, a = np.argwhere(t.obj)[0]
    empty = np.argwhere(~t.obj)
    logits = {0: [2.0, 0.0, -1.0], 1: [1.0]}  # frame -> the empty predictors raised
    for b, values in logits.items():
        for (er, ec, ea), v in zip(empty[:len(values)], values):
            per[b, er, ec, ea, 7] = v
    per[0, r, c, a, 7] = 5.0  # a responsible predictor, however confident, is no negative
    ignore[1, empty[0][0], empty[0][1], empty[0][2]] = True  # nor is an ignored one
    hard = CFG.replace(hard_negatives=2, lambda_hard=3.0)
    terms = yolo_loss(head, obj, box, cls, ignore, hard)
    sig = lambda x: 1 / (1 + np.exp(-x))  # noqa: E731
    # Frame 0's two most confident empty predictors; frame 1's is ignored, its next best
    # empty ones are at sigmoid(-30).
    want = 3.0 * (sig(2.0) ** 2 + sig(0.0) ** 2 + 2 * sig(-30.0) ** 2) / 2
    assert float(terms["hard"]) == pytest.approx(want, rel=1e-5)
    plain = yolo_loss(head, obj, box, cls, ignore, CFG)
    assert "hard" not in plain and float(terms["noobj"]) == pytest.approx(float(plain["noobj"]))
    assert float(terms["total"]) == pytest.approx(float(plain["total"]) + want, rel=1e-5)
    with pytest.raises(ValueError, match="hard_negatives and lambda_hard"):
        CFG.replace(hard_negatives=-1)
