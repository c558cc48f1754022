"""The client SDK: against a small scripted HTTP server of the test's own (retries, backoff,
error mapping, what goes on the wire) and against the real `yolo3d serve` (detections for the
real KITTI frames, every input form, batches, the server's own error messages)."""
from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
import time
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlsplit

import numpy as np
import pytest

from tests.serving import free_port, serve
from yolo3d.client import (
    AsyncYolo3DClient,
    DetectResponse,
    Yolo3DClient,
    Yolo3DConnectionError,
    Yolo3DError,
    Yolo3DHTTPError,
)

FRAMES = ("000000", "000001", "000002")


def _frame(kitti_root, frame_id: str):
    return kitti_root / "training" / "velodyne" / f"{frame_id}.bin"


def _calib(kitti_root, frame_id: str):
    return kitti_root / "training" / "calib" / f"{frame_id}.txt"


def _points(kitti_root, frame_id: str) -> np.ndarray:
    return np.fromfile(_frame(kitti_root, frame_id), dtype="<f4").reshape(-1, 4)


def _boxes(r: DetectResponse) -> list[tuple]:
    return [(d.cls, d.score, d.x, d.y, d.z, d.l, d.w, d.h, d.yaw) for d in r.detections]


def _numbers(r: DetectResponse) -> np.ndarray:
    """(M, 8) score, x, y, z, l, w, h, yaw."""
    return np.array([b[1:] for b in _boxes(r)], dtype=np.float64).reshape(-1, 8)


# ---------------------------------------------------------------- a scripted stand-in server --

OK_BODY = DetectResponse.model_validate({
    "detections": [{"class": "Car", "score": 0.9, "x": 10.0, "y": 1.0, "z": -1.0, "l": 4.0,
                    "w": 1.6, "h": 1.5, "yaw": 0.25}],
    "points": {"received": 2, "kept": 2, "dropped_invalid": 0}, "voxels": 1,
    "timings_ms": {"parse": 0.1, "voxelize": 0.1, "vfe": 0.1, "3dnet": 0.1, "decode_nms": 0.1,
                   "total": 0.5},
    "model": {"name": "stand-in", "preset": "fast", "hash": "0" * 12, "runtime": "none"},
}).model_dump(by_alias=True)


@dataclass
class Answer:
    status: int = 200
    body: object = None          # dict -> JSON, str -> text/html, None -> OK_BODY
    headers: dict | None = None
    close: bool = False          # drop the connection without answering
    delay: float = 0.0           # seconds before answering (a slow server)


@dataclass
class Seen:
    method: str
    path: str
    query: dict
    headers: dict
    body: bytes


class Script:
    """The answers the stand-in gives, in order (the last one repeats), and what it was sent."""

    def __init__(self, *answers: Answer):
        self.answers = list(answers) or [Answer()]
        self.seen: list[Seen] = []
        self._lock = threading.Lock()

    def next(self, seen: Seen) -> Answer:
        with self._lock:
            self.seen.append(seen)
            return self.answers.pop(0) if len(self.answers) > 1 else self.answers[0]


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, *args):  # keep the test output clean
        pass

    def _handle(self):
        length = int(self.headers.get("Content-Length") or 0)
        body = self.rfile.read(length) if length else b""
        url = urlsplit(self.path)
        answer = self.server.script.next(Seen(self.command, url.path, parse_qs(url.query),
                                              {k.lower(): v for k, v in self.headers.items()},
                                              body))
        if answer.delay:
            time.sleep(answer.delay)
        if answer.close:
            self.close_connection = True
            return
        if answer.body is None or isinstance(answer.body, dict):
            payload = json.dumps(OK_BODY if answer.body is None else answer.body).encode()
            ctype = "application/json"
        else:
            payload, ctype = str(answer.body).encode(), "text/html"
        self.send_response(answer.status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(payload)))
        for k, v in (answer.headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(payload)

    do_GET = do_POST = _handle


@contextlib.contextmanager
def stand_in(*answers: Answer):
    """A real HTTP server on a free localhost port answering as scripted -> (url, script)."""
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    httpd.daemon_threads = True
    httpd.script = Script(*answers)
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05},
                              daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}", httpd.script
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join()


