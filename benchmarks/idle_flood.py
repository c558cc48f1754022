"""An idle-connection flood against the service, three ways, side by side: how many of the idle
sockets the server still holds open after a while, and whether a real request is served while
they are open.

    python benchmarks/idle_flood.py [--sockets 200] [--deadline 5]

Each variant is a fresh uvicorn process serving create_app (the shipped bundle, CPU EP):
  uvicorn            uvicorn's own h11 protocol, as `yolo3d serve` ran before server/connections.py
  limit_concurrency  the same with uvicorn's limit_concurrency=64 (its advice for a flood)
  head deadline      server/connections.py's HeadDeadlineProtocol (what `yolo3d serve` runs)
The flood opens N sockets that never send a byte; then one real GET /v1/model is sent on a new
connection; the sockets still open are counted at 2x and 4x the deadline. Prints a table.
"""
from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from tests.serving import free_port  # noqa: E402

SERVER = """
import sys, uvicorn
from yolo3d.server.app import create_app
from yolo3d.server.settings import Settings
port, http, limit = int(sys.argv[1]), sys.argv[2], sys.argv[3]
uvicorn.run(create_app(Settings(provider="cpu", warmup_rounds=0)), port=port, log_level="error",
            http=http, timeout_keep_alive=5,
            limit_concurrency=int(limit) if limit != "none" else None)
"""
VARIANTS = {"uvicorn": ("h11", "none"), "limit_concurrency": ("h11", "64"),
            "head deadline": ("yolo3d.server.connections:HeadDeadlineProtocol", "none")}


def still_open(socks: list[socket.socket]) -> int:
    """How many of the sockets the server has not closed (a closed one reads EOF at once)."""
    n = 0
    for s in socks:
        s.setblocking(False)
        try:
            n += s.recv(1) != b""
        except BlockingIOError:
            n += 1  # nothing to read, not closed
        except OSError:
            pass
    return n


def run(variant: str, sockets: int, deadline: float) -> dict:
    http, limit = VARIANTS[variant]
    port = free_port()
    env = {**os.environ, "YOLO3D_HEADER_TIMEOUT_S": str(deadline)}
    proc = subprocess.Popen([sys.executable, "-c", SERVER, str(port), http, limit], cwd=REPO,
                            env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(600):
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        t0 = time.monotonic()
        socks = [socket.create_connection(("127.0.0.1", port)) for _ in range(sockets)]
        status = httpx.get(f"{url}/v1/model", timeout=30).status_code
        row = {"variant": variant, "real request": status}
        for k in (2, 4):
            time.sleep(max(0.0, t0 + k * deadline - time.monotonic()))
            row[f"open at {k * deadline:g} s"] = still_open(socks)
        for s in socks:
            s.close()
        return row
    finally:
        proc.terminate()
        proc.wait(30)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sockets", type=int, default=200)
    p.add_argument("--deadline", type=float, default=5.0, help="the head deadline, seconds")
    args = p.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}; {args.sockets} idle sockets; head deadline "
          f"{args.deadline:g} s")
    rows = [run(v, args.sockets, args.deadline) for v in VARIANTS]
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("| " + " | ".join("---" for _ in keys) + " |")
    for r in rows:
        print("| " + " | ".join(str(r[k]) for k in keys) + " |")


if __name__ == "__main__":
    main()
