"""Target assignment on hand-made scenes (docs/design.md §4)."""
from __future__ import annotations

import numpy as np
import pytest

from yolo3d.model import coding
from yolo3d.model.config import get_config
from yolo3d.model.train.targets import assign_targets, ignore_mask

CFG = get_config("fast")  # 1.6 m output cells, anchors: Car 0/90, Pedestrian 0/90, Cyclist 0/90
ANCHORS = coding.make_anchors(CFG)
CAR, PED, CYC = 0, 1, 2


def car(x, y, yaw=0.0, l=4.2, w=1.7):
    return [x, y, -0.9, l, w, 1.5, yaw]


def _assign(boxes, classes):
    return assign_targets(np.array(boxes, dtype=float).reshape(-1, 7), np.array(classes), ANCHORS, CFG)


def _cell(x, y):
    # The same arithmetic as the assignment: floor of the division (not Python's //, which
    # differs for 40 / 1.6 = 25 in floating point).
    return int(np.floor((y + 40) / 1.6)), int(np.floor(x / 1.6))


def test_a_car_in_a_cell_gets_its_anchor():
    t = _assign([car(20.3, 5.1)], [CAR])
    r, c = _cell(20.3, 5.1)
    assert t.obj.sum() == 1 and t.obj[r, c, 0]  # Car, yaw 0
    assert t.cls[r, c, 0] == CAR and t.gt_index[r, c, 0] == 0 and t.dropped == 0
    decoded = coding.decode(t.box[r, c, 0], ANCHORS[r, c, 0])
    assert np.allclose(decoded, car(20.3, 5.1), atol=1e-5)


def test_car_at_80_degrees_picks_the_90_degree_anchor():
    t = _assign([car(30.0, -3.0, np.deg2rad(80))], [CAR])
    r, c = _cell(30.0, -3.0)
    assert t.obj[r, c, 1] and t.obj.sum() == 1
    assert t.box[r, c, 1, 6] == pytest.approx(np.deg2rad(-10), abs=1e-6)


def test_each_class_uses_its_own_anchors():
    t = _assign([car(10.0, 0.5), [30.2, 10.2, -0.6, 0.8, 0.6, 1.75, np.pi / 2],
                 [50.5, -20.5, -0.7, 1.8, 0.6, 1.7, 0.1]], [CAR, PED, CYC])
    assert t.obj[_cell(10.0, 0.5)][0]
    assert t.obj[_cell(30.2, 10.2)][3]  # Pedestrian at 90 deg
    assert t.obj[_cell(50.5, -20.5)][4]  # Cyclist at 0 deg
    assert sorted(t.cls[t.obj].tolist()) == [CAR, PED, CYC]


def test_two_cars_in_one_cell():
    # Same cell, both heading 0: the better-fitting one keeps the 0-degree anchor and the other
    # takes the 90-degree one, so neither is lost.
    t = _assign([car(19.4, 5.0), car(20.6, 5.4)], [CAR, CAR])
    r, c = _cell(19.4, 5.0)
    assert _cell(20.6, 5.4) == (r, c)
    assert t.obj[r, c, :2].all() and t.dropped == 0
    assert sorted(t.gt_index[r, c, :2].tolist()) == [0, 1]
    for a in (0, 1):
        i = t.gt_index[r, c, a]
        back = coding.decode(t.box[r, c, a], ANCHORS[r, c, a])
        ref = np.array(car(19.4, 5.0) if i == 0 else car(20.6, 5.4))
        assert np.allclose(back[:6], ref[:6], atol=1e-5)
    # A third car in that cell finds no free Car anchor.
    t = _assign([car(19.4, 5.0), car(20.6, 5.4), car(20.0, 5.2)], [CAR] * 3)
    assert t.obj.sum() == 2 and t.dropped == 1


def test_cars_on_the_range_border():
    t = _assign([car(0.0, 0.0), car(70.39, 39.99), car(70.4, 0.0), car(-0.01, 0.0),
                 car(10.0, -40.0), car(10.0, 40.0)], [CAR] * 6)
    assert t.obj[_cell(0.0, 0.0)][0] and t.obj[49, 43].any() and t.obj[0, _cell(10.0, 0.0)[1]].any()
    assert t.obj.sum() == 3 and t.dropped == 3  # x = 70.4, x < 0 and y = 40 lie outside [min, max)


@pytest.mark.parametrize("yaw,anchor,t_yaw", [
    (np.pi, 0, 0.0),                          # heading backwards is the same box as yaw 0
    (-np.pi + 0.1, 0, 0.1),
    (np.deg2rad(-85), 1, np.deg2rad(5)),      # -85 deg is 95 deg turned by pi
    (np.deg2rad(135), 1, np.deg2rad(45)),
    (np.deg2rad(-30), 0, np.deg2rad(-30)),
])
def test_yaw_wrapping(yaw, anchor, t_yaw):
    t = _assign([car(15.0, 2.0, yaw)], [CAR])
    r, c = _cell(15.0, 2.0)
    assert t.obj[r, c, anchor]
    assert t.box[r, c, anchor, 6] == pytest.approx(t_yaw, abs=1e-6)
    assert -np.pi / 2 <= t.box[r, c, anchor, 6] < np.pi / 2


def test_no_boxes():
    t = _assign(np.zeros((0, 7)), np.zeros(0, int))
    assert not t.obj.any() and (t.cls == -1).all() and t.dropped == 0


def test_ignore_mask():
    gt = np.array([car(20.0, 0.0)])
    preds = np.array([car(20.1, 0.05), car(21.5, 0.0), car(40.0, 0.0), [np.nan] * 7, car(20.0, 0.0, np.pi / 2)])
    m = ignore_mask(preds, gt, 0.6)
    assert m.tolist() == [True, False, False, False, False]
    assert not ignore_mask(preds, np.zeros((0, 7)), 0.6).any()
