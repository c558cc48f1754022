"""The HTTP service end to end: real `yolo3d serve` processes (tests/serving.py) on the shipped
bundle, real KITTI frames, httpx and raw sockets for the requests.

Every answer is compared with a real component run here, in-process: `server.pipeline.Pipeline`
on the same bundle and runtime (the same machine runs the same graphs, so the detections agree to
float64 round-off), `model.geometry` for corners and camera boxes, `model.kitti` for the result
lines, the bundle's own model.json for /v1/model. No answer is hard-coded and nothing is timed.

Servers, one per settings combination, each started once:
    server_url (session, tests/conftest.py)  defaults, CPU EP: the main paths and bad input
    guarded                                  API key, one inference at a time and no queue
    limited                                  small point / byte caps and a short upload deadline
    (one more for SIGTERM, which it ends; the corrupt bundle never gets as far as serving)
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import REPO, SAMPLE_IDS
from tests.serving import free_port, read_answer, serve, wait_ready
from yolo3d.model import geometry, kitti
from yolo3d.model.config import Config
from yolo3d.model.nms import Detections
from yolo3d.model.results import detections_to_labels
from yolo3d.server.bundle import DEFAULT_BUNDLE, sha256
from yolo3d.server.pipeline import Pipeline, PipelineResult
from yolo3d.server.settings import Settings

OCTET = {"content-type": "application/octet-stream"}
KEY = "secret"
AUTH = {"authorization": f"Bearer {KEY}"}
# Low enough that every frame has dozens of detections of all three classes (the default, the
# model's 0.5, leaves frame 000000 with none), so a comparison cannot pass by being empty.
LOW = 0.05
TIMEOUT = httpx.Timeout(120.0)
STAGES = {"parse", "voxelize", "vfe", "3dnet", "decode_nms", "total"}

STATUSES: list[int] = []  # every HTTP status this module received, for the no-500 check
SERVERS: list[str] = []  # every server still up at the end, for the no-500 check


def _record(response: httpx.Response) -> None:
    STATUSES.append(response.status_code)


def _client(url: str) -> httpx.Client:
    return httpx.Client(base_url=url, timeout=TIMEOUT, event_hooks={"response": [_record]})


# ---- fixtures ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pipeline() -> Pipeline:
    """What every server here runs: the shipped bundle on the CPU EP, in-process."""
    return Pipeline(provider="cpu")


class Frame:
    def __init__(self, root: Path, frame_id: str):
        paths = kitti.FramePaths(root, frame_id)
        self.id = frame_id
        self.bin = Path(paths.velodyne).read_bytes()
        self.points = kitti.read_velodyne(paths.velodyne)
        self.calib_text = Path(paths.calib).read_text()
        self.calib = kitti.parse_calib(self.calib_text)
        self.image_size = kitti.png_size(paths.image)


@pytest.fixture(scope="module")
def frames(kitti_root) -> dict[str, Frame]:
    return {f: Frame(kitti_root, f) for f in SAMPLE_IDS}


@pytest.fixture(scope="module")
def client(server_url):
    SERVERS.append(server_url)
    with _client(server_url) as c:
        yield c


@pytest.fixture(scope="module")
def guarded():
    env = {"YOLO3D_PROVIDER": "cpu", "YOLO3D_API_KEY": KEY, "YOLO3D_MAX_CONCURRENT": "1",
           "YOLO3D_MAX_QUEUE": "0", "YOLO3D_RETRY_AFTER_S": "2"}
    with serve(env=env) as url:
        SERVERS.append(url)
        yield url


LIMIT_POINTS = 20_000
LIMIT_BYTES = 1_000_000  # a KITTI frame is about 1.9 MB
BODY_TIMEOUT_S = 2


@pytest.fixture(scope="module")
def limited():
    env = {"YOLO3D_PROVIDER": "cpu", "YOLO3D_MAX_POINTS": str(LIMIT_POINTS),
           "YOLO3D_MAX_BODY_BYTES": str(LIMIT_BYTES), "YOLO3D_BODY_TIMEOUT_S": str(BODY_TIMEOUT_S)}
    with serve(env=env) as url:
        SERVERS.append(url)
        yield url


# ---- helpers -------------------------------------------------------------------------------

def _ok(r: httpx.Response) -> dict:
    assert r.status_code == 200, (r.status_code, r.text)
    return r.json()


def _refused(r: httpx.Response, status: int, *words: str) -> str:
    """The answer is `status` with a sentence in `detail` that contains each of `words`."""
    assert r.status_code == status, (r.status_code, r.text)
    detail = r.json()["detail"]
    assert isinstance(detail, str) and detail, r.text
    for w in words:
        assert w.lower() in detail.lower(), (w, detail)
    return detail


def _same_detections(got: list[dict], want: PipelineResult, pipeline: Pipeline) -> None:
    """The server's detections are the pipeline's, in the same order, to 1e-6."""
    det = want.detections
    assert len(got) == len(det), ([d["class"] for d in got], len(det))
    for d, box, score, cls in zip(got, det.boxes, det.scores, det.classes):
        assert d["class"] == pipeline.config.classes[cls]
        assert abs(d["score"] - score) <= 1e-6
        np.testing.assert_allclose([d[k] for k in ("x", "y", "z", "l", "w", "h", "yaw")], box,
                                   rtol=0, atol=1e-6)


def _as_detections(got: list[dict], pipeline: Pipeline) -> Detections:
    """The answer's detections (D) -> Detections: boxes (D, 7), scores (D,), classes (D,)."""
    boxes = [[d[k] for k in ("x", "y", "z", "l", "w", "h", "yaw")] for d in got]
    return Detections(np.array(boxes), np.array([d["score"] for d in got]),
                      np.array([pipeline.config.classes.index(d["class"]) for d in got]))