def _busy(after: str | None = "0") -> Answer:
    return Answer(503, {"detail": "server busy: retry shortly"},
                  {"Retry-After": after} if after is not None else None)


# ---------------------------------------------------------------------- retries and backoff --

def test_503_is_retried_with_the_servers_retry_after(caplog):
    with stand_in(_busy("0"), _busy("0"), Answer()) as (url, script):
        with caplog.at_level(logging.WARNING, logger="yolo3d.client"):
            # A backoff of 0.05 s would log 0.05 and 0.10: the logged 0.00 is the Retry-After.
            with Yolo3DClient(url, retries=3, backoff=0.05) as client:
                r = client.detect(b"\0" * 32)
    assert len(script.seen) == 3
    assert r.detections[0].cls == "Car" and r.model.name == "stand-in"
    waits = [rec.getMessage() for rec in caplog.records]
    assert len(waits) == 2 and all("HTTP 503" in w and "in 0.00 s" in w for w in waits)
    assert "retry 1 of 3" in waits[0] and "retry 2 of 3" in waits[1]


def test_503_without_retry_after_backs_off_exponentially(caplog):
    with stand_in(_busy(None), _busy(None), Answer()) as (url, script):
        with caplog.at_level(logging.WARNING, logger="yolo3d.client"):
            with Yolo3DClient(url, retries=2, backoff=0.01) as client:
                client.detect(b"\0" * 16)
    waits = [rec.getMessage() for rec in caplog.records]
    assert len(script.seen) == 3
    assert "in 0.01 s" in waits[0] and "in 0.02 s" in waits[1]


def test_503_after_the_retries_raises_with_the_servers_detail():
    with stand_in(_busy("0")) as (url, script):
        with Yolo3DClient(url, retries=2, backoff=0.0) as client:
            with pytest.raises(Yolo3DHTTPError) as info:
                client.detect(b"\0" * 16)
    assert len(script.seen) == 3  # one try plus two retries
    e = info.value
    assert e.status == 503 and e.detail == "server busy: retry shortly"
    assert e.retry_after == 0.0 and not e.is_client_error
    assert "503" in str(e) and "server busy" in str(e)


@pytest.mark.parametrize("status", [400, 401, 413, 415, 422])
def test_4xx_is_never_retried_and_carries_the_detail(status):
    with stand_in(Answer(status, {"detail": f"no good ({status})"})) as (url, script):
        with Yolo3DClient(url, retries=3, backoff=0.0) as client:
            with pytest.raises(Yolo3DHTTPError) as info:
                client.detect(b"\0" * 16)
    assert len(script.seen) == 1
    assert info.value.status == status and info.value.detail == f"no good ({status})"
    assert info.value.is_client_error


def test_fastapi_style_error_list_and_a_proxys_html_page_become_one_line():
    errors = {"detail": [{"loc": ["query", "score_threshold"], "msg": "too big"},
                         {"loc": ["query", "nms_iou"], "msg": "too small"}]}
    with stand_in(Answer(422, errors)) as (url, _):
        with Yolo3DClient(url, retries=0) as client, pytest.raises(Yolo3DHTTPError) as info:
            client.detect(b"\0" * 16)
    assert info.value.detail == "score_threshold: too big; nms_iou: too small"
    page = "<html><body>\n  502 Bad Gateway\n</body></html>"
    with stand_in(Answer(502, page)) as (url, script):
        with Yolo3DClient(url, retries=1, backoff=0.0) as client:
            with pytest.raises(Yolo3DHTTPError) as info:
                client.detect(b"\0" * 16)
    assert len(script.seen) == 2  # a proxy's 502 is passing, and retried
    assert info.value.status == 502
    assert info.value.detail == "<html><body> 502 Bad Gateway </body></html>"


