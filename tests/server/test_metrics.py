"""/metrics reports the whole server: real `yolo3d serve --workers 2` processes (tests/serving.py)
on the shipped bundle and a real KITTI frame, every request on a new connection so that both
workers answer some, and one scrape, whichever worker answers it, adds up all of them.

Which worker counted what is read from the multiprocess directory itself, one process's files at
a time, through prometheus-client's own reader: the test knows the split, the server does not.
The one-process mode (an app built in-process, no directory) is checked too.
"""
from __future__ import annotations

import asyncio
import os
import re
import signal
import socket
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

import httpx
import pytest
from prometheus_client.multiprocess import MultiProcessCollector
from prometheus_client.parser import text_string_to_metric_families

from tests.conftest import KITTI_SAMPLES
from tests.serving import serve_process
from yolo3d.server.app import create_app
from yolo3d.server.metrics import MULTIPROC_ENV, Metrics
from yolo3d.server.settings import Settings

K = 12
# Two workers on a small machine: one onnxruntime thread each, so they do not fight for cores.
ENV = {"YOLO3D_PROVIDER": "cpu", "YOLO3D_THREADS": "1"}
OCTET = {"content-type": "application/octet-stream", "connection": "close"}
TIMEOUT = httpx.Timeout(60.0)


@pytest.fixture(scope="module")
def frame() -> bytes:
    """A real KITTI frame (000000, about 115k points), as its .bin bytes."""
    return (KITTI_SAMPLES / "training" / "velodyne" / "000000.bin").read_bytes()


def _total(text: str, sample: str, **labels: str) -> float:
    """The sum of the samples named `sample` whose labels include `labels`, in exposition
    `text` (parsed by prometheus-client's parser)."""
    return sum(s.value for family in text_string_to_metric_families(text)
               for s in family.samples
               if s.name == sample and labels.items() <= s.labels.items())


def _per_process(directory: Path) -> dict[int, dict[str, Counter]]:
    """What each process wrote in the multiprocess `directory`: {pid: {"requests": Counter of
    endpoints, "in_flight": Counter with its gauge under ""}}."""
    files: dict[int, list[str]] = defaultdict(list)
    for f in directory.glob("*.db"):
        files[int(f.stem.rsplit("_", 1)[1])].append(str(f))
    out = {}
    for pid, own in files.items():
        seen = {"requests": Counter(), "in_flight": Counter()}
        for family in MultiProcessCollector.merge(own):
            for s in family.samples:
                if s.name == "yolo3d_requests_total":
                    seen["requests"][s.labels["endpoint"]] += s.value
                elif s.name == "yolo3d_in_flight":
                    seen["in_flight"][""] += s.value
        out[pid] = seen
    return out


def _served(directory: Path, endpoint: str) -> dict[int, float]:
    """{pid: how many `endpoint` requests it counted} for the processes that counted any."""
    return {pid: seen["requests"][endpoint] for pid, seen in _per_process(directory).items()
            if seen["requests"][endpoint]}


def _spread(url: str, frame: bytes, directory: Path, at_least: int) -> int:
    """Posts `frame` to /v1/detect, each time on a new connection, until at least `at_least`
    were sent and two worker processes have answered some; -> how many were sent."""
    sent, deadline = 0, time.monotonic() + 180
    while sent < at_least or len(_served(directory, "/v1/detect")) < 2:
        assert time.monotonic() < deadline and sent < 300, \
            f"after {sent} requests only {_served(directory, '/v1/detect')} answered"
        r = httpx.post(f"{url}/v1/detect", content=frame, headers=OCTET, timeout=TIMEOUT)
        assert r.status_code == 200, r.text
        sent += 1
    return sent


def _scrape(url: str, directory: Path) -> tuple[str, int]:
    """One GET /metrics on a new connection -> (its text, the pid of the worker that answered:
    the one whose own /metrics count went up, which it writes just after answering)."""
    before = _served(directory, "/metrics")
    text = httpx.get(f"{url}/metrics", headers={"connection": "close"}, timeout=TIMEOUT).text
    deadline = time.monotonic() + 10
    while True:
        after = _served(directory, "/metrics")
        grown = [pid for pid, n in after.items() if n > before.get(pid, 0)]
        if grown:
            return text, grown[0]
        assert time.monotonic() < deadline, "no worker counted the scrape"
        time.sleep(0.02)


def _directory_of(log: Path) -> Path:
    """The multiprocess directory `yolo3d serve` says (on stderr, in its log) it made or took."""
    m = re.search(rf"metrics of every worker in (.+) \({MULTIPROC_ENV}\)", log.read_text())
    assert m, log.read_text()[-2000:]
    return Path(m.group(1))


