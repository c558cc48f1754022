"""POST /v1/detect with PCD, PLY, .npy and .npz bodies, on the session's real `yolo3d serve`:
a real KITTI frame written in each format (by pypcd4, plyfile and numpy, intensity on 0..255)
gives the detections of its .bin; the format comes from the Content-Type, the multipart part's
type or file name, or `format=`; the reflectance scale, the sensor's height or extrinsic are
applied and echoed in `input`; every bad file is a 4xx with its reason, never a 500."""
from __future__ import annotations

import math

import httpx
import numpy as np
import pytest

from tests.clouds import (KINDS, bad_files, kitti_points, npy_bytes, on_255, write_cloud,
                          write_pcd)
from tests.server.test_app import _ok, _refused
from yolo3d import pointcloud, sensor_frame
from yolo3d.server.pipeline import Pipeline

LOW = 0.05  # dozens of detections of all three classes: no comparison passes by being empty
OCTET = {"content-type": "application/octet-stream"}
TIMEOUT = httpx.Timeout(120.0)
STATUSES: list[int] = []


@pytest.fixture(scope="module")
def client(server_url):
    with httpx.Client(base_url=server_url, timeout=TIMEOUT,
                      event_hooks={"response": [lambda r: STATUSES.append(r.status_code)]}) as c:
        yield c


@pytest.fixture(scope="module")
def pipeline() -> Pipeline:
    """What the server runs (the shipped bundle on the CPU EP), in-process."""
    return Pipeline(provider="cpu")


@pytest.fixture(scope="module")
def frame(kitti_root) -> np.ndarray:
    return kitti_points(kitti_root / "training" / "velodyne" / "000001.bin")


@pytest.fixture(scope="module")
def files(frame_clouds) -> dict:
    return frame_clouds


@pytest.fixture(scope="module")
def from_bin(client, frame) -> dict:
    """The answer for the frame's .bin, which every other format must give."""
    return _ok(client.post("/v1/detect", params={"score_threshold": LOW}, content=frame.tobytes(),
                           headers=OCTET))


def _media(kind: str) -> dict:
    return {"content-type": pointcloud.MEDIA_TYPES[kind.split("-")[0]]}


def _same(got: list[dict], want: list[dict], atol: float = 1e-6) -> None:
    """The same detections in the same order: classes, and scores and boxes to atol."""
    assert [d["class"] for d in got] == [d["class"] for d in want]
    keys = ("score", "x", "y", "z", "l", "w", "h", "yaw")
    np.testing.assert_allclose([[d[k] for k in keys] for d in got],
                               [[d[k] for k in keys] for d in want], rtol=0, atol=atol)


def _pipeline_answer(pipeline: Pipeline, points: np.ndarray) -> list[dict]:
    det = pipeline.detect(points, score_threshold=LOW).detections
    return [{"class": pipeline.config.classes[c], "score": float(s),
             **dict(zip(("x", "y", "z", "l", "w", "h", "yaw"), map(float, b)))}
            for c, s, b in zip(det.classes, det.scores, det.boxes)]


def _matched(got: list[dict], want: list[dict], metres: float = 0.2) -> float:
    """The share of `want`'s detections that `got` has too: same class, centre within metres."""
    hits = sum(any(g["class"] == w["class"] and math.dist((g["x"], g["y"], g["z"]),
                                                          (w["x"], w["y"], w["z"])) < metres
                   for g in got) for w in want)
    return hits / len(want)


# ---- every format, every way of naming it ----------------------------------------------------

def test_every_format_gives_the_detections_of_the_bin(client, files, from_bin, frame, pipeline):
    assert len(from_bin["detections"]) >= 10
    _same(from_bin["detections"], _pipeline_answer(pipeline, frame))
    assert from_bin["input"] == {"format": "bin", "fields": list(pointcloud.COLUMNS[:3]),
                                 "reflectance_field": "column 3", "reflectance_scale": 1.0,
                                 "reflectance_scale_auto": True, "points_dropped": 0,
                                 "warnings": []}
    for kind, path in files.items():
        body = _ok(client.post("/v1/detect", params={"score_threshold": LOW},
                               content=path.read_bytes(), headers=_media(kind)))
        _same(body["detections"], from_bin["detections"])
        assert body["points"] == from_bin["points"] and body["voxels"] == from_bin["voxels"]
        fmt = kind.split("-")[0]
        named = fmt in ("pcd", "ply")
        want = {"format": fmt, "fields": ["x", "y", "z"] if named else list(pointcloud.COLUMNS[:3]),
                "reflectance_field": "intensity" if named else "column 3",
                "reflectance_scale": 255.0, "reflectance_scale_auto": True, "points_dropped": 0,
                "warnings": []}
        if KINDS[kind][1]:
            want["encoding"] = KINDS[kind][1]
        assert body["input"] == want, kind