def test_a_dropped_connection_is_retried():
    with stand_in(Answer(close=True), Answer()) as (url, script):
        with Yolo3DClient(url, retries=1, backoff=0.0) as client:
            r = client.detect(b"\0" * 16)
    assert len(script.seen) == 2 and len(r.detections) == 1


def test_a_read_timeout_is_retried():
    with stand_in(Answer(delay=2.0), Answer()) as (url, script):
        with Yolo3DClient(url, timeout=0.5, retries=1, backoff=0.0) as client:
            r = client.detect(b"\0" * 16)
    assert len(script.seen) == 2 and r.model.name == "stand-in"


def test_unreachable_server_raises_connection_error_after_the_retries(caplog):
    url = f"http://127.0.0.1:{free_port()}"  # bound and released: nothing listens there
    with caplog.at_level(logging.WARNING, logger="yolo3d.client"):
        with Yolo3DClient(url, retries=2, backoff=0.0) as client:
            with pytest.raises(Yolo3DConnectionError) as info:
                client.detect(b"\0" * 16)
            assert client.health() is False and client.ready() is False
    assert url in str(info.value) and "after 3 attempts" in str(info.value)
    assert len([r for r in caplog.records if "ConnectError" in r.getMessage()]) == 2


def test_an_answer_not_in_the_wire_format_is_a_yolo3d_error():
    with stand_in(Answer(200, {"detections": "none"})) as (url, _):
        with Yolo3DClient(url) as client, pytest.raises(Yolo3DError) as info:
            client.detect(b"\0" * 16)
    assert not isinstance(info.value, Yolo3DHTTPError)
    assert "not a DetectResponse" in str(info.value)


def test_async_client_retries_and_maps_errors_the_same_way():
    async def go(url):
        async with AsyncYolo3DClient(url, retries=3, backoff=0.0) as client:
            ok = await client.detect(b"\0" * 16)
            with pytest.raises(Yolo3DHTTPError) as info:
                await client.detect(b"\0" * 16)
            return ok, info.value

    with stand_in(_busy("0"), Answer(close=True), Answer(),
                  Answer(422, {"detail": "bad query"})) as (url, script):
        ok, err = asyncio.run(go(url))
    assert ok.detections[0].cls == "Car" and len(script.seen) == 4
    assert err.status == 422 and err.detail == "bad query"

    async def unreachable(url):
        async with AsyncYolo3DClient(url, retries=1, backoff=0.0) as client:
            assert await client.health() is False
            await client.detect(b"\0" * 16)

    with pytest.raises(Yolo3DConnectionError, match="after 2 attempts"):
        asyncio.run(unreachable(f"http://127.0.0.1:{free_port()}"))


# -------------------------------------------------------------------- what goes on the wire --

def test_an_array_with_options_and_a_key_goes_out_as_the_contract_says():
    points = np.arange(30, dtype=np.float64).reshape(6, 5)  # float64 and a 5th column
    with stand_in(Answer()) as (url, script):
        with Yolo3DClient(url + "/", api_key="s3cret") as client:
            client.detect(points, score_threshold=0.3, nms_iou=0.4, classes=["Car", "Cyclist"],
                          max_detections=7, reflectance_scale=255, corners=True,
                          image_width=1000, image_height=300)
    (seen,) = script.seen
    assert seen.method == "POST" and seen.path == "/v1/detect"
    assert seen.headers["content-type"] == "application/octet-stream"
    assert seen.headers["authorization"] == "Bearer s3cret"
    assert seen.body == points.astype("<f4").tobytes()
    assert {k: v[0] for k, v in seen.query.items()} == {
        "score_threshold": "0.3", "nms_iou": "0.4", "classes": "Car,Cyclist",
        "max_detections": "7", "point_dims": "5", "reflectance_scale": "255", "corners": "true",
        "image_width": "1000", "image_height": "300"}


def test_defaults_send_no_query_and_no_key(kitti_root):
    path = _frame(kitti_root, "000000")
    with stand_in(Answer()) as (url, script):
        with Yolo3DClient(url) as client:
            client.detect(path)
    (seen,) = script.seen
    assert seen.query == {} and "authorization" not in seen.headers
    assert seen.body == path.read_bytes()