def _multipart(points: bytes, calib: str | None = None) -> dict:
    files = {"points": ("frame.bin", points, "application/octet-stream")}
    if calib is not None:
        files["calib"] = ("calib.txt", calib.encode(), "text/plain")
    return files


def _raw_http(url: str, head: bytes, body: bytes = b"", timeout: float = 60.0) -> tuple[int, bytes]:
    """Send `head` (request line + headers) and `body` on a fresh socket, read the answer until
    the server has sent its whole body or closed -> (status, raw answer)."""
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=timeout) as s:
        s.sendall(head + body)
        answer = read_answer(s)
    status = int(answer.split(b" ", 2)[1])
    STATUSES.append(status)
    return status, answer


def _metric(text: str, name: str, **labels) -> float:
    """The value of one sample of the Prometheus text (0 when absent: counters start at 0)."""
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    pattern = "^" + re.escape(name) + (r"\{" + re.escape(want) + r"\}" if labels else "") + r" (\S+)$"
    m = re.search(pattern, text, re.M)
    return float(m.group(1)) if m else 0.0


# ---- the main paths ------------------------------------------------------------------------

def test_raw_and_multipart_match_the_pipeline(client, frames, pipeline):
    assert pipeline.bundle.preset == "fast"  # the shipped default
    for f in frames.values():
        want = pipeline.detect(f.points, score_threshold=LOW)
        assert len(want.detections) >= 10  # a real comparison, not two empty lists
        for how in ("raw", "multipart"):
            if how == "raw":
                r = client.post("/v1/detect", params={"score_threshold": LOW}, content=f.bin,
                                headers=OCTET)
            else:
                r = client.post("/v1/detect", params={"score_threshold": LOW},
                                files=_multipart(f.bin))
            body = _ok(r)
            _same_detections(body["detections"], want, pipeline)
            assert body["points"] == {"received": len(f.points), "kept": want.voxels.points_kept,
                                      "dropped_invalid": 0}
            assert body["voxels"] == len(want.voxels.coords)
            assert set(body["timings_ms"]) == STAGES
            assert all(v >= 0 for v in body["timings_ms"].values())
            assert body["model"] == {"name": pipeline.bundle.name,
                                     "preset": pipeline.config.preset,
                                     "hash": pipeline.bundle.hash, "runtime": pipeline.runtime}
            assert all("camera" not in d and "corners" not in d for d in body["detections"])


def test_default_threshold_is_the_models(client, frames, pipeline):
    f = frames["000001"]
    want = pipeline.detect(f.points)  # the manifest's score threshold
    body = _ok(client.post("/v1/detect", content=f.bin, headers=OCTET))
    assert len(want.detections) > 0
    _same_detections(body["detections"], want, pipeline)
    assert all(d["score"] >= pipeline.config.score_threshold for d in body["detections"])


