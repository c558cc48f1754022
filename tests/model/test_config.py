"""The presets carry docs/design.md §2's numbers; the config round-trips through JSON."""
from __future__ import annotations

import dataclasses
import json

import pytest

from yolo3d.model.config import Config, get_config


def test_paper_preset_is_the_thesis():
    c = get_config("paper")
    assert c.grid_size == (704, 800, 20) and c.max_points_per_voxel == 8
    assert c.bev_channels == 320 and c.output_grid == (100, 88) and c.output_stride == 8
    assert [l[2] for l in c.net_layers if l[0] == "conv"] == [64, 128, 128, 64, 128, 256, 128, 256,
                                                              512, 256, 512, 256, 512]
    assert c.num_anchors_per_cell == 6 and c.head_channels == 66
    assert (c.lambda_coord, c.lambda_noobj, c.ignore_iou, c.nms_iou, c.score_threshold) == (5, 0.5, 0.6, 0.5, 0.5)
    assert c.anchor_for("Pedestrian").w == 0.5


def test_fast_preset():
    # The fast row of docs/design.md §2 (voxels, T, grid), widths a quarter (docs/fast_preset.md).
    c = get_config("fast")
    assert c.grid_size == (352, 400, 10) and c.max_points_per_voxel == 16
    assert c.bev_channels == 160 and c.output_grid == (50, 44)
    paper = get_config("paper")
    assert [l[2] for l in c.net_layers if l[0] == "conv"] == \
        [l[2] // 4 for l in paper.net_layers if l[0] == "conv"]


def test_json_round_trip_and_overrides():
    c = get_config("fast", max_voxels=12345)
    back = Config.from_dict(json.loads(json.dumps(c.to_dict())))
    assert back == c and back.max_voxels == 12345
    assert back.train == c.train and isinstance(back.train.scale, tuple)


def test_bad_configs_are_refused():
    with pytest.raises(ValueError, match="unknown preset"):
        get_config("huge")
    with pytest.raises(ValueError, match="whole number"):
        get_config("paper", voxel_size=(0.3, 0.1, 0.2))
    with pytest.raises(ValueError, match="max > min"):
        get_config("paper", x_range=(10.0, 0.0))
    with pytest.raises(ValueError, match="no anchor"):
        get_config("paper", classes=("Car", "Tram"))
    with pytest.raises(ValueError, match="unknown config keys"):
        Config.from_dict({"preset": "paper", "colour": "red"})
    fast = get_config("fast").net_layers
    for layers, match in [((("up", 64),) + fast, "needs an earlier 'pool'"),
                          (fast + (("up", 64, 3),), "is not"), (fast + (("upsample", 64),), "is not"),
                          (fast + (("conv", 3, 0),), "is not"), (fast + ((),), "is not")]:
        with pytest.raises(ValueError, match=match):
            get_config("fast", net_layers=layers)


def test_up_layers_undo_pools_in_the_output_stride():
    fast = get_config("fast")
    assert fast.replace(net_layers=fast.net_layers + (("up", 64),)).output_grid == (100, 88)
    two = fast.replace(net_layers=fast.net_layers + (("up", 64), ("conv", 3, 32), ("up", 16)))
    assert two.output_stride == 2 and two.output_grid == (200, 176)
    assert Config.from_dict(json.loads(json.dumps(two.to_dict()))) == two


@pytest.mark.parametrize("field, value", [("epochs", 0), ("batch_size", 0), ("lr", 0.0),
                                          ("weight_decay", -0.1), ("warmup_fraction", 1.0),
                                          ("grad_clip", 0.0), ("workers", -1), ("val_every", 0)])
def test_training_numbers_out_of_range_are_refused(field, value):
    cfg = get_config("fast")
    with pytest.raises(ValueError, match=f"train.{field} = {value} is out of range"):
        cfg.replace(train=dataclasses.replace(cfg.train, **{field: value}))


def test_layers_preset_file_flags(tmp_path):
    """Each layer over the one before; a file's train fields merge into the preset's."""
    f = tmp_path / "c.json"
    f.write_text('{"max_voxels": 9000, "train": {"lr": 0.001, "precision": "fp32"}}')
    c = Config.from_layers("fast", f, train={"precision": "mixed", "epochs": 3}, seed=7)
    fast = get_config("fast")
    assert (c.max_voxels, c.seed) == (9000, 7)
    assert (c.train.lr, c.train.precision, c.train.epochs) == (0.001, "mixed", 3)
    assert c.train.batch_size == fast.train.batch_size and c.voxel_size == fast.voxel_size
    assert Config.from_layers("fast") == fast
    pasting = Config.from_layers("fast", train={"gt_paste": [10, 8, 8]})
    assert pasting.train.gt_paste == (10, 8, 8) and hash(pasting)  # a tuple, as from a file
    f.write_text("{not json")
    with pytest.raises(ValueError, match="c.json: not valid JSON"):
        Config.from_layers("fast", f)
    f.write_text('{"max_voxel": 1}')
    with pytest.raises(ValueError, match="unknown config keys"):
        Config.from_layers("fast", f)
    f.write_text("[1, 2]")
    with pytest.raises(ValueError, match="one JSON object"):
        Config.from_layers("fast", f)
    with pytest.raises(ValueError, match="unknown preset"):
        Config.from_layers("huge")