def test_a_calib_turns_the_upload_into_multipart(kitti_root):
    text = _calib(kitti_root, "000001").read_text()
    with stand_in(Answer()) as (url, script):
        with Yolo3DClient(url) as client:
            client.detect(b"\1" * 16, calib=text)
            client.detect(b"\1" * 16, calib=_calib(kitti_root, "000001"))
    for seen in script.seen:
        assert seen.headers["content-type"].startswith("multipart/form-data; boundary=")
        assert b'name="points"' in seen.body and b"\1" * 16 in seen.body
        assert b'name="calib"' in seen.body and text.encode() in seen.body


def test_a_file_goes_out_as_it_is_with_its_formats_media_type(tmp_path):
    """The SDK reads no file: a .pcd's bytes go out as they are on disk, typed
    application/x-pcd (a typed part with a calib), and the sensor options as query values."""
    pcd = tmp_path / "frame.pcd"
    pcd.write_bytes(b"VERSION 0.7\n(not parsed by the client)")
    odd = tmp_path / "frame.xyz"
    odd.write_bytes(b"\0" * 16)
    e = np.eye(4)
    e[:3, 3] = (0.5, 0.0, 0.1)
    with stand_in(Answer(), Answer(), Answer(), Answer()) as (url, script):
        with Yolo3DClient(url) as client:
            client.detect(pcd, sensor_height=2.0, reflectance_scale="auto")
            client.detect(pcd, calib="P0: 1\n", extrinsic=e)
            client.detect(odd)
            client.detect(b"\1" * 8, input_format="ply")
    raw, multipart, unknown, typed_bytes = script.seen
    assert raw.headers["content-type"] == "application/x-pcd" and raw.body == pcd.read_bytes()
    assert {k: v[0] for k, v in raw.query.items()} == {"sensor_height": "2.0",
                                                       "reflectance_scale": "auto"}
    assert b"Content-Type: application/x-pcd" in multipart.body
    assert b'filename="frame.pcd"' in multipart.body
    assert np.array_equal(np.array(multipart.query["extrinsic"][0].split(","), float).reshape(4, 4),
                          e)
    assert unknown.headers["content-type"] == "application/octet-stream"  # as before
    assert typed_bytes.headers["content-type"] == "application/x-ply"
    assert typed_bytes.query == {"format": ["ply"]} and "format" not in raw.query


def test_local_validation_sends_nothing(tmp_path):
    with stand_in(Answer()) as (url, script):
        with Yolo3DClient(url) as client:
            with pytest.raises(ValueError, match="2-D"):
                client.detect(np.zeros(16, dtype=np.float32))
            with pytest.raises(ValueError, match="at least 4 columns"):
                client.detect(np.zeros((5, 3), dtype=np.float32))
            with pytest.raises(ValueError, match="point_dims=4 but the array has 6"):
                client.detect(np.zeros((5, 6), dtype=np.float32), point_dims=4)
            with pytest.raises(ValueError, match="numeric"):
                client.detect(np.array([["a"] * 4]))
            with pytest.raises(FileNotFoundError, match="nope.bin"):
                client.detect(tmp_path / "nope.bin")
            with pytest.raises(FileNotFoundError, match="no calib file"):
                client.detect(b"\0" * 16, calib=str(tmp_path / "calib.txt"))
            with pytest.raises(TypeError):
                client.detect([1.0, 2.0, 3.0, 4.0])
    assert script.seen == []
    with pytest.raises(ValueError, match="http"):
        Yolo3DClient("localhost:8000")
    with pytest.raises(ValueError, match="retries"):
        Yolo3DClient("http://localhost:8000", retries=-1)