def test_the_format_from_a_multipart_part_or_the_format_parameter(client, files, from_bin, frame,
                                                                  kitti_root):
    calib_text = (kitti_root / "training" / "calib" / "000001.txt").read_text()
    for kind in ("pcd-binary_compressed", "ply-binary", "npz"):
        data = files[kind].read_bytes()
        # As curl -F points=@frame.pcd sends it: octet-stream, and the file's name.
        by_name = {"points": (files[kind].name, data, "application/octet-stream")}
        body = _ok(client.post("/v1/detect", params={"score_threshold": LOW}, files=by_name))
        _same(body["detections"], from_bin["detections"])
        assert body["input"]["format"] == kind.split("-")[0]
        # A typed part (the SDK's) beside a calib: the camera boxes of the .bin's.
        typed = {"points": ("cloud", data, _media(kind)["content-type"]),
                 "calib": ("calib.txt", calib_text.encode(), "text/plain")}
        with_calib = _ok(client.post("/v1/detect", params={"score_threshold": LOW}, files=typed))
        bin_calib = _ok(client.post("/v1/detect", params={"score_threshold": LOW}, files={
            "points": ("f.bin", frame.tobytes(), "application/octet-stream"),
            "calib": ("calib.txt", calib_text.encode(), "text/plain")}))
        assert [d["camera"]["kitti_line"] for d in with_calib["detections"]] == \
            [d["camera"]["kitti_line"] for d in bin_calib["detections"]]
        # An octet-stream body with format=: for clients that cannot set a type.
        body = _ok(client.post("/v1/detect", params={"score_threshold": LOW,
                                                     "format": kind.split("-")[0]},
                               content=data, headers=OCTET))
        _same(body["detections"], from_bin["detections"])


def test_a_npy_sent_as_a_bin_is_refused_not_read_as_garbage(client, files, from_bin):
    """Before the formats, a .npy body was read as float32 rows: its 128-byte header became
    points. Now its signature tells it apart: 415 naming the right type, which then works."""
    data = files["npy"].read_bytes()
    assert len(data) % 16 == 0  # whole "rows": the old parser took it
    _refused(client.post("/v1/detect", content=data, headers=OCTET), 415,
             "start as a .npy file does", "application/x-npy", "format=npy")
    for kind in ("pcd-binary", "ply-ascii", "npz"):
        _refused(client.post("/v1/detect", content=files[kind].read_bytes(), headers=OCTET),
                 415, pointcloud.MEDIA_TYPES[kind.split("-")[0]])
    body = _ok(client.post("/v1/detect", params={"score_threshold": LOW}, content=data,
                           headers={"content-type": "application/x-npy"}))
    _same(body["detections"], from_bin["detections"])


# ---- reflectance, NaN rows, the sensor's frame ---------------------------------------------

def test_the_reflectance_scale_auto_and_explicit(client, files, from_bin, frame):
    pcd = files["pcd-binary"].read_bytes()
    same = _ok(client.post("/v1/detect", params={"score_threshold": LOW, "reflectance_scale": 255},
                           content=pcd, headers=_media("pcd")))
    _same(same["detections"], from_bin["detections"])
    assert same["input"]["reflectance_scale"] == 255 and not same["input"]["reflectance_scale_auto"]
    kept = _ok(client.post("/v1/detect", params={"score_threshold": LOW, "reflectance_scale": 1},
                           content=pcd, headers=_media("pcd")))
    assert kept["input"]["reflectance_scale"] == 1.0 and "0..1" in kept["input"]["warnings"][0]
    assert kept["detections"] != from_bin["detections"]  # the scale matters to the model
    # A .bin on 0..255 (an array from a driver): auto divides it too.
    body = _ok(client.post("/v1/detect", params={"score_threshold": LOW},
                           content=on_255(frame).tobytes(), headers=OCTET))
    _same(body["detections"], from_bin["detections"])
    assert body["input"]["reflectance_scale"] == 255.0 and body["input"]["reflectance_scale_auto"]


