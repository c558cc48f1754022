"""The SDK and `yolo3d detect` with PCD, PLY, .npy and .npz files, against the session's real
`yolo3d serve`: a real KITTI frame written in each format (intensity on 0..255) gives the
detections of its .bin, by path, bytes and in batches, and through the CLI in a process of its
own; the sensor options reach the server; a bad file is one line and exit status 2."""
from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from tests.client.test_detect_command import _detect
from tests.clouds import KINDS, kitti_points, on_255, write_cloud, write_pcd
from tests.conftest import REPO
from yolo3d.client import AsyncYolo3DClient, DetectResponse, Yolo3DClient, Yolo3DHTTPError

LOW = 0.05


@pytest.fixture(scope="module")
def bin_path(kitti_root):
    return kitti_root / "training" / "velodyne" / "000001.bin"


@pytest.fixture(scope="module")
def frame(bin_path) -> np.ndarray:
    return kitti_points(bin_path)


@pytest.fixture(scope="module")
def files(frame_clouds) -> dict:
    return frame_clouds


@pytest.fixture(scope="module")
def client(server_url):
    with Yolo3DClient(server_url) as c:
        yield c


@pytest.fixture(scope="module")
def from_bin(client, bin_path) -> DetectResponse:
    r = client.detect(bin_path, score_threshold=LOW)
    assert len(r.detections) >= 10
    return r


def _rows(detections) -> list[tuple]:
    """Detections as comparable tuples, from the SDK's models or the CLI's JSON."""
    keys = ("score", "x", "y", "z", "l", "w", "h", "yaw")
    return [(d["class"], *(d[k] for k in keys)) if isinstance(d, dict)
            else (d.cls, *(getattr(d, k) for k in keys)) for d in detections]


def _same(got, want) -> None:
    got, want = _rows(got), _rows(want)
    assert [g[0] for g in got] == [w[0] for w in want]
    np.testing.assert_allclose([g[1:] for g in got], [w[1:] for w in want], rtol=0, atol=1e-6)


# ---- the SDK --------------------------------------------------------------------------------

def test_every_format_by_path_gives_the_bins_detections(client, files, from_bin):
    for kind, path in files.items():
        r = client.detect(path, score_threshold=LOW)
        _same(r.detections, from_bin.detections)
        assert r.points == from_bin.points
        assert r.input.format == kind.split("-")[0] and r.input.encoding == KINDS[kind][1]
        assert r.input.reflectance_scale == 255.0 and r.input.reflectance_scale_auto
    assert from_bin.input.format == "bin" and from_bin.input.reflectance_scale == 1.0


def test_detect_many_and_the_async_client_take_files_of_any_format(client, server_url, files,
                                                                   from_bin, bin_path):
    paths = [bin_path, *files.values()]
    for r in client.detect_many(paths, concurrency=3, score_threshold=LOW):
        _same(r.detections, from_bin.detections)

    async def run():
        async with AsyncYolo3DClient(server_url) as a:
            return await a.detect_many([files["pcd-binary_compressed"], files["npz"]],
                                       score_threshold=LOW)

    for r in asyncio.run(run()):
        _same(r.detections, from_bin.detections)


def test_bytes_and_arrays_and_a_calib(client, files, frame, from_bin, kitti_root):
    """Bytes are a .bin unless input_format says otherwise (so a .npy's bytes sent as a .bin
    are refused, not read as garbage); an array on 0..255 is scaled by auto; a calib with a
    .pcd gives the .bin's camera boxes."""
    npy = files["npy"].read_bytes()
    with pytest.raises(Yolo3DHTTPError) as e:
        client.detect(npy)
    assert e.value.status == 415 and "application/x-npy" in e.value.detail
    _same(client.detect(npy, input_format="npy", score_threshold=LOW).detections,
          from_bin.detections)
    r = client.detect(on_255(frame), score_threshold=LOW)
    _same(r.detections, from_bin.detections)
    assert r.input.reflectance_scale == 255.0
    calib = kitti_root / "training" / "calib" / "000001.txt"
    with_calib = client.detect(files["pcd-ascii"], calib=calib, score_threshold=LOW)
    bin_calib = client.detect(frame, calib=calib, score_threshold=LOW)
    assert [d.camera.kitti_line for d in with_calib.detections] == \
        [d.camera.kitti_line for d in bin_calib.detections] != []


def test_input_format_overrides_the_suffix(client, files, from_bin, tmp_path):
    renamed = tmp_path / "frame.cloud"
    renamed.write_bytes(files["pcd-binary"].read_bytes())
    r = client.detect(renamed, input_format="pcd", score_threshold=LOW)
    _same(r.detections, from_bin.detections)
    with pytest.raises(Yolo3DHTTPError) as e:  # an unknown suffix is a .bin, as before
        client.detect(renamed)
    assert e.value.status == 415 and "application/x-pcd" in e.value.detail


def test_sensor_height_and_extrinsic_reach_the_server(client, frame, tmp_path):
    high = on_255(frame)
    high[:, 2] -= np.float32(0.5)
    path = write_cloud(high, tmp_path / "high.npz", "npz")
    model_height = client.model_info()["manifest"]["config"]["sensor_height"]
    r = client.detect(path, sensor_height=model_height + 0.5)
    assert r.input.sensor_height == model_height + 0.5
    assert r.input.transform[2][3] == pytest.approx(0.5)
    e = np.eye(4)
    c, s = math.cos(0.2), math.sin(0.2)
    e[:2, :2] = [[c, -s], [s, c]]
    np.savetxt(tmp_path / "e.txt", e)
    for given in (e, tmp_path / "e.txt", str(tmp_path / "e.txt")):
        r = client.detect(path, extrinsic=given)
        np.testing.assert_allclose(r.input.transform, e, atol=1e-15)
    with pytest.raises(Yolo3DHTTPError) as err:  # both: the server's 422
        client.detect(path, sensor_height=2.0, extrinsic=e)
    assert err.value.status == 422 and "not both" in err.value.detail


