"""End-to-end latency and throughput of `yolo3d serve` on a real KITTI frame, beside the bare graphs.

    .venv/bin/python benchmarks/bench_service.py [--requests 40] [--provider cpu] [--precision auto]
                                                 [--url http://HOST:PORT] [--frame 000001]

Without --url it starts `yolo3d serve` itself on a free localhost port (and stops it at the end).
Each request POSTs the frame's .bin as application/octet-stream, the way a client would.

- Sequential (1 client): latency p50 / p99 as the client measures it (send to parsed JSON).
- 1, 2 and 4 concurrent clients (threads, one keep-alive connection each): requests per second,
  latency, and the median of the server's own `timings_ms` per stage; `queue` is the server's
  total minus its stages (waiting for the inference slot), `http` the client's latency minus the
  server's total (connection, transfer, JSON, the event loop).
- The bare model, measured in the same run: the bundle's two ONNX graphs through
  `server.pipeline.Pipeline` in-process on the server's runtime (median vfe + 3dnet), half of
  the rounds before the HTTP runs and half after.
- Service overhead = (end-to-end p50 - bare graphs) / end-to-end p50; the target for the fast
  preset is < 15 %. And the served time against the 3dnet graph's own (end-to-end p50 / bare
  3dnet): what is left around the one stage that is near this CPU's peak (goal <= 1.4).

The load average is printed at the start and the end: the numbers mean little on a busy machine.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.common import load_average  # noqa: E402
from tests.serving import serve_process  # noqa: E402
from yolo3d.model import kitti  # noqa: E402
from yolo3d.server.pipeline import STAGES, Pipeline  # noqa: E402

SAMPLES = REPO / "samples" / "kitti"
SERVER_STAGES = ("parse", *STAGES)  # parse, voxelize, vfe, 3dnet, decode_nms
CLIENTS = (1, 2, 4)
WARMUP = 3


def run_clients(url: str, body: bytes, headers: dict, clients: int, requests: int) -> dict:
    """`requests` POSTs shared among `clients` threads -> latencies, server timings, wall time."""
    per = [requests // clients + (i < requests % clients) for i in range(clients)]
    latencies: list[float] = []
    timings: list[dict] = []
    refused = [0]
    errors: list[str] = []
    lock = threading.Lock()
    barrier = threading.Barrier(clients + 1)

    def worker(n: int) -> None:
        with httpx.Client(base_url=url, timeout=120, headers=headers) as c:
            for _ in range(WARMUP if clients == 1 else 1):  # a warm connection before the clock
                c.post("/v1/detect", content=body)
            barrier.wait()
            for _ in range(n):
                t0 = time.perf_counter()
                r = c.post("/v1/detect", content=body)
                data = r.json()
                dt = (time.perf_counter() - t0) * 1e3
                with lock:
                    if r.status_code == 200:
                        latencies.append(dt)
                        timings.append(data["timings_ms"])
                    elif r.status_code == 503:
                        refused[0] += 1
                    else:
                        errors.append(f"{r.status_code}: {data}")

    threads = [threading.Thread(target=worker, args=(n,)) for n in per]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    if errors:
        sys.exit(f"unexpected answers: {errors[:3]}")
    return {"clients": clients, "latency": np.array(latencies), "timings": timings, "wall": wall,
            "refused": refused[0]}


def bare_graphs(pipeline: Pipeline, points: np.ndarray, rounds: int) -> list[dict]:
    return [pipeline.detect(points).timings_ms for _ in range(rounds)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--requests", type=int, default=40,
                    help="timed requests per concurrency level, and bare-model rounds (default 40)")
    ap.add_argument("--provider", default="cpu", help="auto, cuda, openvino or cpu (default cpu)")
    ap.add_argument("--precision", default="auto", help="auto, fp32, fp16, bf16 or int8")
    ap.add_argument("--model", default=None, help="bundle folder (default: the shipped one)")
    ap.add_argument("--url", default=None,
                    help="benchmark this running server instead of starting one")
    ap.add_argument("--api-key", default=os.environ.get("YOLO3D_API_KEY"),
                    help="bearer key of a --url server (default $YOLO3D_API_KEY)")
    ap.add_argument("--frame", default="000001", help="KITTI frame id (default 000001)")
    ap.add_argument("--data", default=str(SAMPLES), help="KITTI root holding training/velodyne")
    args = ap.parse_args()
    if args.requests < 4:
        ap.error("--requests must be at least 4")

    print(f"load average at start: {load_average()}  ({os.cpu_count()} CPUs)")
    path = Path(args.data) / "training" / "velodyne" / f"{args.frame}.bin"
    body = path.read_bytes()
    points = kitti.read_velodyne(path)
    headers = {"content-type": "application/octet-stream"}
    if args.api_key:
        headers["authorization"] = f"Bearer {args.api_key}"

    with contextlib.ExitStack() as stack:
        started = not args.url
        if args.url:
            url = args.url.rstrip("/")
        else:
            serve_args = ["--provider", args.provider, "--precision", args.precision]
            url, _, _ = stack.enter_context(serve_process(
                args=serve_args + (["--model", args.model] if args.model else []),
                ready_timeout=120))
        info = httpx.get(f"{url}/v1/model", headers=headers, timeout=30)
        info.raise_for_status()
        info = info.json()
        # The bare model on the server's own runtime (what auto resolved to over there).
        pipeline = Pipeline(args.model, provider=info["provider"], precision=info["precision"])
        if pipeline.bundle.hash != info["hash"]:
            print(f"warning: the server runs bundle {info['hash']}, the bare model here is "
                  f"{pipeline.bundle.hash} (pass --model)")
        print(f"model {info['name']} ({info['preset']} preset, {info['hash']}) on {info['runtime']}; "
              f"frame {args.frame}: {len(points)} points, {len(body)} bytes; server {url}"
              f"{' (started here)' if started else ''}; limits {info['limits']}")

        pipeline.warmup(WARMUP)
        half = args.requests // 2
        bare = bare_graphs(pipeline, points, half)
        levels = [run_clients(url, body, headers, c, args.requests) for c in CLIENTS]
        bare += bare_graphs(pipeline, points, args.requests - half)

    cols = ("clients", "req/s", "p50 ms", "p99 ms", *SERVER_STAGES, "queue", "http", "503s")
    print()
    print("| " + " | ".join(cols) + " |")
    print("| " + " | ".join(["---:"] * len(cols)) + " |")
    for lv in levels:
        t = lv["timings"]
        med = {s: float(np.median([x[s] for x in t])) for s in (*SERVER_STAGES, "total")}
        queue = float(np.median([x["total"] - sum(x[s] for s in SERVER_STAGES) for x in t]))
        http = float(np.median(lv["latency"] - np.array([x["total"] for x in t])))
        row = [str(lv["clients"]), f"{len(lv['latency']) / lv['wall']:.2f}",
               f"{np.percentile(lv['latency'], 50):.1f}", f"{np.percentile(lv['latency'], 99):.1f}",
               *(f"{med[s]:.1f}" for s in SERVER_STAGES), f"{queue:.1f}", f"{http:.1f}",
               str(lv["refused"])]
        print("| " + " | ".join(row) + " |")

    seq = levels[0]
    e2e = float(np.percentile(seq["latency"], 50))
    graphs = float(np.median([b["vfe"] + b["3dnet"] for b in bare]))
    overhead = (e2e - graphs) / e2e
    print()
    print(f"bare graphs in-process (vfe + 3dnet, median of {len(bare)}): {graphs:.1f} ms "
          f"(vfe {np.median([b['vfe'] for b in bare]):.1f}, "
          f"3dnet {np.median([b['3dnet'] for b in bare]):.1f}); whole in-process pipeline "
          f"{np.median([b['total'] for b in bare]):.1f} ms")
    print(f"end-to-end p50, sequential over HTTP: {e2e:.1f} ms")
    net = float(np.median([b["3dnet"] for b in bare]))
    print(f"served / 3dnet graph (end-to-end p50 / bare 3dnet median): {e2e / net:.2f} "
          f"(issue 18's goal: at most 1.4)")
    print(f"service overhead (end-to-end - bare graphs) / end-to-end: {100 * overhead:.1f} % "
          f"(target < 15 % for the fast preset: {'met' if overhead < 0.15 else 'NOT met'})")
    print(f"sequential: {len(seq['latency']) / seq['wall']:.2f} frames per second "
          f"({len(seq['latency'])} requests in {seq['wall']:.1f} s)")
    print(f"load average at end: {load_average()}")


if __name__ == "__main__":
    main()