def test_calib_gives_camera_boxes_and_kitti_lines(client, frames, pipeline):
    in_image = 0
    for f in frames.values():
        width, height = f.image_size
        r = client.post("/v1/detect", files=_multipart(f.bin, f.calib_text),
                        params={"score_threshold": LOW, "image_width": width,
                                "image_height": height})
        dets = _ok(r)["detections"]
        want = pipeline.detect(f.points, score_threshold=LOW)
        _same_detections(dets, want, pipeline)
        # To the bit, the camera frame is detections_to_labels (what `yolo3d predict` writes) of
        # the answer's own LiDAR boxes: JSON carries float64 exactly.
        exact = detections_to_labels(_as_detections(dets, pipeline), pipeline.config, f.calib,
                                     (width, height))
        lines = kitti.format_labels(exact).splitlines()
        assert [d["camera"] for d in dets] == [
            {"bbox": exact.bbox[i].tolist(), "location": exact.location[i].tolist(),
             "dimensions": exact.dimensions[i].tolist(), "rotation_y": float(exact.rotation_y[i]),
             "alpha": float(exact.alpha[i]), "truncated": float(exact.truncated[i]),
             "kitti_line": lines[i]} for i in range(len(exact))]
        det = want.detections  # the camera boxes of the pipeline's own boxes, computed here
        location, dimensions, rotation_y = geometry.lidar_to_camera_boxes(det.boxes, f.calib)
        labels = geometry.lidar_boxes_to_labels(
            det.boxes, [pipeline.config.classes[c] for c in det.classes], det.scores, f.calib,
            (width, height))
        for i, d in enumerate(dets):
            cam = d["camera"]
            np.testing.assert_allclose(cam["location"], location[i], rtol=0, atol=1e-6)
            np.testing.assert_allclose(cam["dimensions"], dimensions[i], rtol=0, atol=1e-6)
            assert abs(cam["rotation_y"] - rotation_y[i]) <= 1e-6
            np.testing.assert_allclose(cam["bbox"], labels.bbox[i], rtol=0, atol=1e-6)
            assert abs(cam["alpha"] - labels.alpha[i]) <= 1e-6
            assert abs(cam["truncated"] - labels.truncated[i]) <= 1e-6
            line = kitti.parse_labels(cam["kitti_line"], "kitti_line")
            assert len(line) == 1 and line.type[0] == d["class"]
            # The result file's fixed 2 decimals (4 for the score).
            np.testing.assert_allclose(line.location[0], location[i], rtol=0, atol=0.005 + 1e-9)
            np.testing.assert_allclose(line.dimensions[0], dimensions[i], rtol=0, atol=0.005 + 1e-9)
            assert abs(line.score[0] - d["score"]) <= 0.00005 + 1e-12
            in_image += cam["bbox"][2] > cam["bbox"][0]
    assert in_image > 0  # some boxes project into the image: the 2D path is exercised


def test_score_threshold_higher_gives_a_subset(client, frames, pipeline):
    f = frames["000002"]
    low = _ok(client.post("/v1/detect", params={"score_threshold": LOW}, content=f.bin,
                          headers=OCTET))["detections"]
    t = float(np.median([d["score"] for d in low]))
    high = _ok(client.post("/v1/detect", params={"score_threshold": t}, content=f.bin,
                           headers=OCTET))["detections"]
    assert 0 < len(high) < len(low)
    assert high == [d for d in low if d["score"] >= t]
    _same_detections(high, pipeline.detect(f.points, score_threshold=t), pipeline)


def test_classes_filter(client, frames, pipeline):
    f = frames["000001"]
    everything = _ok(client.post("/v1/detect", params={"score_threshold": LOW}, content=f.bin,
                                 headers=OCTET))["detections"]
    assert len(Counter(d["class"] for d in everything)) == 3
    for classes in (("Car",), ("Pedestrian", "Cyclist")):
        r = client.post("/v1/detect", params={"score_threshold": LOW, "classes": ",".join(classes)},
                        content=f.bin, headers=OCTET)
        got = _ok(r)["detections"]
        assert got and {d["class"] for d in got} <= set(classes)
        assert got == [d for d in everything if d["class"] in classes]  # the NMS is per class
        _same_detections(got, pipeline.detect(f.points, score_threshold=LOW, classes=classes),
                         pipeline)