def test_what_cannot_be_sent_is_refused_before_sending(client, files, tmp_path):
    with pytest.raises(ValueError, match="point_dims is for the float32 rows of a .bin"):
        client.detect(files["pcd-binary"], point_dims=5)
    with pytest.raises(ValueError, match="input_format must be one of"):
        client.detect(files["pcd-binary"], input_format="las")
    with pytest.raises(ValueError, match="an array is sent as float32 rows"):
        client.detect(np.zeros((4, 4), np.float32), input_format="pcd")
    with pytest.raises(ValueError, match="not a rotation"):
        client.detect(files["npy"], extrinsic=np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(FileNotFoundError, match="no extrinsic file"):
        client.detect(files["npy"], extrinsic=tmp_path / "missing.txt")


# ---- `yolo3d detect` ------------------------------------------------------------------------

def _yolo3d_detect(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "yolo3d.cli", "detect", *argv], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_the_command_reads_every_format_by_its_suffix(server_url, files, bin_path, from_bin):
    """One `yolo3d detect` process over the .bin and all seven files, the .npy among them (it
    used to be read as float32 rows, header and all)."""
    paths = [bin_path, *files.values()]
    r = _yolo3d_detect(*map(str, paths), "--url", server_url, "--format", "json",
                       "--score-threshold", str(LOW), "--concurrency", "2")
    assert r.returncode == 0, r.stderr
    answers = json.loads(r.stdout)
    assert [a["file"] for a in answers] == [str(p) for p in paths]
    for path, a in zip(paths, answers):
        _same(a["detections"], from_bin.detections)
        assert a["input"]["format"] == (path.suffix[1:] if path != bin_path else "bin")
    assert r.stderr == ""  # no warnings: every file has its intensity


def test_the_table_says_how_a_file_was_read_and_warns(server_url, files, frame, tmp_path, capsys):
    status, out, err = _detect(capsys, str(files["pcd-binary_compressed"]), "--url", server_url,
                               "--sensor-height", "2.0")
    assert status == 0, err
    line = out.strip().splitlines()[-1]
    assert line.startswith("  input .pcd binary_compressed: x, y, z from x, y, z; "
                           "reflectance intensity / 255 (auto)"), line
    assert "sensor height 2 m: z +0.27 m" in line
    xyz = write_pcd({k: frame[:, i].copy() for i, k in enumerate("xyz")}, tmp_path / "xyz.pcd",
                    "binary")
    status, out, err = _detect(capsys, str(xyz), "--url", server_url)
    assert status == 0
    assert err.startswith(f"yolo3d detect: warning: {xyz}: no reflectance field")
    assert "reflectance none (0)" in out


def test_show_draws_a_pcd_in_the_frame_of_its_boxes(server_url, files, tmp_path, capsys):
    e = tmp_path / "e.txt"
    np.savetxt(e, np.eye(4))
    status, out, err = _detect(capsys, str(files["pcd-binary"]), "--url", server_url, "--show",
                               str(tmp_path / "bev.png"), "--extrinsic", str(e),
                               "--reflectance-scale", "255", "--input-format", "pcd")
    assert status == 0, err
    png = (tmp_path / "bev.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    assert "extrinsic applied" in out and "/ 255;" in out


def test_bad_files_and_options_are_one_line_and_status_2(server_url, files, tmp_path, capsys):
    truncated = tmp_path / "cut.pcd"
    truncated.write_bytes(files["pcd-binary"].read_bytes()[:-100])
    scaled = tmp_path / "scale.txt"
    np.savetxt(scaled, np.diag([2.0, 2.0, 2.0, 1.0]))
    eye = tmp_path / "eye.txt"
    np.savetxt(eye, np.eye(4))
    cases = [
        ([str(truncated)],
         f"{truncated}: the server refused the request (HTTP 400): truncated PCD"),
        ([str(files["npy"]), "--input-format", "bin"], "(HTTP 415)"),
        ([str(files["pcd-ascii"]), "--point-dims", "5"], "point_dims"),
        ([str(files["npy"]), "--extrinsic", str(scaled)], "not a rotation"),
        ([str(files["npy"]), "--extrinsic", str(tmp_path / "none.txt")], "no extrinsic file"),
        ([str(files["npy"]), "--extrinsic", str(eye), "--sensor-height", "2"], "not both"),
        ([str(files["npy"]), "--sensor-height", "-3"], "sensor_height"),
    ]
    for argv, needle in cases:
        status, out, err = _detect(capsys, *argv, "--url", server_url)
        assert status == 2, (argv, err)
        assert err.startswith("yolo3d detect: error: ") and needle in err, (argv, err)
        assert len(err.strip().splitlines()) == 1 and out == ""
    # A bad --reflectance-scale is the parser's usage error.
    r = _yolo3d_detect(str(files["npy"]), "--url", server_url, "--reflectance-scale", "lots")
    assert r.returncode == 2 and "reflectance_scale must be 'auto' or a number" in r.stderr
