"""A real `yolo3d serve` process on a free localhost port, for the tests of the service, the
client and the Docker image's command, and for the benchmarks that time a served model (so it
imports neither pytest nor the test configuration: the benchmarks' environments lack them)."""
from __future__ import annotations

import contextlib
import os
import re
import tempfile
import socket
import subprocess
import threading
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Iterator

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(url: str, proc: subprocess.Popen, timeout: float = 90.0) -> None:
    """Poll /readyz until 200; fail with the server's output if it exits or never gets ready."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with {proc.returncode}")
        try:
            with urllib.request.urlopen(f"{url}/readyz", timeout=2) as r:
                if r.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.2)
    raise RuntimeError(f"{url} not ready after {timeout} s")


@contextlib.contextmanager
def trickling(s: socket.socket, every: float = 0.1) -> Iterator[None]:
    """While inside, a thread sends `s` one more header line every `every` seconds (a head
    that never ends), until the block is left or the server closes the socket."""
    stop = threading.Event()

    def trickle() -> None:
        i = 0
        while not stop.wait(every):
            try:
                s.sendall(f"X-Slow-{i}: {i}\r\n".encode())
            except OSError:
                return
            i += 1

    sender = threading.Thread(target=trickle, daemon=True)
    sender.start()
    try:
        yield
    finally:
        stop.set()
        sender.join(5)


def read_answer(s: socket.socket) -> bytes:
    """The raw HTTP answer on `s`: read until the whole body its Content-Length announces has
    arrived, or the server closes (or resets) the connection. The socket's timeout bounds it."""
    data = b""
    while True:
        try:
            chunk = s.recv(65536)
        except ConnectionResetError:
            break
        if not chunk:
            break
        data += chunk
        head, sep, body = data.partition(b"\r\n\r\n")
        m = re.search(rb"content-length: *(\d+)", head, re.I)
        if sep and m and len(body) >= int(m.group(1)):
            break
    return data


@contextlib.contextmanager
def serve_process(env: dict | None = None, args: list[str] | None = None,
                  cwd: Path | None = None, python: str = sys.executable,
                  ready_timeout: float = 90.0) -> Iterator[tuple[str, subprocess.Popen, Path]]:
    """Run `python -m yolo3d.cli serve --port P [args]` -> (its base URL, the process, its log
    file); stopped with SIGTERM (and killed if it lingers) on exit, unless it already ended.
    RuntimeError with the end of its log when it exits or is not ready within ready_timeout s."""
    port = free_port()
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    if cwd is None:
        full_env["PYTHONPATH"] = str(REPO)
    # The log goes to a file: a pipe nobody reads fills up and blocks the server.
    log = tempfile.NamedTemporaryFile("w+", prefix="yolo3d-serve-", suffix=".log", delete=False)
    proc = subprocess.Popen([python, "-m", "yolo3d.cli", "serve", "--port", str(port),
                             *(args or [])], cwd=cwd or REPO, env=full_env,
                            stdout=log, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        try:
            wait_ready(url, proc, ready_timeout)
        except RuntimeError as e:
            log.seek(0)
            raise RuntimeError(f"{e}; its output:\n{log.read()[-4000:]}") from None
        yield url, proc, Path(log.name)
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        log.close()
        os.unlink(log.name)


@contextlib.contextmanager
def serve(env: dict | None = None, args: list[str] | None = None,
          cwd: Path | None = None, python: str = sys.executable) -> Iterator[str]:
    """As serve_process, yielding only the base URL."""
    with serve_process(env, args, cwd, python) as (url, _, _):
        yield url
