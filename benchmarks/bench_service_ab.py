"""Two servers, one request at a time to each in turn: a served A/B that the machine's drift
cannot tilt.

    .venv/bin/python benchmarks/bench_service_ab.py --a OLD_CHECKOUT/.venv/bin/python \
        [--b .venv/bin/python] [--provider cpu] [--precision auto] [--requests 100]

Each of --a and --b is a Python whose `yolo3d` is the code to compare (a virtual environment
with that checkout installed, editable; its server runs from that checkout). Both servers are started on the same
bundle and runtime; then request i goes to A and request i + 1 to B, sequentially, one client,
so the two series sample the same minutes of the machine. Per server: the client's median
latency (send to parsed JSON) and frames per second from it, and the median of the server's own
stage times (`timings_ms`); then B / A. Speed between 25-second runs here drifts by about 5 %,
which alternating requests takes out; what it does not take out is that each server sees the
other's idle threads (onnxruntime's spin after a run), so it is a comparison, not an absolute
figure: bench_service.py gives those.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.common import cpu_name, load_average  # noqa: E402
from tests.serving import serve_process  # noqa: E402

SAMPLES = REPO / "samples" / "kitti"
STAGES = ("parse", "voxelize", "vfe", "3dnet", "decode_nms", "total")


def checkout_of(python: str) -> Path:
    """The checkout whose code `python` imports as yolo3d (asked from a neutral folder); its
    server runs from there, so that `python -m yolo3d.cli` finds that same code first."""
    out = subprocess.run([os.path.abspath(python), "-c", "import yolo3d.server, pathlib; "
                          "print(pathlib.Path(yolo3d.server.__file__).resolve().parents[1])"],
                         capture_output=True, text=True, cwd=tempfile.gettempdir())
    if out.returncode:
        raise SystemExit(f"{python} cannot import yolo3d: {out.stderr.strip()[-300:]}")
    return Path(out.stdout.strip())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--a", required=True, help="Python of the baseline (CHECKOUT/.venv/bin/python)")
    ap.add_argument("--b", default=sys.executable, help="Python of the change (default: this one)")
    ap.add_argument("--provider", default="cpu")
    ap.add_argument("--precision", default="auto")
    ap.add_argument("--requests", type=int, default=100, help="timed requests to each server")
    ap.add_argument("--frame", default="000001", help="KITTI frame id of samples/ (default 000001)")
    args = ap.parse_args()
    body = (SAMPLES / "training" / "velodyne" / f"{args.frame}.bin").read_bytes()
    serve_args = ["--provider", args.provider, "--precision", args.precision]
    print(f"{cpu_name()}, {os.cpu_count()} CPUs; load average {load_average()} at the start; "
          f"frame {args.frame}, {args.provider} {args.precision}, {args.requests} requests each")
    # absolute, not resolved: a venv's python is a link whose target is outside the venv
    pythons = {"A": os.path.abspath(args.a), "B": os.path.abspath(args.b)}
    where = {name: checkout_of(python) for name, python in pythons.items()}
    for name, python in pythons.items():
        print(f"{name}: {python} (the code of {where[name]})")
    latency = {name: [] for name in pythons}
    stages = {name: {s: [] for s in STAGES} for name in pythons}
    with serve_process(args=serve_args, python=pythons["A"], cwd=where["A"]) as (url_a, _, _), \
            serve_process(args=serve_args, python=pythons["B"], cwd=where["B"]) as (url_b, _, _):
        clients = {"A": httpx.Client(base_url=url_a, timeout=120),
                   "B": httpx.Client(base_url=url_b, timeout=120)}
        headers = {"content-type": "application/octet-stream"}
        for i in range(2 * (args.requests + 3)):
            name = "AB"[i % 2]
            t0 = time.perf_counter()
            r = clients[name].post("/v1/detect", content=body, headers=headers)
            data = r.json()
            dt = (time.perf_counter() - t0) * 1e3
            if r.status_code != 200:
                sys.exit(f"{name} answered {r.status_code}: {data}")
            if i >= 6:  # three warm-up requests each
                latency[name].append(dt)
                for s in STAGES:
                    stages[name][s].append(data["timings_ms"][s])
        for c in clients.values():
            c.close()
    med = {n: {"latency": float(np.median(latency[n])),
               **{s: float(np.median(v)) for s, v in stages[n].items()}} for n in pythons}
    cols = ("latency", *STAGES)
    print("\n| server | fps | " + " | ".join(f"{c} ms" for c in cols) + " |\n| --- |"
          + " ---: |" * (len(cols) + 1))
    for n in pythons:
        print(f"| {n} | {1e3 / med[n]['latency']:.2f} | "
              + " | ".join(f"{med[n][c]:.2f}" for c in cols) + " |")
    print("| B / A | " + f"{med['A']['latency'] / med['B']['latency']:.3f} | "
          + " | ".join(f"{med['B'][c] / med['A'][c]:.3f}" for c in cols) + " |")
    print(f"\nload average {load_average()} at the end")


if __name__ == "__main__":
    main()