def test_a_nan_padded_organised_pcd_keeps_its_valid_points(client, frame, from_bin, tmp_path):
    height, width = 64, int(len(frame) * 1.1) // 64
    slots = np.sort(np.random.default_rng(5).choice(width * height, len(frame), replace=False))
    grid = np.full((width * height, 4), np.nan, np.float32)
    grid[slots] = on_255(frame)
    path = write_pcd({k: grid[:, i].copy() for i, k in enumerate(("x", "y", "z", "intensity"))},
                     tmp_path / "organised.pcd", "binary_compressed", width=width, height=height)
    body = _ok(client.post("/v1/detect", params={"score_threshold": LOW},
                           content=path.read_bytes(), headers=_media("pcd")))
    _same(body["detections"], from_bin["detections"])
    pad = width * height - len(frame)
    assert body["input"]["points_dropped"] == pad
    assert body["points"] == {"received": width * height, "kept": from_bin["points"]["kept"],
                              "dropped_invalid": pad}


def test_a_cloud_without_intensity_is_read_with_zeros_and_says_so(client, frame, tmp_path):
    path = write_pcd({k: frame[:, i].copy() for i, k in enumerate("xyz")}, tmp_path / "xyz.pcd",
                     "binary")
    body = _ok(client.post("/v1/detect", content=path.read_bytes(), headers=_media("pcd")))
    assert "reflectance_field" not in body["input"] and body["input"]["reflectance_scale"] == 1.0
    assert "no reflectance field" in body["input"]["warnings"][0]
    assert body["points"]["received"] == len(frame)


def test_a_higher_sensor_is_brought_down_to_kittis_frame(client, frame, pipeline, tmp_path):
    """The frame as a sensor 2.3 m above the road sees it (every z 0.57 m lower), as a PCD:
    with sensor_height=2.3 the server moves it back and finds the frame's confident objects.
    The answer is the pipeline's on the moved points. (Without it, what is found depends on
    the model: one that levels the ground, as the shipped one does, finds much of it anyway.)"""
    high = on_255(frame)
    high[:, 2] = (frame[:, 2].astype(np.float64) - (2.3 - pipeline.config.sensor_height))
    path = write_cloud(high, tmp_path / "high.pcd", "pcd-binary_compressed")
    original = [d for d in _pipeline_answer(pipeline, frame) if d["score"] >= 0.3]
    assert len(original) >= 3
    body = _ok(client.post("/v1/detect", params={"score_threshold": LOW, "sensor_height": 2.3},
                           content=path.read_bytes(), headers=_media("pcd")))
    transform = sensor_frame.sensor_transform(2.3, None, pipeline.config.sensor_height)
    assert body["input"]["sensor_height"] == 2.3
    assert body["input"]["transform"] == transform.tolist()
    read, _ = pointcloud.read_cloud(path)
    _same(body["detections"], _pipeline_answer(pipeline, sensor_frame.apply_transform(read,
                                                                                     transform)))
    assert _matched(body["detections"], original) >= 0.9
    raw = _ok(client.post("/v1/detect", params={"score_threshold": LOW}, content=path.read_bytes(),
                          headers=_media("pcd")))
    assert "transform" not in raw["input"]
    _same(raw["detections"], _pipeline_answer(pipeline, read))


def test_an_extrinsic_turns_a_rotated_sensor_into_kittis_frame(client, frame, pipeline, tmp_path):
    """The frame seen by a sensor turned 0.4 rad and moved (points p_s = R^T (p - t)), as a PLY;
    with that extrinsic the server puts them back."""
    c, s = math.cos(0.4), math.sin(0.4)
    e = np.array([[c, -s, 0, 0.5], [s, c, 0, -0.3], [0, 0, 1, 0.25], [0, 0, 0, 1]])
    turned = on_255(frame)
    turned[:, :3] = (frame[:, :3].astype(np.float64) - e[:3, 3]) @ e[:3, :3]
    path = write_cloud(turned, tmp_path / "turned.ply", "ply-binary")
    original = [d for d in _pipeline_answer(pipeline, frame) if d["score"] >= 0.5]
    body = _ok(client.post("/v1/detect", params={"score_threshold": LOW,
                                                 "extrinsic": sensor_frame.format_extrinsic(e)},
                           content=path.read_bytes(), headers=_media("ply")))
    assert body["input"]["transform"] == e.tolist() and "sensor_height" not in body["input"]
    read, _ = pointcloud.read_cloud(path)
    _same(body["detections"], _pipeline_answer(pipeline, sensor_frame.apply_transform(read, e)))
    assert _matched(body["detections"], original) >= 0.9
    raw = _ok(client.post("/v1/detect", params={"score_threshold": LOW},
                          content=path.read_bytes(), headers=_media("ply")))
    assert _matched(raw["detections"], original) < 0.6