def test_unknown_class_is_422(client, frames):
    r = client.post("/v1/detect", params={"classes": "Car,Truck"}, content=frames["000000"].bin,
                    headers=OCTET)
    _refused(r, 422, "Truck", "Car, Pedestrian, Cyclist")


def test_max_detections(client, frames, pipeline):
    f = frames["000000"]
    r = client.post("/v1/detect", params={"score_threshold": LOW, "max_detections": 3},
                    content=f.bin, headers=OCTET)
    got = _ok(r)["detections"]
    want = pipeline.detect(f.points, score_threshold=LOW, max_detections=3)
    assert len(got) == 3
    _same_detections(got, want, pipeline)
    everything = _ok(client.post("/v1/detect", params={"score_threshold": LOW}, content=f.bin,
                                 headers=OCTET))["detections"]
    assert len(everything) > 3 and got == everything[:3]  # the best three


def test_corners(client, frames, pipeline):
    f = frames["000002"]
    r = client.post("/v1/detect", params={"score_threshold": LOW, "corners": "true"},
                    content=f.bin, headers=OCTET)
    dets = _ok(r)["detections"]
    want = pipeline.detect(f.points, score_threshold=LOW)
    _same_detections(dets, want, pipeline)
    corners = geometry.lidar_box_corners(want.detections.boxes)
    for d, c in zip(dets, corners):
        assert np.shape(d["corners"]) == (8, 3)
        np.testing.assert_allclose(d["corners"], c, rtol=0, atol=1e-6)


def test_point_dims_5_with_a_ring_column(client, frames, pipeline):
    f = frames["000001"]
    rng = np.random.default_rng(0)
    ring = rng.integers(0, 64, len(f.points)).astype(np.float32)
    five = np.c_[f.points, ring].astype("<f4")
    r = client.post("/v1/detect", params={"score_threshold": LOW, "point_dims": 5},
                    content=five.tobytes(), headers=OCTET)
    body = _ok(r)
    assert body["points"]["received"] == len(f.points)
    _same_detections(body["detections"], pipeline.detect(f.points, score_threshold=LOW), pipeline)


def test_reflectance_scale(client, frames, pipeline):
    f = frames["000000"]
    scaled = f.points.copy()
    scaled[:, 3] *= np.float32(255)
    assert scaled[:, 3].max() > 200  # really on the 0..255 scale now
    r = client.post("/v1/detect", params={"score_threshold": LOW, "reflectance_scale": 255},
                    content=scaled.astype("<f4").tobytes(), headers=OCTET)
    _same_detections(_ok(r)["detections"], pipeline.detect(f.points, score_threshold=LOW),
                     pipeline)


def test_nonfinite_rows_are_dropped_and_counted(client, frames, pipeline):
    f = frames["000001"]
    rng = np.random.default_rng(1)
    bad = np.tile(np.float32([10.0, 1.0, -1.0, 0.5]), (40, 1))
    for i, row in enumerate(bad):
        row[i % 4] = (np.nan, np.inf, -np.inf)[i % 3]
    pts = f.points.copy()
    for row in bad:  # scattered through the cloud
        at = rng.integers(0, len(pts) + 1)
        pts = np.insert(pts, at, row, axis=0)
    r = client.post("/v1/detect", params={"score_threshold": LOW}, content=pts.astype("<f4").tobytes(),
                    headers=OCTET)
    body = _ok(r)
    want = pipeline.detect(f.points, score_threshold=LOW)
    assert body["points"] == {"received": len(f.points) + len(bad),
                              "kept": want.voxels.points_kept, "dropped_invalid": len(bad)}
    _same_detections(body["detections"], want, pipeline)


def test_empty_body_and_out_of_range_cloud_have_no_boxes(client, frames):
    body = _ok(client.post("/v1/detect", content=b"", headers=OCTET))
    assert body["detections"] == [] and body["voxels"] == 0
    assert body["points"] == {"received": 0, "kept": 0, "dropped_invalid": 0}
    behind = frames["000001"].points.copy()
    behind[:, 0] = -np.abs(behind[:, 0]) - 1.0  # everything behind the sensor: x < 0
    body = _ok(client.post("/v1/detect", content=behind.tobytes(), headers=OCTET))
    assert body["detections"] == [] and body["voxels"] == 0
    assert body["points"] == {"received": len(behind), "kept": 0, "dropped_invalid": 0}


