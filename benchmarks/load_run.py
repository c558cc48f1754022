"""A bounded load run of `yolo3d serve` on localhost: answers checked, overload refused, RSS.

    .venv/bin/python benchmarks/load_run.py [--duration 60] [--clients 8]      # load, fixed time
    .venv/bin/python benchmarks/load_run.py --requests 3000 [--clients 2]      # the memory check
    .venv/bin/python benchmarks/load_run.py --url http://HOST:PORT [--pid PID] # a running server
    .venv/bin/python benchmarks/load_run.py --workers 2 --duration 60          # 2 worker processes

Without --url it starts `yolo3d serve` itself on a free localhost port (the shipped bundle, CPU EP,
one inference at a time and a queue of --max-queue, 4 by default, so 8 clients overload it) and
stops it at the end.

`--clients` asyncio clients (httpx.AsyncClient, one connection each) POST the three real KITTI
frames (000000, 000001, 000002, round robin) as application/octet-stream, back to back:

- every 200 is checked against the in-process pipeline (`server.pipeline.Pipeline` on the
  server's provider and precision, each frame computed once before the run): the same number of
  detections, the same classes in the same order, scores within 1e-5 and boxes within 1e-4;
- every 503 must carry Retry-After (an integer >= 1) and say "busy"; the client then waits that
  many seconds, as a well-behaved client does (`--no-backoff`: retry at once);
- anything else is a failure: another status, a wrong answer, a connection error, or no answer
  within --timeout (a hang shows up here, not as a stuck script).

The server's RSS (VmRSS of /proc/PID/status) is sampled every second, with the number of
requests answered so far: RSS at the start (after the warm-up), after the first 10 % of the
requests, at the end, the maximum, and the slope of a least-squares line through the samples
from the 10 % mark on, in MB per 1000 requests (the first requests still grow the allocator's
arenas and onnxruntime's buffers), and the same from the 50 % mark on (a slope that falls
towards 0 is memory settling; a leak keeps its slope). At the end the server's own /metrics must
agree: as many 200s and 503s on /v1/detect as the clients counted, nothing in flight.

Exit status 1 on any failure or wrong answer. The load average is printed at the start and the end.
"""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.common import load_average  # noqa: E402
from tests.serving import serve_process  # noqa: E402
from yolo3d.model import kitti  # noqa: E402
from yolo3d.server.pipeline import Pipeline  # noqa: E402

SAMPLES = REPO / "samples" / "kitti"
FRAMES = ("000000", "000001", "000002")
OCTET = "application/octet-stream"
SCORE_ATOL, BOX_ATOL = 1e-5, 1e-4
BOX_KEYS = ("x", "y", "z", "l", "w", "h", "yaw")


def rss_mb(pid: int) -> float | None:
    """The resident set size in MB (VmRSS) of the process and all its descendants (the worker
    processes of `--workers N`), None when the process itself cannot be read."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    m = re.search(r"^VmRSS:\s+(\d+) kB", text, re.M)
    own = int(m.group(1)) / 1024 if m else 0.0
    return own + sum(rss_mb(child) or 0.0 for child in _children(pid))


def _children(pid: int) -> list[int]:
    """The pids of the process's children (of every one of its threads)."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


@dataclass
class Frame:
    id: str
    body: bytes
    points: int
    want: list  # [(class, score, box(7))] of the in-process pipeline


@dataclass
class Tally:
    lat200: list[float] = field(default_factory=list)
    lat503: list[float] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    wrong: list[str] = field(default_factory=list)
    answered: int = 0  # every request that got any answer or error, for the RSS samples
    sent: int = 0
    last_done: float = 0.0


def check_answer(data: dict, frame: Frame) -> str | None:
    """None if the answer's detections are the pipeline's, else what differs."""
    got = data.get("detections")
    if not isinstance(got, list) or len(got) != len(frame.want):
        return f"frame {frame.id}: {len(got) if isinstance(got, list) else got!r} detections, " \
               f"want {len(frame.want)}"
    for i, (d, (cls, score, box)) in enumerate(zip(got, frame.want)):
        if d.get("class") != cls:
            return f"frame {frame.id} detection {i}: class {d.get('class')!r}, want {cls!r}"
        if abs(d["score"] - score) > SCORE_ATOL:
            return f"frame {frame.id} detection {i}: score {d['score']}, want {score}"
        if np.max(np.abs(np.array([d[k] for k in BOX_KEYS]) - box)) > BOX_ATOL:
            return f"frame {frame.id} detection {i}: box differs from the pipeline's"
    return None