# ---- bad files and bad options: a 4xx that says why ---------------------------------------

def test_every_bad_file_is_a_400_with_its_reason(client, frame, tmp_path):
    small = on_255(frame[::3000][:40])
    cases = bad_files(small, tmp_path)
    for case, fmt, data, words in cases:
        media = pointcloud.MEDIA_TYPES[fmt]
        r = client.post("/v1/detect", content=data, headers={"content-type": media})
        assert r.status_code == 400, (case, r.status_code, r.text)
        _refused(r, 400, *words)
    assert len(cases) > 25


def test_header_claims_over_the_limit_are_413(client, frame, tmp_path):
    small = on_255(frame[:40])
    limit = 2_000_000  # the session server's max_points (the default)
    over = limit + 1
    pcd = write_cloud(small, tmp_path / "s.pcd", "pcd-binary").read_bytes().replace(
        b"POINTS 40", b"POINTS %d" % over)
    ply = write_cloud(small, tmp_path / "s.ply", "ply-binary").read_bytes().replace(
        b"element vertex 40", b"element vertex %d" % over)
    npy = npy_bytes(small).replace(b"(40, 4)", b"(%d, 4)" % over)
    for fmt, data in (("pcd", pcd), ("ply", ply), ("npy", npy)):
        _refused(client.post("/v1/detect", content=data,
                             headers={"content-type": pointcloud.MEDIA_TYPES[fmt]}), 413,
                 f"{over} points is over the limit of {limit}")


@pytest.mark.parametrize("case, params, media, status, words", [
    ("point_dims with a pcd", {"point_dims": 5}, "application/x-pcd", 422, ["point_dims", ".pcd"]),
    ("format and type disagree", {"format": "ply"}, "application/x-pcd", 415,
     ["format=ply", "application/x-pcd"]),
    ("unknown format", {"format": "las"}, "application/x-pcd", 422, ["format"]),
    ("reflectance_scale=abc", {"reflectance_scale": "abc"}, "application/x-pcd", 422,
     ["reflectance_scale", "'auto'"]),
    ("reflectance_scale=0", {"reflectance_scale": 0}, "application/x-pcd", 422,
     ["reflectance_scale"]),
    ("sensor_height=-1", {"sensor_height": -1}, "application/x-pcd", 422, ["sensor_height"]),
    ("sensor_height and extrinsic", {"sensor_height": 2, "extrinsic": ",".join(
        str(v) for v in np.eye(4).ravel())}, "application/x-pcd", 422, ["not both"]),
    ("extrinsic of 15 numbers", {"extrinsic": ",".join(["0"] * 15)}, "application/x-pcd", 422,
     ["16 numbers"]),
    ("extrinsic that scales", {"extrinsic": ",".join(
        str(v) for v in np.diag([2.0, 2.0, 2.0, 1.0]).ravel())}, "application/x-pcd", 422,
     ["not a rotation"]),
    ("extrinsic of words", {"extrinsic": "rotate left"}, "application/x-pcd", 422,
     ["16 numbers"]),
    ("a type that is no format", {}, "application/x-las", 415, ["application/x-pcd",
                                                                 "application/x-npz"]),
])
def test_bad_options_are_4xx_with_a_sentence(client, files, case, params, media, status, words):
    r = client.post("/v1/detect", params=params, content=files["pcd-binary"].read_bytes(),
                    headers={"content-type": media})
    _refused(r, status, *words)


def test_the_schema_documents_the_formats_and_options(client):
    detect = client.get("/openapi.json").json()["paths"]["/v1/detect"]["post"]
    assert set(detect["requestBody"]["content"]) == {*pointcloud.MEDIA_TYPES.values(),
                                                     "multipart/form-data"}
    params = {p["name"] for p in detect["parameters"]}
    assert {"format", "reflectance_scale", "sensor_height", "extrinsic"} <= params


def test_no_request_here_got_a_5xx():
    assert STATUSES and not [s for s in STATUSES if s >= 500], STATUSES
