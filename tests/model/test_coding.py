"""Anchors and box coding (docs/design.md §3)."""
from __future__ import annotations

import numpy as np
import pytest

from yolo3d.model import coding
from yolo3d.model.config import get_config
from yolo3d.model.geometry import wrap_angle


@pytest.mark.parametrize("preset,grid", [("paper", (100, 88)), ("fast", (50, 44))])
def test_anchor_grid(preset, grid):
    cfg = get_config(preset)
    a = coding.make_anchors(cfg)
    assert a.shape == (*grid, 6, 7)
    cell = 0.8 if preset == "paper" else 1.6
    assert a[0, 0, 0, 0] == pytest.approx(cell / 2) and a[0, 0, 0, 1] == pytest.approx(-40 + cell / 2)
    assert a[0, 1, 0, 0] == pytest.approx(1.5 * cell) and a[1, 0, 0, 1] == pytest.approx(-40 + 1.5 * cell)
    assert a[-1, -1, 0, 0] == pytest.approx(70.4 - cell / 2)
    # Per cell: Car 0 / 90 deg, Pedestrian 0 / 90, Cyclist 0 / 90; shapes of docs/design.md §3.
    assert np.allclose(a[3, 5, :, 3:], [[4.0, 1.6, 1.6, 0], [4.0, 1.6, 1.6, np.pi / 2],
                                        [0.7, 0.5, 1.7, 0], [0.7, 0.5, 1.7, np.pi / 2],
                                        [2.0, 0.7, 1.6, 0], [2.0, 0.7, 1.6, np.pi / 2]])
    assert np.allclose(a[3, 5, :, 2], [-1.0, -1.0, -0.6, -0.6, -0.6, -0.6])
    assert coding.anchor_classes(cfg).tolist() == [0, 0, 1, 1, 2, 2]
    assert cfg.head_channels == 6 * (8 + 3)


def test_encode_by_hand():
    anchor = np.array([10.0, 2.0, -1.0, 4.0, 1.6, 1.6, 0.0])
    box = np.array([10.0 + np.hypot(4.0, 1.6), 2.0, -1.0 + 0.8, 4.0 * np.e, 1.6, 3.2, 0.3])
    t = coding.encode(box, anchor)
    assert np.allclose(t, [1.0, 0.0, 0.5, 0.0, 1.0, np.log(2.0), 0.3])


def test_round_trip_exact():
    rng = np.random.default_rng(0)
    cfg = get_config("fast")
    anchors = coding.make_anchors(cfg).reshape(-1, 7)
    idx = rng.integers(0, len(anchors), 500)
    a = anchors[idx]
    boxes = a.copy()
    boxes[:, :3] += rng.normal(0, 1.0, (500, 3))
    boxes[:, 3:6] *= rng.uniform(0.5, 2.0, (500, 3))
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, 500)
    back = coding.decode(coding.encode(boxes, a), a)
    assert np.allclose(back[:, :6], boxes[:, :6], rtol=1e-12, atol=1e-12)
    # The yaw is coded modulo pi (a box turned by pi is the same box).
    assert np.allclose(wrap_angle(back[:, 6] - boxes[:, 6], np.pi, -np.pi / 2), 0, atol=1e-12)
    t = coding.encode(boxes, a)
    assert (t[:, 6] >= -np.pi / 2).all() and (t[:, 6] < np.pi / 2).all()


def test_yaw_wrapping():
    a = np.array([0.0, 0.0, 0.0, 4.0, 1.6, 1.6, np.pi / 2])
    for yaw, expect in [(np.pi / 2 + 0.1, 0.1), (-np.pi / 2 + 0.1, 0.1), (np.pi / 2 - 0.2, -0.2),
                        (0.0, -np.pi / 2), (np.pi, -np.pi / 2)]:
        b = a.copy()
        b[6] = yaw
        assert coding.encode(b, a)[6] == pytest.approx(expect)


@pytest.mark.parametrize("direction_bins", [0, 2])
def test_decode_candidates_equals_decode_head_above_the_threshold(direction_bins):
    # decode_candidates cuts on the objectness logits before it reads anything else out; the
    # predictors it keeps, their order and every bit of their values are decode_head's.
    cfg = get_config("fast", direction_bins=direction_bins)
    anchors = coding.make_anchors(cfg)
    rng = np.random.default_rng(3)
    for spread in (1.5, 12.0):
        head = rng.normal(0, spread, (cfg.head_channels, *cfg.output_grid)).astype(np.float32)
        # and a few that score exactly 1.0: objectness logits past where sigmoid rounds to 1
        per = head.reshape(cfg.num_anchors_per_cell, cfg.anchor_channels, *cfg.output_grid)
        per[2, 7, 5, :4] = 40.0
        per[2, 8:8 + len(cfg.classes), 5, :4] = np.array([60.0, 0.0, 0.0])[:, None]
        boxes, obj, probs = coding.decode_head(head, anchors, cfg)
        score = (obj * probs.max(axis=-1)).reshape(-1)
        for thr in (0.0, 0.3, 0.6, 0.999, 1.0, 1.1):
            b, o, p = coding.decode_candidates(head, anchors, cfg, thr)
            want = score >= thr
            assert len(b) == want.sum()
            np.testing.assert_array_equal(b, boxes.reshape(-1, 7)[want])
            np.testing.assert_array_equal(o, obj.reshape(-1)[want])
            np.testing.assert_array_equal(p, probs.reshape(-1, len(cfg.classes))[want])
        assert len(coding.decode_candidates(head, anchors, cfg, 1.0)[0]) == 4


