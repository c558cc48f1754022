"""server/connections.py on a real `yolo3d serve`: a connection that sends nothing, or trickles
header lines, is closed once its head deadline passes (uvicorn alone kept them open without
end); a request whose head arrived in time is not cut by it, nor is one that takes its time
within the deadline; a keep-alive connection gets the deadline again after each response."""
from __future__ import annotations

import socket
import time
from urllib.parse import urlsplit

import pytest

from tests.serving import read_answer, serve, trickling

DEADLINE_S = 1.0
# Far above the deadline: a busy machine may be slow to close, never early (a lower bound is
# what the code guarantees; the upper one only keeps a broken deadline from hanging the test).
PATIENCE_S = 30.0


@pytest.fixture(scope="module")
def url():
    with serve(env={"YOLO3D_PROVIDER": "cpu", "YOLO3D_HEADER_TIMEOUT_S": str(DEADLINE_S)}) as u:
        yield u


def _connect(url: str) -> socket.socket:
    parts = urlsplit(url)
    s = socket.create_connection((parts.hostname, parts.port), timeout=PATIENCE_S)
    return s


def _closed_after(s: socket.socket, t0: float) -> float:
    """Read until the server closes the socket -> seconds since t0 (what it sent is dropped)."""
    while s.recv(4096):
        pass
    return time.monotonic() - t0


def test_a_silent_connection_is_closed_at_its_deadline(url):
    t0 = time.monotonic()
    socks = [_connect(url) for _ in range(8)]
    for s in socks:
        assert _closed_after(s, t0) >= DEADLINE_S * 0.9
        s.close()


def test_trickled_headers_do_not_keep_a_connection(url):
    s = _connect(url)
    t0 = time.monotonic()
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    with trickling(s):
        # Bytes keep coming, yet the head is never whole: closed all the same.
        assert _closed_after(s, t0) >= DEADLINE_S * 0.9
    s.close()


def test_a_head_in_time_is_served_and_its_body_is_not_cut(url):
    s = _connect(url)
    # The head arrives slowly but within the deadline: served.
    s.sendall(b"GET /healthz HTTP/1.1\r\n")
    time.sleep(DEADLINE_S / 4)
    s.sendall(b"Host: x\r\n\r\n")
    answer = read_answer(s)
    assert answer.startswith(b"HTTP/1.1 200") and b'"ok"' in answer
    s.close()

    # The head is whole; the body comes after the head deadline has passed: the request is
    # not the deadline's business (the body has its own, body_timeout_s, 30 s by default).
    s = _connect(url)
    s.sendall(b"POST /v1/detect HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream"
              b"\r\nContent-Length: 32\r\n\r\n")
    time.sleep(DEADLINE_S * 2)
    s.sendall(b"\0" * 32)
    answer = read_answer(s)
    assert answer.startswith(b"HTTP/1.1 200"), answer[:200]
    # After the response the connection is idle again, and the deadline is armed again.
    t0 = time.monotonic()
    assert _closed_after(s, t0) >= DEADLINE_S * 0.9
    s.close()