# ---- bad input: a precise 4xx, and nothing changes afterwards -------------------------------

def _bad_cases(frame: bytes) -> list:
    bad_calib = "P0: 1 2 3\nP1: nonsense\n"
    return [
        ("not whole rows", dict(content=frame[:-3], headers=OCTET), 400, ["not a whole number"]),
        ("5 columns asked of a 4-column file", dict(content=frame, headers=OCTET,
                                                    params={"point_dims": 5}), 400, ["point_dims=5"]),
        ("multipart, not whole rows", dict(files=_multipart(frame[:-5])), 400, ["not a whole"]),
        ("text/plain", dict(content=frame, headers={"content-type": "text/plain"}), 415,
         ["text/plain"]),
        ("application/json", dict(json={"points": [[1, 2, 3, 4]]}), 415, ["application/json"]),
        ("no content type", dict(content=frame), 415, ["none"]),
        ("score_threshold=2", dict(content=frame, headers=OCTET, params={"score_threshold": 2}),
         422, ["score_threshold"]),
        ("nms_iou=0", dict(content=frame, headers=OCTET, params={"nms_iou": 0}), 422, ["nms_iou"]),
        ("point_dims=3", dict(content=frame, headers=OCTET, params={"point_dims": 3}), 422,
         ["point_dims"]),
        ("max_detections=0", dict(content=frame, headers=OCTET, params={"max_detections": 0}), 422,
         ["max_detections"]),
        ("reflectance_scale=-1", dict(content=frame, headers=OCTET,
                                      params={"reflectance_scale": -1}), 422, ["reflectance_scale"]),
        ("score_threshold=abc", dict(content=frame, headers=OCTET,
                                     params={"score_threshold": "abc"}), 422, ["score_threshold"]),
        ("corners=maybe", dict(content=frame, headers=OCTET, params={"corners": "maybe"}), 422,
         ["corners"]),
        ("unknown class", dict(content=frame, headers=OCTET, params={"classes": "Bus"}), 422,
         ["Bus"]),
        ("multipart without points", dict(files={"calib": ("calib.txt", b"P0: 1\n")}), 400,
         ["points"]),
        ("multipart, points not a file", dict(files={"calib": ("c.txt", b"")},
                                              data={"points": "1 2 3 4"}), 400, ["points"]),
        ("multipart, malformed calib", dict(files=_multipart(frame, bad_calib)), 400, ["calib"]),
        ("multipart, a misspelt part", dict(files={**_multipart(frame),
                                                   "calb": ("calib.txt", b"P0: 1\n")}), 400,
         ["unknown part 'calb'"]),
        ("multipart, broken body", dict(content=b"--x\r\nnot a part",
                                        headers={"content-type": "multipart/form-data; boundary=y"}),
         400, ["multipart"]),
        ("multipart without a boundary", dict(content=frame,
                                              headers={"content-type": "multipart/form-data"}),
         400, ["boundary"]),
    ]


BAD_NAMES = [c[0] for c in _bad_cases(b"")]


@pytest.mark.parametrize("case", BAD_NAMES)
def test_bad_input_is_a_precise_4xx_and_changes_nothing(case, client, frames, pipeline):
    f = frames["000002"]
    _, kwargs, status, words = next(c for c in _bad_cases(f.bin) if c[0] == case)
    _refused(client.post("/v1/detect", **kwargs), status, *words)
    # The next good request is served as if nothing had happened.
    body = _ok(client.post("/v1/detect", params={"score_threshold": LOW}, content=f.bin,
                           headers=OCTET))
    _same_detections(body["detections"], pipeline.detect(f.points, score_threshold=LOW), pipeline)


# ---- the other endpoints -------------------------------------------------------------------