def test_the_names_first_defined_here_still_import_from_sdk():
    # User code imports them from yolo3d.client.sdk; they now live in its sibling modules.
    from yolo3d.client import errors, payload, policy, progress, retry, sdk

    assert sdk.Yolo3DError is errors.Yolo3DError is Yolo3DError
    assert sdk.Yolo3DHTTPError is Yolo3DHTTPError
    assert sdk.Yolo3DConnectionError is Yolo3DConnectionError
    assert sdk.points_payload is payload.points_payload and sdk.calib_text is payload.calib_text
    assert sdk.detect_params is payload.detect_params and sdk.PointsInput is payload.PointsInput
    assert sdk.CalibInput is payload.CalibInput and sdk.DETECT_PATH == "/v1/detect"
    assert sdk.MODEL_PATH == "/v1/model" and sdk.ProgressCallback is progress.ProgressCallback
    assert sdk.retry_after_seconds is retry.retry_after_seconds
    assert sdk.retry_delay is retry.retry_delay and sdk.RETRY_STATUSES == {502, 503, 504}
    assert sdk.log is policy.log and sdk.log.name == "yolo3d.client"


def test_the_repr_hides_the_api_key():
    with Yolo3DClient("http://localhost:1", api_key="s3cret") as client:
        assert "s3cret" not in repr(client) and "localhost:1" in repr(client)


def test_detect_many_marks_the_failed_item_and_can_collect_failures():
    # The stand-in answers by arrival, so use one request at a time to know which item fails.
    with stand_in(Answer(), Answer(400, {"detail": "bad"}), Answer()) as (url, _):
        with Yolo3DClient(url, retries=0) as client:
            with pytest.raises(Yolo3DHTTPError) as info:
                client.detect_many([b"\0" * 16] * 3, concurrency=1)
    assert info.value.item == 1 and info.value.detail == "bad"
    with stand_in(Answer(), Answer(400, {"detail": "bad"}), Answer()) as (url, _):
        with Yolo3DClient(url, retries=0) as client:
            out = client.detect_many([b"\0" * 16] * 3, concurrency=1, return_exceptions=True)
    assert isinstance(out[0], DetectResponse) and isinstance(out[2], DetectResponse)
    assert isinstance(out[1], Yolo3DHTTPError) and out[1].item == 1
    with Yolo3DClient(url) as client:
        with pytest.raises(ValueError, match="concurrency"):
            client.detect_many([b""], concurrency=0)
        with pytest.raises(ValueError, match="calib has 1 entries for 2 items"):
            client.detect_many([b"", b""], calib=["x\n"])


# -------------------------------------------------------------------- the real yolo3d server --

def test_three_real_frames_give_what_the_served_pipeline_gives(server_url, kitti_root):
    from yolo3d.server.pipeline import Pipeline

    pipeline = Pipeline(None, provider="cpu")  # the shipped bundle, as the server runs it
    with Yolo3DClient(server_url) as client:
        info = client.model_info()
        total = 0
        for frame_id in FRAMES:
            r = client.detect(_frame(kitti_root, frame_id), score_threshold=0.3)
            want = pipeline.detect(_points(kitti_root, frame_id), score_threshold=0.3)
            assert r.points.received == len(_points(kitti_root, frame_id))
            assert r.points.dropped_invalid == 0 and 0 < r.points.kept < r.points.received
            assert r.voxels == len(want.voxels.coords) > 0
            assert r.model.name == info["name"] and r.model.hash == info["hash"]
            assert [d.cls for d in r.detections] == [
                pipeline.config.classes[c] for c in want.detections.classes]
            got = np.array([[d.x, d.y, d.z, d.l, d.w, d.h, d.yaw] for d in r.detections])
            np.testing.assert_allclose(got.reshape(-1, 7), want.detections.boxes, atol=1e-4)
            np.testing.assert_allclose([d.score for d in r.detections], want.detections.scores,
                                       atol=1e-5)
            assert all(d.score >= 0.3 for d in r.detections)
            assert r.timings_ms.total >= r.timings_ms.net > 0
            total += len(r.detections)
    assert total > 0  # the real frames hold cars; a model that finds none would pass vacuously


