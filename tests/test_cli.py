"""The `yolo3d` command line: subcommands run and user mistakes give one clear line."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.conftest import REPO


def _yolo3d(*args):
    return subprocess.run([sys.executable, "-m", "yolo3d.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_show_real_frame(kitti_root, tmp_path):
    r = _yolo3d("show", "--data", str(kitti_root), "--frame", "000002", "--out",
                str(tmp_path / "bev.png"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "bev.png").stat().st_size > 10_000
    assert (tmp_path / "bev_camera.png").stat().st_size > 10_000
    assert str(tmp_path / "bev.png") in r.stdout


def test_user_error_is_one_line(kitti_root, tmp_path):
    r = _yolo3d("show", "--data", str(kitti_root), "--frame", "123456", "--out",
                str(tmp_path / "x.png"))
    assert r.returncode == 2
    assert r.stderr.startswith("yolo3d show: error:") and "123456" in r.stderr
    assert "Traceback" not in r.stderr


def test_version_and_unknown_command():
    r = _yolo3d("--version")
    assert r.returncode == 0 and r.stdout.startswith("yolo3d ")
    r = _yolo3d("frobnicate")
    assert r.returncode == 2 and "invalid choice" in r.stderr


def test_train_flags_reach_the_config(tmp_path):
    """The preset, then --config, then explicit flags: --precision lands in train.precision."""
    from yolo3d.cli import _train_config, build_parser

    (tmp_path / "c.json").write_text('{"train": {"lr": 0.001, "precision": "fp32"}}')
    args = build_parser().parse_args(["train", "--data", "d", "--out", "o", "--config",
                                      str(tmp_path / "c.json"), "--precision", "mixed",
                                      "--epochs", "3"])
    config, overrides = _train_config(args)
    assert config.train.precision == "mixed" and config.train.lr == 0.001
    assert overrides == {"epochs": 3, "precision": "mixed"}
    r = _yolo3d("train", "--data", "d", "--out", str(tmp_path / "o"), "--precision", "fp16")
    assert r.returncode == 2 and "invalid choice: 'fp16'" in r.stderr


def test_a_device_this_machine_lacks_is_one_line(tmp_path):
    # cuda:99 is missing whether or not the machine has CUDA; foo is no device at all. The device
    # is checked before anything else, the data included.
    for device, says in (("cuda:99", "--device cuda:99: "), ("foo", "not a device")):
        r = _yolo3d("train", "--data", str(tmp_path), "--out", str(tmp_path / "run"),
                    "--device", device, "--epochs", "1", "--quiet")
        assert r.returncode == 2 and says in r.stderr, r.stderr
        assert "Traceback" not in r.stderr


def test_several_data_sets_reach_the_run(monkeypatch, tmp_path):
    """--data / --train-split / --val-data / --val-split repeat, --mix takes one weight each."""
    from yolo3d.cli import main
    from yolo3d.model.train import loop

    seen = {}
    monkeypatch.setattr(loop, "train", lambda config, opts: seen.update(opts=opts))
    assert main(["train", "--data", "synth", "--data", "real", "--train-split", "train",
                 "--train-split", "folds/fold0/train.txt", "--mix", "0.5", "0.5",
                 "--val-data", "real", "--val-split", "folds/fold0/val.txt",
                 "--init", "first.pt", "--out", str(tmp_path / "o")]) == 0
    opts = seen["opts"]
    assert opts.data_roots == [Path("synth"), Path("real")]
    assert opts.train_split == ["train", "folds/fold0/train.txt"] and opts.mix == [0.5, 0.5]
    assert opts.val_data == [Path("real")] and opts.val_split == ["folds/fold0/val.txt"]
    assert opts.init == Path("first.pt")
    main(["train", "--data", "one", "--out", str(tmp_path / "o")])
    assert (seen["opts"].data_roots, seen["opts"].train_split, seen["opts"].mix) == \
        ([Path("one")], "train", None)


# Real frames whose labels hold a Tram (000016, 000018), a Person_sitting (000177), DontCare
# regions (all but a few), cars beside the camera's view (006970, 002834), and three scans of
# drive 0009's street of parked cars.
REAL_FRAMES = ("000001", "000016", "000018", "000177", "002834", "006970", "000135", "003690",
               "006047")


def test_predict_and_eval_on_the_real_set(kitti_real_root, tmp_path):
    """The shipped bundle through `yolo3d predict` and `yolo3d eval` on real frames, as a user
    runs them: a result file per frame, boxes inside the image, all three classes evaluated and
    the other types of the labels ignored; the cars are found (a broken frame transform or
    calibration gives a Car AP near 0)."""
    import json

    split = tmp_path / "frames.txt"
    split.write_text("\n".join(REAL_FRAMES) + "\n")
    out = tmp_path / "results"
    r = _yolo3d("predict", "--data", str(kitti_real_root), "--split", str(split), "--out",
                str(out), "--provider", "cpu")
    assert r.returncode == 0, r.stderr
    assert sorted(p.stem for p in out.glob("*.txt")) == sorted(REAL_FRAMES)
    lines = [line.split() for p in out.glob("*.txt") for line in p.read_text().splitlines()]
    assert len(lines) > 10 and {len(line) for line in lines} == {16}
    assert {line[0] for line in lines} <= {"Car", "Pedestrian", "Cyclist"}
    boxes = [[float(v) for v in line[4:8]] for line in lines]
    assert all(0 <= x0 <= x1 <= 1242 and 0 <= y0 <= y1 <= 375 for x0, y0, x1, y1 in boxes)
    r = _yolo3d("eval", "--gt", str(kitti_real_root), "--pred", str(out), "--split", str(split),
                "--json", str(tmp_path / "eval.json"))
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "eval.json").read_text())
    assert set(result["ap"]["strict"]) == {"Car", "Pedestrian", "Cyclist"}
    assert result["num_valid_gt"]["Car"]["moderate"] >= 20
    # The shipped model: 33 (a wrong frame transform or calibration: under 5)
    assert result["ap"]["strict"]["Car"]["bbox"]["R40"]["moderate"] > 15
    assert "Car AP_R40@0.70, 0.70, 0.70" in r.stdout