def test_model_endpoint(client, pipeline):
    info = _ok(client.get("/v1/model"))
    manifest = json.loads((DEFAULT_BUNDLE / "model.json").read_text())
    assert info["manifest"] == manifest
    assert Config.from_dict(info["manifest"]["config"]) == pipeline.config
    for precision, graphs in info["manifest"]["graphs"].items():
        for graph in ("vfe", "3dnet"):
            entry = graphs[graph]
            assert entry["sha256"] == sha256(DEFAULT_BUNDLE / entry["file"])
    assert info["manifest"]["input"]["point_dims"] == 4
    assert info["manifest"]["input"]["columns"] == ["x", "y", "z", "reflectance"]
    assert info["runtime"] == pipeline.runtime == "CPUExecutionProvider fp32"
    assert (info["name"], info["preset"], info["hash"]) == (pipeline.bundle.name, "fast",
                                                           pipeline.bundle.hash)
    assert info["classes"] == list(pipeline.config.classes)
    s = Settings()
    assert info["limits"] == {"max_points": s.max_points, "max_body_bytes": s.max_body_bytes,
                              "max_concurrent": s.max_concurrent, "max_queue": s.max_queue}


def test_health_ready_docs_openapi(client):
    assert _ok(client.get("/healthz")) == {"status": "ok"}
    ready = _ok(client.get("/readyz"))
    assert ready["status"] == "ready"
    docs = client.get("/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()
    schema = _ok(client.get("/openapi.json"))
    detect = schema["paths"]["/v1/detect"]["post"]
    assert set(detect["requestBody"]["content"]) == {
        "application/octet-stream", "application/x-pcd", "application/x-ply", "application/x-npy",
        "application/x-npz", "multipart/form-data"}
    params = {p["name"] for p in detect["parameters"]}
    assert {"score_threshold", "nms_iou", "classes", "max_detections", "point_dims",
            "reflectance_scale", "corners"} <= params
    assert {"/v1/model", "/healthz", "/readyz", "/metrics"} <= set(schema["paths"])


def test_metrics_count_what_was_asked(client, frames):
    before = client.get("/metrics").text
    f = frames["000000"]
    for _ in range(2):
        _ok(client.post("/v1/detect", content=f.bin, headers=OCTET))
    _refused(client.post("/v1/detect", content=f.bin, headers={"content-type": "text/plain"}), 415)
    _refused(client.post("/v1/detect", content=f.bin, headers=OCTET,
                         params={"nms_iou": 5}), 422)
    _refused(client.post("/v1/detect", content=f.bin[:-1], headers=OCTET), 400)
    after = client.get("/metrics").text
    assert after.startswith("# HELP yolo3d_requests_total")

    def delta(name, **labels):
        return _metric(after, name, **labels) - _metric(before, name, **labels)

    detect = {"endpoint": "/v1/detect"}
    assert delta("yolo3d_requests_total", **detect, status="200") == 2
    assert delta("yolo3d_requests_total", **detect, status="415") == 1
    assert delta("yolo3d_requests_total", **detect, status="422") == 1
    assert delta("yolo3d_requests_total", **detect, status="400") == 1
    assert delta("yolo3d_requests_total", endpoint="/metrics", status="200") == 1
    for reason in ("415", "422", "400"):
        assert delta("yolo3d_rejected_total", reason=reason) == 1
    for stage in STAGES:  # a histogram per stage, observed once per answered detection
        assert delta("yolo3d_stage_seconds_count", stage=stage) == 2
        assert _metric(after, "yolo3d_stage_seconds_bucket", stage=stage, le="+Inf") == \
            _metric(after, "yolo3d_stage_seconds_count", stage=stage)
    assert delta("yolo3d_request_seconds_count", **detect) == 5
    assert "# TYPE yolo3d_in_flight gauge" in after
    assert _metric(after, "yolo3d_in_flight") == 0


# ---- the API key and admission control ---------------------------------------------------

def test_api_key(guarded, frames, pipeline):
    f = frames["000002"]
    with _client(guarded) as c:
        for headers in ({}, {"authorization": "Bearer wrong"}, {"authorization": KEY}):
            r = c.post("/v1/detect", content=f.bin, headers={**OCTET, **headers})
            _refused(r, 401, "API key")
            assert r.headers["www-authenticate"] == "Bearer"
            _refused(c.get("/v1/model", headers=headers), 401, "API key")
        body = _ok(c.post("/v1/detect", content=f.bin, headers={**OCTET, **AUTH}))
        _same_detections(body["detections"], pipeline.detect(f.points), pipeline)
        assert _ok(c.get("/v1/model", headers=AUTH))["hash"] == pipeline.bundle.hash
        for path in ("/healthz", "/readyz", "/metrics", "/docs", "/openapi.json"):
            assert c.get(path).status_code == 200, path
        # A wrong key is refused before the query is looked at: nothing leaks through a 422.
        _refused(c.post("/v1/detect", content=f.bin, headers=OCTET,
                        params={"score_threshold": 9}), 401)


def _held_upload(data: bytes, release: threading.Event):
    """A chunked body that sends its first part and then waits for `release`."""
    yield data[:4096]
    release.wait(120)
    yield data[4096:]


def _wait_in_flight(url: str, n: int) -> None:
    deadline = time.monotonic() + 60
    while _metric(httpx.get(f"{url}/metrics", timeout=10).text, "yolo3d_in_flight") != n:
        assert time.monotonic() < deadline, f"in_flight never reached {n}"
        time.sleep(0.05)


def _post_in_thread(url: str, results: list, **kwargs) -> threading.Thread:
    def go():
        with _client(url) as c:
            try:
                results.append(c.post("/v1/detect", **kwargs))
            except httpx.HTTPError as e:  # shows up as a non-response in the assertions
                results.append(e)
    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t


def test_overload_is_refused_at_once_with_retry_after(guarded, frames, pipeline):
    """One slot (1 running, 0 queued): while an upload holds it, every other request is 503."""
    f = frames["000002"]
    release = threading.Event()
    held: list = []
    holder = _post_in_thread(guarded, held, content=_held_upload(f.bin, release),
                             headers={**OCTET, **AUTH})
    try:
        _wait_in_flight(guarded, 1)
        before = httpx.get(f"{guarded}/metrics").text
        others: list = []
        threads = [_post_in_thread(guarded, others, content=f.bin, headers={**OCTET, **AUTH})
                   for _ in range(4)]
        for t in threads:
            t.join(120)
        assert not any(t.is_alive() for t in threads)
        # All four were answered while the slot was still taken: refused at once, not queued.
        assert holder.is_alive() and not held
        for r in others:
            assert isinstance(r, httpx.Response), r
            _refused(r, 503, "busy")
            assert r.headers["retry-after"] == "2"
        after = httpx.get(f"{guarded}/metrics").text
        assert (_metric(after, "yolo3d_rejected_total", reason="overloaded")
                - _metric(before, "yolo3d_rejected_total", reason="overloaded")) == 4
        assert _metric(after, "yolo3d_rejected_total", reason="503") == \
            _metric(before, "yolo3d_rejected_total", reason="503")  # counted once, as overload
    finally:
        release.set()
    holder.join(120)
    assert not holder.is_alive()
    _same_detections(_ok(held[0])["detections"], pipeline.detect(f.points), pipeline)


def test_concurrent_burst_gives_200s_and_503s_and_no_hang(guarded, frames, pipeline):
    f = frames["000001"]
    want = pipeline.detect(f.points)
    start = threading.Barrier(6)
    results: list = []

    def go():
        with _client(guarded) as c:
            start.wait(60)
            try:
                results.append(c.post("/v1/detect", content=f.bin, headers={**OCTET, **AUTH}))
            except httpx.HTTPError as e:
                results.append(e)

    threads = [threading.Thread(target=go, daemon=True) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(180)
    assert not any(t.is_alive() for t in threads)
    assert all(isinstance(r, httpx.Response) for r in results), results
    codes = Counter(r.status_code for r in results)
    assert set(codes) == {200, 503}, codes
    for r in results:
        if r.status_code == 200:
            _same_detections(r.json()["detections"], want, pipeline)
        else:
            _refused(r, 503, "busy")
            assert r.headers["retry-after"] == "2"
    # And the server takes the next one as usual.
    with _client(guarded) as c:
        _ok(c.post("/v1/detect", content=f.bin, headers={**OCTET, **AUTH}))
        assert _metric(c.get("/metrics").text, "yolo3d_in_flight") == 0


# ---- size caps and the upload deadline ---------------------------------------------------

def test_too_many_points_is_413(limited, frames, pipeline):
    pts = frames["000001"].points
    with _client(limited) as c:
        over = pts[:LIMIT_POINTS + 1]
        assert over.nbytes < LIMIT_BYTES  # refused for the points, not the bytes
        _refused(c.post("/v1/detect", content=over.tobytes(), headers=OCTET), 413,
                 f"{LIMIT_POINTS + 1} points", str(LIMIT_POINTS))
        _refused(c.post("/v1/detect", files=_multipart(over.tobytes())), 413, str(LIMIT_POINTS))
        ok = pts[:LIMIT_POINTS]
        body = _ok(c.post("/v1/detect", params={"score_threshold": LOW}, content=ok.tobytes(),
                          headers=OCTET))
        _same_detections(body["detections"], pipeline.detect(ok, score_threshold=LOW), pipeline)


def test_too_many_bytes_is_413(limited, frames, pipeline):
    f = frames["000001"]
    assert len(f.bin) > LIMIT_BYTES
    with _client(limited) as c:
        _refused(c.post("/v1/detect", content=f.bin, headers=OCTET), 413, str(LIMIT_BYTES))
        _refused(c.post("/v1/detect", files=_multipart(f.bin)), 413, str(LIMIT_BYTES))
        # Chunked, with no Content-Length to go by: cut off while streaming.
        chunks = (f.bin[i:i + 65536] for i in range(0, len(f.bin), 65536))
        _refused(c.post("/v1/detect", content=chunks, headers=OCTET), 413, str(LIMIT_BYTES))
    # A declared length over the cap is refused from the headers alone: no body is ever sent.
    port = limited.rsplit(":", 1)[1]
    head = (f"POST /v1/detect HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
            "Content-Type: application/octet-stream\r\nContent-Length: 10000000000\r\n\r\n")
    status, answer = _raw_http(limited, head.encode())
    assert status == 413, answer
    assert str(LIMIT_BYTES).encode() in answer
    with _client(limited) as c:
        small = f.points[:1000]
        body = _ok(c.post("/v1/detect", content=small.tobytes(), headers=OCTET))
        _same_detections(body["detections"], pipeline.detect(small), pipeline)


def test_stalled_upload_is_408(limited):
    port = limited.rsplit(":", 1)[1]
    head = (f"POST /v1/detect HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
            "Content-Type: application/octet-stream\r\nContent-Length: 1600\r\n\r\n")
    # 16 of the 1600 bytes, then silence: the server gives up after its deadline.
    status, answer = _raw_http(limited, head.encode(), bytes(16))
    assert status == 408, answer
    assert f"{BODY_TIMEOUT_S} s".encode() in answer
    assert httpx.get(f"{limited}/readyz").status_code == 200


# ---- process-level behaviour ---------------------------------------------------------------

def test_corrupt_bundle_is_refused_before_serving(tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(DEFAULT_BUNDLE, bundle)
    graph = bundle / "3dnet.onnx"
    raw = bytearray(graph.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    graph.write_bytes(bytes(raw))
    port = free_port()
    r = subprocess.run([sys.executable, "-m", "yolo3d.cli", "serve", "--model", str(bundle),
                        "--port", str(port)], cwd=REPO, capture_output=True, text=True,
                       timeout=300, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode != 0
    assert "3dnet.onnx" in r.stderr and "does not match its manifest" in r.stderr, r.stderr
    assert "sha256" in r.stderr and "Traceback" not in r.stderr
    assert "Uvicorn running" not in r.stdout + r.stderr


def test_sigterm_finishes_the_request_in_flight(frames, pipeline):
    f = frames["000000"]
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "yolo3d.cli", "serve", "--port", str(port)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1",
                                 "YOLO3D_PROVIDER": "cpu"})
    release = threading.Event()
    result: list = []
    try:
        wait_ready(url, proc)
        holder = _post_in_thread(url, result, content=_held_upload(f.bin, release),
                                 params={"score_threshold": LOW}, headers=OCTET)
        _wait_in_flight(url, 1)
        proc.send_signal(signal.SIGTERM)
        release.set()
        holder.join(120)
        assert not holder.is_alive()
        assert result and isinstance(result[0], httpx.Response), result
        _same_detections(_ok(result[0])["detections"],
                         pipeline.detect(f.points, score_threshold=LOW), pipeline)
        rc = proc.wait(60)
        out = proc.stdout.read()
        assert "Shutting down" in out
        assert rc == 0, f"exit status {rc}:\n{out}"
    finally:
        release.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_no_request_got_a_500():
    """Last in the file: nothing any test above sent reached the 500 handler."""
    assert STATUSES and 500 not in STATUSES, Counter(STATUSES)
    for url in SERVERS:
        text = httpx.get(f"{url}/metrics", timeout=10).text
        assert not re.search(r'status="5(?!03)\d\d"', text), (url, text)