def test_path_bytes_and_arrays_give_identical_detections(server_url, kitti_root):
    path = _frame(kitti_root, "000001")
    points = _points(kitti_root, "000001")
    ring = np.c_[points, np.arange(len(points)) % 64].astype(np.float32)  # a 5th column
    scaled = points.astype(np.float64) * [1, 1, 1, 255]  # a 0..255 sensor, as float64
    with Yolo3DClient(server_url) as client:
        by_path = client.detect(path, score_threshold=0.2)
        assert len(by_path.detections) > 0
        assert _boxes(client.detect(str(path), score_threshold=0.2)) == _boxes(by_path)
        assert _boxes(client.detect(path.read_bytes(), score_threshold=0.2)) == _boxes(by_path)
        assert _boxes(client.detect(points, score_threshold=0.2)) == _boxes(by_path)
        strided = np.c_[points, points][:, :4]  # a view, not C-contiguous
        assert _boxes(client.detect(strided, score_threshold=0.2)) == _boxes(by_path)
        r5 = client.detect(ring, score_threshold=0.2)
        assert r5.points.received == len(points) and _boxes(r5) == _boxes(by_path)
        r255 = client.detect(scaled, reflectance_scale=255, score_threshold=0.2)
        assert [d.cls for d in r255.detections] == [d.cls for d in by_path.detections]
        np.testing.assert_allclose(_numbers(r255), _numbers(by_path), atol=1e-4)


def test_options_reach_the_model(server_url, kitti_root):
    path = _frame(kitti_root, "000001")
    calib = _calib(kitti_root, "000001")
    with Yolo3DClient(server_url) as client:
        low = client.detect(path, score_threshold=0.1)
        assert len(low.detections) >= 3
        assert len(client.detect(path, score_threshold=0.1, max_detections=2).detections) == 2
        cars = client.detect(path, score_threshold=0.1, classes="Car")
        assert {d.cls for d in cars.detections} <= {"Car"}
        assert len(cars.detections) == sum(d.cls == "Car" for d in low.detections)
        with_corners = client.detect(path, score_threshold=0.1, corners=True)
        assert all(np.array(d.corners).shape == (8, 3) for d in with_corners.detections)
        assert all(d.corners is None and d.camera is None for d in low.detections)
        cam = client.detect(path, score_threshold=0.1, calib=calib)
        cam_text = client.detect(path, score_threshold=0.1, calib=calib.read_text())
        assert _boxes(cam) == _boxes(low) == _boxes(cam_text)
        for d in cam.detections:
            assert d.camera is not None and d.camera.kitti_line.split()[0] == d.cls
            assert len(d.camera.kitti_line.split()) == 16  # KITTI result: 15 fields + score
        assert [d.camera.kitti_line for d in cam.detections] == [
            d.camera.kitti_line for d in cam_text.detections]


def test_the_servers_4xx_messages_come_through(server_url, kitti_root):
    with Yolo3DClient(server_url) as client:
        with pytest.raises(Yolo3DHTTPError) as info:
            client.detect(b"0123456789")
        assert info.value.status == 400 and "10 bytes" in info.value.detail
        with pytest.raises(Yolo3DHTTPError) as info:
            client.detect(_frame(kitti_root, "000000"), score_threshold=2)
        assert info.value.status == 422 and "score_threshold" in info.value.detail
        with pytest.raises(Yolo3DHTTPError) as info:
            client.detect(_frame(kitti_root, "000000"), classes="Truck")
        assert info.value.status == 422 and "Truck" in info.value.detail
        with pytest.raises(Yolo3DHTTPError) as info:
            client.detect(_frame(kitti_root, "000000"), calib="P0: not numbers\nR0_rect: x\n")
        assert info.value.status == 400 and info.value.is_client_error


def test_detect_many_keeps_the_input_order(server_url, kitti_root):
    order = ["000002", "000000", "000001", "000002"]
    calls = []
    with Yolo3DClient(server_url) as client:
        single = {f: _boxes(client.detect(_frame(kitti_root, f), score_threshold=0.2))
                  for f in FRAMES}
        many = client.detect_many([_frame(kitti_root, f) for f in order], concurrency=3,
                                  score_threshold=0.2,
                                  progress=lambda done, total: calls.append((done, total)))
    assert len(set(map(str, single.values()))) == 3  # the frames are told apart by their boxes
    assert [_boxes(r) for r in many] == [single[f] for f in order]
    assert [r.points.received for r in many] == [len(_points(kitti_root, f)) for f in order]
    assert calls == [(i, 4) for i in range(1, 5)]