async def one_client(i: int, url: str, headers: dict, params: dict, frames: list[Frame],
                     args: argparse.Namespace, tally: Tally, stop_at: float | None) -> None:
    timeout = httpx.Timeout(args.timeout, connect=10.0)
    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
    async with httpx.AsyncClient(base_url=url, timeout=timeout, limits=limits,
                                 headers=headers) as c:
        k = i
        while True:
            if stop_at is not None and time.perf_counter() >= stop_at:
                return
            if args.requests is not None:
                if tally.sent >= args.requests:
                    return
            tally.sent += 1
            frame = frames[k % len(frames)]
            k += 1
            t0 = time.perf_counter()
            try:
                r = await c.post("/v1/detect", content=frame.body, params=params)
                status = r.status_code
                # Ray Serve's own refusal is text, not the service's JSON.
                data = (r.json() if "json" in r.headers.get("content-type", "")
                        else {"detail": r.text}) if r.content else {}
            except httpx.TimeoutException as e:
                tally.failures.append(f"no answer within {args.timeout} s ({type(e).__name__})")
                continue
            except (httpx.HTTPError, ValueError) as e:
                tally.failures.append(f"{type(e).__name__}: {e}")
                continue
            finally:
                tally.answered += 1
                tally.last_done = time.perf_counter()
            ms = (time.perf_counter() - t0) * 1e3
            if status == 200:
                tally.lat200.append(ms)
                why = check_answer(data, frame)
                if why:
                    tally.wrong.append(why)
            elif status == 503:
                tally.lat503.append(ms)
                retry = r.headers.get("retry-after", "")
                said = str(data.get("detail"))
                if not retry.isdigit() or int(retry) < 1 or not ("busy" in said
                                                                 or "backpressure" in said):
                    tally.failures.append(f"503 without a proper Retry-After ({retry!r}) or "
                                          f"detail ({data!r})")
                elif not args.no_backoff:
                    await asyncio.sleep(int(retry))
            else:
                tally.failures.append(f"status {status}: {str(data)[:200]}")


async def sample_rss(pid: int | None, tally: Tally, samples: list, done: asyncio.Event) -> None:
    while not done.is_set():
        if pid is not None and (mb := rss_mb(pid)) is not None:
            samples.append((tally.answered, mb))
        try:
            await asyncio.wait_for(done.wait(), timeout=1.0)
        except asyncio.TimeoutError:
            pass


def metric(text: str, name: str, **labels) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    pattern = ("^" + re.escape(name) + (r"\{" + re.escape(want) + r"\}" if labels else "")
               + r" (\S+)$")
    m = re.search(pattern, text, re.M)
    return float(m.group(1)) if m else 0.0


async def run(args: argparse.Namespace, url: str, pid: int | None, headers: dict,
              frames: list[Frame]) -> dict:
    params = {"score_threshold": args.score_threshold}
    async with httpx.AsyncClient(base_url=url, timeout=60, headers=headers) as c:
        for f in frames * args.warmup:  # one client, so never refused
            r = await c.post("/v1/detect", content=f.body, params=params)
            if r.status_code != 200 or check_answer(r.json(), f):
                sys.exit(f"warm-up: {r.status_code} {r.text[:300]}")
        before = (await c.get("/metrics")).text
    tally, samples, done = Tally(), [], asyncio.Event()
    sampler = asyncio.create_task(sample_rss(pid, tally, samples, done))
    await asyncio.sleep(0)  # the first sample: RSS at the start, after the warm-up
    t0 = time.perf_counter()
    stop_at = None if args.requests is not None else t0 + args.duration
    await asyncio.gather(*(one_client(i, url, headers, params, frames, args, tally, stop_at)
                           for i in range(args.clients)))
    wall = tally.last_done - t0
    done.set()
    await sampler
    if pid is not None and (mb := rss_mb(pid)) is not None:
        samples.append((tally.answered, mb))
    async with httpx.AsyncClient(base_url=url, timeout=60, headers=headers) as c:
        after = (await c.get("/metrics")).text
    if args.per_replica_metrics:  # Ray Serve: a scrape reaches one replica, not the total
        return {"tally": tally, "wall": wall, "samples": samples}
    detect = {"endpoint": "/v1/detect"}
    server = {s: metric(after, "yolo3d_requests_total", **detect, status=s)
              - metric(before, "yolo3d_requests_total", **detect, status=s) for s in ("200", "503")}
    if server["200"] != len(tally.lat200) or server["503"] != len(tally.lat503):
        tally.failures.append(f"the server counted {server} on /v1/detect, the clients "
                              f"{len(tally.lat200)} 200s and {len(tally.lat503)} 503s")
    if metric(after, "yolo3d_in_flight") != 0:
        tally.failures.append(f"yolo3d_in_flight is {metric(after, 'yolo3d_in_flight')} at the end")
    other = re.findall(r'yolo3d_requests_total\{endpoint="[^"]+",status="(5(?!03)\d\d)"\} (\S+)',
                       after)
    if other:
        tally.failures.append(f"the server answered 5xx other than 503: {other}")
    return {"tally": tally, "wall": wall, "samples": samples}


