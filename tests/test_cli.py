"""The `yolo3d` command line: subcommands run and user mistakes give one clear line."""
from __future__ import annotations

import subprocess
import sys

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