def test_async_client_on_the_real_server(server_url, kitti_root):
    async def go():
        async with AsyncYolo3DClient(server_url) as client:
            assert await client.health() and await client.ready()
            info = await client.model_info()
            one = await client.detect(_frame(kitti_root, "000001"), score_threshold=0.2)
            many = await client.detect_many(
                [_frame(kitti_root, f) for f in ("000002", "000001", "000000")],
                concurrency=2, score_threshold=0.2)
            with pytest.raises(Yolo3DHTTPError) as info_err:
                await client.detect(b"0123456789")
            return info, one, many, info_err.value

    info, one, many, err = asyncio.run(go())
    with Yolo3DClient(server_url) as client:
        sync = [_boxes(client.detect(_frame(kitti_root, f), score_threshold=0.2))
                for f in ("000002", "000001", "000000")]
    assert info["name"] == one.model.name
    assert [_boxes(r) for r in many] == sync and _boxes(one) == sync[1]
    assert err.status == 400 and "10 bytes" in err.detail


def test_model_info_and_probes(server_url):
    with Yolo3DClient(server_url) as client:
        info = client.model_info()
        assert client.health() is True and client.ready() is True
    assert {"name", "preset", "hash", "runtime", "manifest"} <= set(info)
    assert isinstance(info["manifest"], dict) and info["preset"] == info["manifest"]["preset"]


@pytest.fixture(scope="module")
def guarded_url():
    """A second real server: an API key, and no queue (one inference at a time, the rest 503)."""
    with serve(env={"YOLO3D_PROVIDER": "cpu", "YOLO3D_API_KEY": "k-123",
                    "YOLO3D_MAX_CONCURRENT": "1", "YOLO3D_MAX_QUEUE": "0"}) as url:
        yield url


def test_api_key_is_sent_and_a_missing_one_is_a_401(guarded_url, kitti_root):
    with Yolo3DClient(guarded_url, retries=0) as client:
        with pytest.raises(Yolo3DHTTPError) as info:
            client.detect(_frame(kitti_root, "000000"))
        assert info.value.status == 401 and "API key" in info.value.detail
        with pytest.raises(Yolo3DHTTPError) as info:
            client.model_info()
        assert info.value.status == 401
    with Yolo3DClient(guarded_url, api_key="wrong", retries=0) as client:
        with pytest.raises(Yolo3DHTTPError, match="401"):
            client.detect(_frame(kitti_root, "000000"))
    with Yolo3DClient(guarded_url, api_key="k-123") as client:
        assert client.detect(_frame(kitti_root, "000000")).points.received > 0
        assert client.model_info()["name"]


def test_an_overloaded_server_is_retried_until_every_frame_is_done(guarded_url, kitti_root,
                                                                   caplog):
    # Four frames at once at a server that runs one and queues none: the other three are
    # refused with 503 + Retry-After and must get through on their retries, in order, intact.
    order = ["000001", "000000", "000002", "000001"]
    with caplog.at_level(logging.WARNING, logger="yolo3d.client"):
        with Yolo3DClient(guarded_url, api_key="k-123", retries=20, backoff=0.05,
                          max_retry_delay=1.0) as client:
            many = client.detect_many([_frame(kitti_root, f) for f in order], concurrency=4,
                                      score_threshold=0.2)
            single = {f: _boxes(client.detect(_frame(kitti_root, f), score_threshold=0.2))
                      for f in FRAMES}
    assert [_boxes(r) for r in many] == [single[f] for f in order]
    refusals = [r.getMessage() for r in caplog.records if "HTTP 503" in r.getMessage()]
    assert refusals and all("server busy" in m and "in 1.00 s" in m for m in refusals)