def test_one_scrape_counts_the_requests_of_every_worker(frame):
    with serve_process(env=ENV, args=["--workers", "2"]) as (url, proc, log):
        directory = _directory_of(log)
        # Made fresh by `yolo3d serve`, in the temporary directory.
        assert directory.is_dir() and directory.parent == Path(tempfile.gettempdir())
        sent = _spread(url, frame, directory, K)
        split = _served(directory, "/v1/detect")
        assert len(split) == 2 and sum(split.values()) == sent, split
        # Scrapes until each worker has answered at least two; each one has the whole server.
        answered: Counter = Counter()
        for _ in range(60):
            text, pid = _scrape(url, directory)
            answered[pid] += 1
            assert _total(text, "yolo3d_requests_total", endpoint="/v1/detect") == sent, text
            assert _total(text, "yolo3d_requests_total", endpoint="/v1/detect",
                          status="200") == sent
            assert _total(text, "yolo3d_request_seconds_count", endpoint="/v1/detect") == sent
            for stage in ("parse", "voxelize", "vfe", "3dnet", "decode_nms", "total"):
                assert _total(text, "yolo3d_stage_seconds_count", stage=stage) == sent
                assert _total(text, "yolo3d_stage_seconds_bucket", stage=stage,
                              le="+Inf") == sent
            assert _total(text, "yolo3d_in_flight") == 0
            if len(answered) == 2 and min(answered.values()) >= 2:
                break
        assert set(answered) == set(split), (answered, split)
        # The same text as one process writes: families in order, labels in order, le last.
        assert text.startswith("# HELP yolo3d_requests_total")
        assert re.search(r'^yolo3d_stage_seconds_bucket\{stage="total",le="\+Inf"\} ', text, re.M)
        assert "_created" not in text and 'pid="' not in text
    assert proc.returncode == 0
    assert not directory.exists(), "the server's metrics directory outlived it"


def _hold_upload(url: str, frame: bytes) -> socket.socket:
    """A /v1/detect whose body stops after its first 4 KiB: admitted, so in flight, until the
    upload deadline; -> its socket, to close."""
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=30)
    s.sendall(b"POST /v1/detect HTTP/1.1\r\nHost: test\r\n"
              b"Content-Type: application/octet-stream\r\n"
              + f"Content-Length: {len(frame)}\r\n\r\n".encode() + frame[:4096])
    return s


def test_an_operators_directory_and_a_killed_workers_requests(frame, tmp_path):
    """PROMETHEUS_MULTIPROC_DIR set by the operator: used, emptied of an earlier run's metrics
    files at start and kept at exit. A worker killed while a request is in flight: its requests
    stay counted, and its in-flight one stops counting (uvicorn replaces it without a word)."""
    directory = tmp_path / "metrics"
    directory.mkdir()
    (directory / "counter_999999.db").write_bytes(b"an earlier run's, not a metrics file now")
    (directory / "notes.txt").write_text("not the server's")
    with serve_process(env={**ENV, MULTIPROC_ENV: str(directory)},
                       args=["--workers", "2"]) as (url, proc, log):
        assert _directory_of(log) == directory
        assert not (directory / "counter_999999.db").exists()
        sent = _spread(url, frame, directory, 4)
        held = _hold_upload(url, frame)
        try:
            deadline = time.monotonic() + 30
            while not (holder := [pid for pid, seen in _per_process(directory).items()
                                  if seen["in_flight"][""] == 1]):
                assert time.monotonic() < deadline, "the held upload was never admitted"
                time.sleep(0.05)
            (victim,) = holder
            assert victim in _served(directory, "/v1/detect")
            assert _total(_scrape(url, directory)[0], "yolo3d_in_flight") == 1
            os.kill(victim, signal.SIGKILL)
            deadline = time.monotonic() + 30
            while _total(text := _scrape(url, directory)[0], "yolo3d_in_flight") != 0:
                assert time.monotonic() < deadline, "the killed worker's request stayed in flight"
                time.sleep(0.1)
            assert _total(text, "yolo3d_requests_total", endpoint="/v1/detect") == sent
        finally:
            held.close()
        survivors = set(_served(directory, "/v1/detect")) - {victim}
    assert proc.returncode == 0
    assert (directory / "notes.txt").exists()
    # Each worker that stopped, by a signal or by its shutdown, left no live gauge behind.
    left = {int(f.stem.rsplit("_", 1)[1]) for f in directory.glob("gauge_live*_*.db")}
    assert not left & (survivors | {victim}), left


def test_two_apps_in_one_process_count_apart(monkeypatch):
    """No directory: each app's metrics are its own (its own registry), and a scrape still has
    every family, HELP and TYPE first."""
    monkeypatch.delenv(MULTIPROC_ENV, raising=False)

    async def ask(app, n: int) -> str:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
            for _ in range(n):
                assert (await c.get("/healthz")).status_code == 200
            assert (await c.post("/v1/detect", content=b"x",
                                 headers={"content-type": "text/plain"})).status_code == 503
            return (await c.get("/metrics")).text

    one, two = create_app(Settings()), create_app(Settings())
    first, second = asyncio.run(ask(one, 3)), asyncio.run(ask(two, 1))
    assert _total(first, "yolo3d_requests_total", endpoint="/healthz", status="200") == 3
    assert _total(second, "yolo3d_requests_total", endpoint="/healthz", status="200") == 1
    for text in (first, second):
        assert _total(text, "yolo3d_requests_total", endpoint="/v1/detect", status="503") == 1
        for name, kind in (("yolo3d_requests_total", "counter"),
                           ("yolo3d_rejected_total", "counter"), ("yolo3d_in_flight", "gauge"),
                           ("yolo3d_stage_seconds", "histogram"),
                           ("yolo3d_request_seconds", "histogram")):
            assert f"# TYPE {name} {kind}\n" in text
        assert "_created" not in text


def test_a_directory_set_too_late_is_refused(monkeypatch, tmp_path):
    """PROMETHEUS_MULTIPROC_DIR set after prometheus-client was imported without it: the values
    would stay in this process's memory, where no other worker's scrape sees them."""
    monkeypatch.setenv(MULTIPROC_ENV, str(tmp_path))
    with pytest.raises(RuntimeError, match="before the process starts"):
        Metrics()