def rss_summary(samples: list[tuple[int, float]], total: int) -> dict | None:
    if len(samples) < 2:
        return None
    n = np.array([s[0] for s in samples], dtype=float)
    mb = np.array([s[1] for s in samples])
    tenth = int(np.argmax(n >= 0.1 * total))
    half = int(np.argmax(n >= 0.5 * total))

    def slope(i: int) -> float:  # MB per 1000 requests, least squares from sample i on
        if len(np.unique(n[i:])) < 2:
            return float("nan")
        return float(np.polyfit(n[i:], mb[i:], 1)[0]) * 1000

    return {"start": mb[0], "tenth": mb[tenth], "tenth_n": int(n[tenth]), "end": mb[-1],
            "max": mb.max(), "slope": slope(tenth), "slope_half": slope(half),
            "samples": len(samples)}


def pct(values: list[float], q: float) -> str:
    return f"{np.percentile(values, q):.1f}" if values else "-"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0,
                    help="seconds of load (default 60); ignored with --requests")
    ap.add_argument("--requests", type=int, default=None,
                    help="send exactly this many requests instead of running for --duration")
    ap.add_argument("--clients", type=int, default=None,
                    help="concurrent clients (default 8; 2 with --requests)")
    ap.add_argument("--timeout", type=float, default=60.0,
                    help="seconds a request may take before it counts as a hang (default 60)")
    ap.add_argument("--no-backoff", action="store_true",
                    help="retry a 503 at once instead of waiting its Retry-After")
    ap.add_argument("--score-threshold", type=float, default=0.3,
                    help="sent with every request (default 0.3: every frame has detections)")
    ap.add_argument("--warmup", type=int, default=2, help="rounds of the 3 frames before the clock")
    ap.add_argument("--url", default=None, help="load this running server instead of starting one")
    ap.add_argument("--pid", type=int, default=None, help="the --url server's pid, for its RSS")
    ap.add_argument("--api-key", default=os.environ.get("YOLO3D_API_KEY"),
                    help="bearer key (default $YOLO3D_API_KEY)")
    ap.add_argument("--provider", default="cpu", help="of the server started here (default cpu)")
    ap.add_argument("--model", default=None, help="bundle folder (default: the shipped one)")
    ap.add_argument("--max-concurrent", type=int, default=1, help="of the server started here")
    ap.add_argument("--max-queue", type=int, default=4,
                    help="of the server started here (default 4)")
    ap.add_argument("--retry-after", type=int, default=1, help="of the server started here")
    ap.add_argument("--per-replica-metrics", action="store_true",
                    help="with --url of a Ray Serve app: skip the check that /metrics agrees "
                         "with the clients (each replica counts its own requests)")
    ap.add_argument("--workers", type=int, default=1,
                    help="worker processes of the server started here (RSS: all of them)")
    ap.add_argument("--threads", type=int, default=None,
                    help="onnxruntime threads per session of the server started here (default: "
                         "all cores; with --workers 2 on 2 cores, 1 each)")
    ap.add_argument("--data", default=str(SAMPLES), help="KITTI root holding training/velodyne")
    ap.add_argument("--rss-csv", default=None, help="write the RSS samples (requests, MB) here")
    args = ap.parse_args()
    if args.clients is None:
        args.clients = 2 if args.requests is not None else 8
    if args.clients < 1 or (args.requests is not None and args.requests < 10):
        ap.error("--clients must be >= 1 and --requests >= 10")

    print(f"load average at start: {load_average()}  ({os.cpu_count()} CPUs)")
    headers = {"content-type": OCTET}
    if args.api_key:
        headers["authorization"] = f"Bearer {args.api_key}"
    with contextlib.ExitStack() as stack:
        started = not args.url
        if args.url:
            url, pid = args.url.rstrip("/"), args.pid
        else:
            env = {"YOLO3D_MAX_CONCURRENT": str(args.max_concurrent),
                   "YOLO3D_MAX_QUEUE": str(args.max_queue),
                   "YOLO3D_RETRY_AFTER_S": str(args.retry_after), "YOLO3D_LOG_LEVEL": "warning"}
            if args.api_key:
                env["YOLO3D_API_KEY"] = args.api_key
            serve_args = (["--provider", args.provider, "--workers", str(args.workers)]
                          + (["--threads", str(args.threads)] if args.threads else [])
                          + (["--model", args.model] if args.model else []))
            url, proc, _ = stack.enter_context(serve_process(env=env, args=serve_args,
                                                             ready_timeout=180))
            pid = proc.pid
        info = httpx.get(f"{url}/v1/model", headers=headers, timeout=30)
        info.raise_for_status()
        info = info.json()
        pipeline = Pipeline(args.model, provider=info["provider"], precision=info["precision"])
        if pipeline.bundle.hash != info["hash"]:
            sys.exit(f"the server runs bundle {info['hash']}, the reference here is "
                     f"{pipeline.bundle.hash} (pass --model)")
        frames = []
        for fid in FRAMES:
            path = Path(args.data) / "training" / "velodyne" / f"{fid}.bin"
            points = kitti.read_velodyne(path)
            det = pipeline.detect(points, score_threshold=args.score_threshold).detections
            want = [(pipeline.config.classes[c], float(s), np.asarray(b, dtype=float))
                    for b, s, c in zip(det.boxes, det.scores, det.classes)]
            frames.append(Frame(fid, path.read_bytes(), len(points), want))
        del pipeline
        limits = info["limits"]
        print(f"model {info['name']} ({info['hash']}) on {info['runtime']}; server {url}"
              f"{' (started here)' if started else ''}, pid {pid if pid is not None else 'unknown'}; "
              f"max_concurrent {limits['max_concurrent']}, max_queue {limits['max_queue']}")
        print("frames: " + ", ".join(f"{f.id} ({f.points} points, {len(f.body)} bytes, "
                                     f"{len(f.want)} detections at {args.score_threshold})"
                                     for f in frames))
        mode = (f"{args.requests} requests" if args.requests is not None
                else f"{args.duration:g} s")
        print(f"{args.clients} clients, {mode}, timeout {args.timeout:g} s, "
              f"{'no backoff' if args.no_backoff else 'waiting Retry-After after a 503'}")
        out = asyncio.run(run(args, url, pid, headers, frames))

    t, wall = out["tally"], out["wall"]
    total = len(t.lat200) + len(t.lat503) + len(t.failures)
    bad = len(t.failures) + len(t.wrong)
    cols = ("clients", "duration s", "requests", "200", "503", "failures", "wrong answers",
            "200/s", "p50 200 ms", "p99 200 ms", "p50 503 ms", "p99 503 ms")
    row = (str(args.clients), f"{wall:.1f}", str(total), str(len(t.lat200)), str(len(t.lat503)),
           str(len(t.failures)), str(len(t.wrong)), f"{len(t.lat200) / wall:.2f}",
           pct(t.lat200, 50), pct(t.lat200, 99), pct(t.lat503, 50), pct(t.lat503, 99))
    print()
    print("| " + " | ".join(cols) + " |")
    print("| " + " | ".join(["---:"] * len(cols)) + " |")
    print("| " + " | ".join(row) + " |")
    rss = rss_summary(out["samples"], t.answered)
    if args.rss_csv and out["samples"]:
        Path(args.rss_csv).write_text("requests,rss_mb\n" + "".join(
            f"{n},{mb:.2f}\n" for n, mb in out["samples"]))
    print()
    if rss is None:
        print("server RSS: not measured (pass --pid with --url)")
    else:
        cols = ("RSS start MB", f"RSS after 10 % ({rss['tenth_n']} req) MB", "RSS end MB",
                "RSS max MB", "slope MB / 1000 req", "slope, 2nd half", "samples")
        row = (f"{rss['start']:.1f}", f"{rss['tenth']:.1f}", f"{rss['end']:.1f}",
               f"{rss['max']:.1f}", f"{rss['slope']:+.2f}", f"{rss['slope_half']:+.2f}",
               str(rss["samples"]))
        print("| " + " | ".join(cols) + " |")
        print("| " + " | ".join(["---:"] * len(cols)) + " |")
        print("| " + " | ".join(row) + " |")
    for what, items in (("failures", t.failures), ("wrong answers", t.wrong)):
        if items:
            print(f"\n{what} ({len(items)}), the first ones:")
            for line in items[:5]:
                print("  " + line)
    print(f"\nload average at end: {load_average()}")
    print("result: " + ("OK" if not bad else f"FAILED ({len(t.failures)} failures, "
                                              f"{len(t.wrong)} wrong answers)"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