def test_a_head_out_of_range_decodes_no_infinite_box():
    """Sizes are exp(t): a head gone far out of range (a cloud with reflectance 1e30) would
    decode to infinite boxes, which the answer would carry as null. They are dropped."""
    cfg = get_config("fast")
    anchors = coding.make_anchors(cfg)
    head = np.zeros((cfg.head_channels, *cfg.output_grid), dtype=np.float32)
    per = head.reshape(cfg.num_anchors_per_cell, cfg.anchor_channels, *cfg.output_grid)
    per[:, 7] = 5.0  # every predictor confident
    per[0, 3, 0, :] = 500.0  # t_w of the first anchor along row 0: past float32
    per[1, 4, 1, :] = np.nan  # t_l of the second along row 1
    boxes, obj, probs = coding.decode_candidates(head, anchors, cfg, 0.1)
    assert np.isfinite(boxes.astype(np.float32)).all() and len(boxes) == len(obj) == len(probs)
    assert len(boxes) == per[:, 7].size - 2 * cfg.output_grid[1]


# ---- direction bins ----------------------------------------------------------------------


@pytest.mark.parametrize("anchor_yaw", [0.0, np.pi / 2])
def test_direction_bin_recovers_the_heading_both_ways_round(anchor_yaw):
    """Hand-made boxes facing every way: encode (yaw modulo pi) + the bin decode to the box's
    own heading, and a box and its opposite get the same offset but different bins."""
    yaws = np.linspace(-np.pi, np.pi, 73)[:-1] + 0.01
    boxes = np.zeros((len(yaws), 7))
    boxes[:, 3:6] = (4.0, 1.6, 1.5)
    boxes[:, 6] = yaws
    anchors = np.zeros_like(boxes)
    anchors[:, 3:6] = (4.0, 1.6, 1.6)
    anchors[:, 6] = anchor_yaw
    t = coding.encode(boxes, anchors)
    bins = coding.direction_bin(yaws, anchor_yaw)
    back = coding.apply_direction(coding.decode(t, anchors), bins)
    assert np.allclose(wrap_angle(back[:, 6] - yaws), 0.0, atol=1e-9)
    turned = boxes.copy()
    turned[:, 6] = wrap_angle(yaws + np.pi)
    offset_gap = wrap_angle(coding.encode(turned, anchors)[:, 6] - t[:, 6], np.pi, -np.pi / 2)
    assert np.allclose(offset_gap, 0.0, atol=1e-9)
    assert np.array_equal(coding.direction_bin(turned[:, 6], anchor_yaw), 1 - bins)
    assert set(bins.tolist()) == {0, 1}
    # Without the bin the heading is only right half of the time.
    plain = coding.decode(t, anchors)[:, 6]
    assert np.isclose(np.mean(np.isclose(wrap_angle(plain - yaws), 0.0)), 0.5, atol=0.02)


def test_the_head_s_direction_channels_turn_the_box():
    """A hand-made head with direction bins: a car ahead facing -x decodes facing -x (yaw pi)
    when d_2 wins, +x when d_1 wins; without bins the same channels are not there."""
    cfg = get_config("fast", direction_bins=2)
    assert cfg.anchor_channels == 8 + 3 + 2 and cfg.head_channels == 6 * 13
    anchors = coding.make_anchors(cfg)
    h, w = cfg.output_grid
    for winner, want in ((0, 0.0), (1, np.pi)):
        head = np.zeros((cfg.num_anchors_per_cell, cfg.anchor_channels, h, w))
        head[:, 7] = -20.0  # no objects ...
        head[0, 7, 10, 12] = 20.0  # ... but a car, anchor 0 (yaw 0) of cell (10, 12)
        head[0, 8, 10, 12] = 20.0
        head[0, 11 + winner, 10, 12] = 5.0
        boxes, objectness, probs = coding.decode_candidates(
            head.reshape(-1, h, w), anchors, cfg, 0.5)
        assert len(boxes) == 1 and np.isclose(abs(wrap_angle(boxes[0, 6] - want)), 0.0)
        full, _, _ = coding.decode_head(head.reshape(-1, h, w), anchors, cfg)
        assert np.allclose(full[10, 12, 0], boxes[0])
    with pytest.raises(ValueError, match="direction_bins"):
        get_config("fast", direction_bins=3)
