"""`yolo3d detect`: the three output formats, --show, --calib folders and the user's mistakes,
against the real `yolo3d serve` of the session."""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tests.conftest import REPO
from tests.serving import free_port
from yolo3d.client.command import add_parser, render_bev
from yolo3d.drawing import CLASS_COLOURS
from yolo3d.client.models import Detection

FRAMES = ("000000", "000001", "000002")


def _frame(kitti_root, frame_id: str) -> str:
    return str(kitti_root / "training" / "velodyne" / f"{frame_id}.bin")


def _calib(kitti_root, frame_id: str) -> str:
    return str(kitti_root / "training" / "calib" / f"{frame_id}.txt")


def _detect(capsys, *argv: str) -> tuple[int, str, str]:
    """Run `detect ARGV` as the yolo3d CLI would (a parser with this subcommand) -> (status,
    stdout, stderr)."""
    parser = argparse.ArgumentParser(prog="yolo3d")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["detect", *argv])
    status = args.func(args)
    out, err = capsys.readouterr()
    return status, out, err


def test_table_has_a_row_per_detection_and_a_summary(server_url, kitti_root, capsys):
    status, out, err = _detect(capsys, _frame(kitti_root, "000001"), "--url", server_url,
                               "--score-threshold", "0.2")
    assert status == 0, err
    lines = out.strip().splitlines()
    n = int(lines[0].split(": ")[1].split()[0])
    assert lines[0].startswith(_frame(kitti_root, "000001")) and n > 0
    assert lines[1].split() == ["class", "score", "x", "y", "z", "l", "w", "h", "yaw"]
    rows = [line.split() for line in lines[2:2 + n]]
    assert all(r[0] in ("Car", "Pedestrian", "Cyclist") and float(r[1]) >= 0.2 for r in rows)
    assert all(len(r) == 9 for r in rows)
    summary = lines[2 + n]
    assert "120268 received" in summary and "voxels" in summary and summary.endswith(")")
    assert " ms (" in summary


def test_json_is_the_servers_answer_with_the_file(server_url, kitti_root, capsys):
    from yolo3d.client import Yolo3DClient

    status, out, err = _detect(capsys, _frame(kitti_root, "000002"), "--url", server_url,
                               "--format", "json", "--corners", "--score-threshold", "0.2")
    assert status == 0, err
    obj = json.loads(out)
    assert obj["file"] == _frame(kitti_root, "000002")
    with Yolo3DClient(server_url) as client:
        want = client.detect(_frame(kitti_root, "000002"), score_threshold=0.2, corners=True)
    assert [d["class"] for d in obj["detections"]] == [d.cls for d in want.detections]
    assert [d["score"] for d in obj["detections"]] == [d.score for d in want.detections]
    assert all(len(d["corners"]) == 8 for d in obj["detections"])
    assert obj["points"]["received"] == want.points.received and "3dnet" in obj["timings_ms"]

    status, out, err = _detect(capsys, *(_frame(kitti_root, f) for f in FRAMES), "--url",
                               server_url, "--format", "json", "--concurrency", "2")
    assert status == 0, err
    objs = json.loads(out)
    assert [o["file"] for o in objs] == [_frame(kitti_root, f) for f in FRAMES]
    assert len({o["points"]["received"] for o in objs}) == 3


def test_kitti_lines_need_a_calib_and_use_the_servers_lines(server_url, kitti_root, capsys,
                                                           tmp_path):
    status, out, err = _detect(capsys, _frame(kitti_root, "000001"), "--url", server_url,
                               "--format", "kitti")
    assert status == 2 and out == ""
    assert err.startswith("yolo3d detect: error: --format kitti needs --calib")
    assert len(err.strip().splitlines()) == 1

    from yolo3d.client import Yolo3DClient

    with Yolo3DClient(server_url) as client:
        want = client.detect(_frame(kitti_root, "000001"), score_threshold=0.2,
                             calib=_calib(kitti_root, "000001"))
    status, out, err = _detect(capsys, _frame(kitti_root, "000001"), "--url", server_url,
                               "--format", "kitti", "--calib", _calib(kitti_root, "000001"),
                               "--score-threshold", "0.2")
    assert status == 0, err
    assert out.splitlines() == [d.camera.kitti_line for d in want.detections] != []

    # A folder of calibs (KITTI's training/calib) gives each frame its own, into result files.
    status, out, err = _detect(capsys, *(_frame(kitti_root, f) for f in FRAMES), "--url",
                               server_url, "--format", "kitti", "--calib",
                               str(kitti_root / "training" / "calib"), "--out-dir",
                               str(tmp_path / "pred"), "--score-threshold", "0.2")
    assert status == 0, err
    assert sorted(p.name for p in (tmp_path / "pred").iterdir()) == [f"{f}.txt" for f in FRAMES]
    assert out == ""
    assert (tmp_path / "pred" / "000001.txt").read_text().splitlines() == [
        d.camera.kitti_line for d in want.detections]
    assert f"wrote {tmp_path / 'pred' / '000000.txt'}" in err

    # Several frames to stdout: blocks separated as `head` does.
    status, out, err = _detect(capsys, _frame(kitti_root, "000001"), _frame(kitti_root, "000002"),
                               "--url", server_url, "--format", "kitti", "--calib",
                               str(kitti_root / "training" / "calib"), "--score-threshold", "0.2")
    assert status == 0, err
    lines = out.splitlines()
    assert lines[0] == f"==> {_frame(kitti_root, '000001')} <=="
    assert lines[1:1 + len(want.detections)] == [d.camera.kitti_line for d in want.detections]
    assert f"==> {_frame(kitti_root, '000002')} <==" in lines


def test_show_writes_a_png_per_file(server_url, kitti_root, capsys, tmp_path):
    status, out, err = _detect(capsys, _frame(kitti_root, "000001"), "--url", server_url,
                               "--show", str(tmp_path / "bev.png"))
    assert status == 0, err
    png = (tmp_path / "bev.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    assert f"wrote {tmp_path / 'bev.png'}" in err

    status, out, err = _detect(capsys, _frame(kitti_root, "000000"), _frame(kitti_root, "000002"),
                               "--url", server_url, "--show", str(tmp_path / "many" / "bev.png"))
    assert status == 0, err
    assert out.count(" received, ") == 2  # the table is still printed
    assert sorted(p.name for p in (tmp_path / "many").iterdir()) == ["bev_000000.png",
                                                                     "bev_000002.png"]
    # The picture is of the frame: two different frames give two different pictures.
    a, b = ((tmp_path / "many" / f"bev_{f}.png").read_bytes() for f in ("000000", "000002"))
    assert a != b


def test_the_picture_draws_the_boxes_in_their_class_colour(kitti_root, tmp_path):
    import matplotlib.pyplot as plt

    points = np.fromfile(_frame(kitti_root, "000001"), dtype="<f4").reshape(-1, 4)
    car = Detection(cls="Car", score=0.9, x=20.0, y=0.0, z=-1.0, l=4.0, w=1.6, h=1.5, yaw=0.3)
    walker = Detection(cls="Pedestrian", score=0.6, x=8.0, y=3.0, z=-1.0, l=0.8, w=0.6, h=1.7,
                       yaw=0.0)

    def share_of(path, colour: str) -> float:
        img = plt.imread(path)[..., :3]
        rgb = np.array([int(colour[i:i + 2], 16) / 255 for i in (1, 3, 5)])
        return float((np.abs(img - rgb).max(axis=-1) < 0.1).mean())

    render_bev(points, [car, walker], tmp_path / "boxes.png")
    render_bev(points, [], tmp_path / "none.png")
    assert share_of(tmp_path / "boxes.png", CLASS_COLOURS["Car"]) > 1e-4
    assert share_of(tmp_path / "boxes.png", CLASS_COLOURS["Pedestrian"]) > 1e-5
    assert share_of(tmp_path / "none.png", CLASS_COLOURS["Car"]) == 0.0
    # Without the model's ranges, the view is fitted to the cloud.
    render_bev(points[:, :3], [car], tmp_path / "fitted.png", ranges=None, title="fitted")
    assert plt.imread(tmp_path / "fitted.png").shape[0] > 500


def test_user_mistakes_are_one_line_and_status_2(server_url, kitti_root, capsys, tmp_path):
    cases = [
        ([str(tmp_path / "missing.bin"), "--url", server_url], "no such file"),
        ([_frame(kitti_root, "000000"), "--url", server_url, "--score-threshold", "2"],
         "HTTP 422"),
        ([_frame(kitti_root, "000000"), "--url", server_url, "--classes", "Truck"], "Truck"),
        ([_frame(kitti_root, "000000"), "--url", server_url, "--point-dims", "3"], "point_dims"),
        ([_frame(kitti_root, "000000"), "--url", server_url, "--calib",
          str(tmp_path / "nocalib")], "no such calib"),
        ([_frame(kitti_root, "000000"), "--url", server_url, "--out-dir", str(tmp_path)],
         "--format kitti"),
        ([_frame(kitti_root, "000000"), "--url", "localhost:8000"], "http://"),
        ([_frame(kitti_root, "000000")], "--url"),
        ([_frame(kitti_root, "000000"), str(tmp_path / "dup" / "000000.bin"), "--url",
          server_url, "--show", str(tmp_path / "x.png")], "several files are named 000000"),
    ]
    (tmp_path / "dup").mkdir()
    (tmp_path / "dup" / "000000.bin").write_bytes(b"\0" * 16)
    for argv, needle in cases:
        status, out, err = _detect(capsys, *argv)
        assert status == 2, (argv, err)
        assert err.startswith("yolo3d detect: error: ") and needle in err, (argv, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert out == ""

    bad = tmp_path / "ten.bin"
    bad.write_bytes(b"0123456789")
    status, out, err = _detect(capsys, _frame(kitti_root, "000000"), str(bad), "--url",
                               server_url, "--concurrency", "1")
    assert status == 2
    assert err.strip() == (f"yolo3d detect: error: {bad}: the server refused the request "
                           "(HTTP 400): body of 10 bytes is not a whole number of points: 4 "
                           "float32 columns make 16 bytes per point (point_dims=4; KITTI .bin "
                           "files have 4)")


def _detect_process(*argv: str) -> subprocess.CompletedProcess:
    """`detect ARGV` in a process of its own (no pytest capturing stderr or logging)."""
    code = ("import argparse, sys\n"
            "from client.command import add_parser\n"
            "p = argparse.ArgumentParser(prog='yolo3d')\n"
            "add_parser(p.add_subparsers(dest='command'))\n"
            "args = p.parse_args(['detect', *sys.argv[1:]])\n"
            "sys.exit(args.func(args))\n")
    return subprocess.run([sys.executable, "-c", code, *argv], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def test_unreachable_server_is_exit_2_with_a_clear_message(kitti_root):
    url = f"http://127.0.0.1:{free_port()}"
    r = _detect_process(_frame(kitti_root, "000000"), "--url", url, "--retries", "2")
    assert r.returncode == 2 and r.stdout == ""
    # One line: the retries' warnings stay in the logger, the reason is in the message.
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith(f"yolo3d detect: error: cannot reach the yolo3d server at {url}")
    assert "Connection refused" in r.stderr and "after 3 attempts" in r.stderr


def test_url_and_key_from_the_environment(server_url, kitti_root, capsys, monkeypatch):
    monkeypatch.setenv("YOLO3D_URL", server_url)
    monkeypatch.setenv("YOLO3D_API_KEY", "ignored-by-a-server-without-a-key")
    status, out, err = _detect(capsys, _frame(kitti_root, "000002"), "--format", "json")
    assert status == 0, err
    assert json.loads(out)["points"]["received"] > 0


def test_wired_into_the_yolo3d_command(server_url, kitti_root):
    # The real entry point, in its own process: `yolo3d detect` must be registered there.
    r = subprocess.run([sys.executable, "-m", "yolo3d.cli", "detect", _frame(kitti_root, "000001"),
                        "--url", server_url, "--format", "json"], cwd=REPO, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["file"] == _frame(kitti_root, "000001")
    r = subprocess.run([sys.executable, "-m", "yolo3d.cli", "detect", "/nonexistent.bin",
                        "--url", server_url], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2
    assert r.stderr == "yolo3d detect: error: no such file: /nonexistent.bin\n"


def test_help_lists_the_options(capsys):
    parser = argparse.ArgumentParser(prog="yolo3d")
    add_parser(parser.add_subparsers(dest="command"))
    with pytest.raises(SystemExit) as info:
        parser.parse_args(["detect", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for option in ("--url", "--api-key", "--format", "--calib", "--show", "--score-threshold",
                   "--classes", "--concurrency"):
        assert option in text


def test_registering_the_command_needs_neither_httpx_nor_pydantic():
    # A base install (numpy, tqdm, matplotlib) builds every subcommand's parser for
    # `yolo3d --help`; `detect` itself then says what is missing, in one line.
    code = textwrap.dedent("""
        import argparse, importlib.abc, sys

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("httpx", "pydantic"):
                    raise ModuleNotFoundError(f"No module named {name!r}", name=name)
                return None

        sys.meta_path.insert(0, Block())
        from yolo3d.client.command import add_parser
        parser = argparse.ArgumentParser(prog="yolo3d")
        add_parser(parser.add_subparsers(dest="command"))
        args = parser.parse_args(["detect", "x.bin", "--url", "http://127.0.0.1:9"])
        sys.exit(args.func(args))
        """)
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("yolo3d detect: error: the client needs httpx and pydantic")
    assert len(r.stderr.strip().splitlines()) == 1
