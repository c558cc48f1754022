"""Faults the service must survive: real `yolo3d serve` processes, real KITTI frames, raw sockets.

What tests/server/test_app.py already proves is not repeated here (bad input, the API key on
/v1/detect and /v1/model, overload 503, one request drained on SIGTERM, a stalled upload 408, a
graph whose bytes changed). This file adds:

- bundles that pass the hash check but cannot be served (a manifest config the graphs were not
  exported with, the two graphs swapped, a truncated graph, each with its hash fixed up) and
  bundles the command refuses before binding (model.json missing, truncated, of another format,
  an invalid config; a graph file missing; not a folder): non-zero exit, the reason in the output;
- SIGTERM with several requests in flight, queued ones included: the listener closes, all of
  them are answered correctly, exit status 0;
- a client that disconnects mid-upload (FIN or RST, raw and multipart) and a slow-loris client
  that trickles its body: the inference slot is freed (the server runs with one slot and no
  queue, so a slot still held would make the next request a 503), the process stays up;
  idle connections and trickled headers never take the slot;
- the API key guards every route the app has except /healthz, /readyz, /metrics and the docs;
- a request cannot make the server open a file (path-like parameters are 422, a part's filename
  is never opened) and nothing the server imports calls a deserialiser (a source scan);
- memory: RSS of the server process after 100 and after 500 requests (real frames, out-of-range
  clouds and refusals mixed) grows by less than a generous bound.

Nothing is timed: waits are bounded (generous) only so that a hang fails instead of blocking.
"""
from __future__ import annotations

import ast
import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import KITTI_SAMPLES, REPO, SAMPLE_IDS
from tests.serving import free_port, read_answer, serve_process, trickling
from yolo3d.model import kitti
from yolo3d.server.bundle import DEFAULT_BUNDLE, sha256
from yolo3d.server.pipeline import Pipeline

KEY = "fault-key"
AUTH = {"authorization": f"Bearer {KEY}"}
OCTET = {"content-type": "application/octet-stream"}
THRESHOLD = 0.3  # every sample frame has detections at this score
BODY_TIMEOUT_S = 5
HANG_S = 90  # a bound on every wait: reaching it means something hung
TIMEOUT = httpx.Timeout(HANG_S)
# The routes that are open by design; everything else the app serves needs the key.
# The Open Inference Protocol's server metadata and health are open, as /healthz and /readyz.
OPEN_ROUTES = {"/healthz", "/readyz", "/metrics", "/v2", "/v2/health/live", "/v2/health/ready"}
DOCS_ROUTES = {"/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"}


# ---- servers -------------------------------------------------------------------------------

def _server(env: dict | None = None, args: list[str] | None = None):
    """`yolo3d serve` (CPU EP) on a free port -> (url, the process, its log file)."""
    return serve_process({"YOLO3D_PROVIDER": "cpu", **(env or {})}, args)


@pytest.fixture(scope="module")
def guarded():
    """API key, one inference slot and no queue (a slot that is not freed shows up as a 503 for
    the next request), a short upload deadline."""
    env = {"YOLO3D_API_KEY": KEY, "YOLO3D_MAX_CONCURRENT": "1", "YOLO3D_MAX_QUEUE": "0",
           "YOLO3D_BODY_TIMEOUT_S": str(BODY_TIMEOUT_S)}
    with _server(env) as (url, proc, _):
        yield url, proc


@pytest.fixture(scope="module")
def pipeline() -> Pipeline:
    return Pipeline(provider="cpu")


class Frame:
    def __init__(self, root: Path, frame_id: str, pipeline: Pipeline):
        path = kitti.FramePaths(root, frame_id).velodyne
        self.id = frame_id
        self.bin = Path(path).read_bytes()
        self.points = kitti.read_velodyne(path)
        det = pipeline.detect(self.points, score_threshold=THRESHOLD).detections
        self.want = [(pipeline.config.classes[c], float(s), np.asarray(b, float))
                     for b, s, c in zip(det.boxes, det.scores, det.classes)]
        assert self.want  # a real comparison, not two empty lists


@pytest.fixture(scope="module")
def frames(kitti_root, pipeline) -> list[Frame]:
    return [Frame(kitti_root, f, pipeline) for f in SAMPLE_IDS]


# ---- helpers -------------------------------------------------------------------------------

def _same(answer: httpx.Response, frame: Frame) -> None:
    """A 200 whose detections are the in-process pipeline's for this frame."""
    assert answer.status_code == 200, (answer.status_code, answer.text)
    got = answer.json()["detections"]
    assert [d["class"] for d in got] == [w[0] for w in frame.want]
    for d, (_, score, box) in zip(got, frame.want):
        assert abs(d["score"] - score) <= 1e-5
        np.testing.assert_allclose([d[k] for k in ("x", "y", "z", "l", "w", "h", "yaw")], box,
                                   rtol=0, atol=1e-5)


def _detect(url: str, frame: Frame, **headers) -> httpx.Response:
    return httpx.post(f"{url}/v1/detect", content=frame.bin, params={"score_threshold": THRESHOLD},
                      headers={**OCTET, **AUTH, **headers}, timeout=TIMEOUT)


def _metric(url: str, name: str, **labels) -> float:
    text = httpx.get(f"{url}/metrics", timeout=TIMEOUT).text
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    pattern = ("^" + re.escape(name) + (r"\{" + re.escape(want) + r"\}" if labels else "")
               + r" (\S+)$")
    m = re.search(pattern, text, re.M)
    return float(m.group(1)) if m else 0.0


def _wait_in_flight(url: str, n: int) -> None:
    deadline = time.monotonic() + HANG_S
    while _metric(url, "yolo3d_in_flight") != n:
        assert time.monotonic() < deadline, f"yolo3d_in_flight never became {n}"
        time.sleep(0.05)


def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=HANG_S)


def _head(url: str, length: int, ctype: str = "application/octet-stream") -> bytes:
    """The request line and headers of a /v1/detect POST with the key, declaring `length`."""
    port = url.rsplit(":", 1)[1]
    lines = [f"POST /v1/detect?score_threshold={THRESHOLD} HTTP/1.1", f"Host: 127.0.0.1:{port}",
             f"Content-Type: {ctype}", f"Content-Length: {length}",
             f"Authorization: {AUTH['authorization']}"]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def _read_answer(s: socket.socket) -> tuple[int, dict, bytes]:
    """-> (status, headers, body) of the answer on `s`; the socket's timeout bounds the wait."""
    data = read_answer(s)
    head, _, body = data.partition(b"\r\n\r\n")
    assert head, "the connection closed without an answer"
    status_line, *header_lines = head.decode().split("\r\n")
    headers = dict(line.split(": ", 1) for line in header_lines)
    return int(status_line.split(" ")[1]), {k.lower(): v for k, v in headers.items()}, body


def _multipart_parts(boundary: str = "faultboundary") -> tuple[bytes, bytes, str]:
    """(what goes before the points' bytes, what goes after, the content type)."""
    prefix = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"points\"; "
              f"filename=\"frame.bin\"\r\nContent-Type: application/octet-stream\r\n\r\n").encode()
    return prefix, f"\r\n--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def _rss_mb(pid: int) -> float:
    m = re.search(r"^VmRSS:\s+(\d+) kB", Path(f"/proc/{pid}/status").read_text(), re.M)
    assert m, f"no VmRSS for pid {pid}"
    return int(m.group(1)) / 1024


# ---- bundles that cannot be served ---------------------------------------------------------

def _edit_manifest(bundle: Path, fn) -> None:
    path = bundle / "model.json"
    manifest = json.loads(path.read_text())
    fn(manifest)
    path.write_text(json.dumps(manifest, indent=2))


def _fix_hash(bundle: Path, file: str) -> None:
    def fix(manifest):
        for variant in manifest["graphs"].values():
            for entry in variant.values():
                if entry["file"] == file:
                    entry["sha256"] = sha256(bundle / file)
    _edit_manifest(bundle, fix)


def _other_config(b: Path) -> None:
    # The graphs still hash right, but were exported with score_threshold 0.5, not 0.4.
    _edit_manifest(b, lambda m: m["config"].update(score_threshold=0.4))


def _swapped_graphs(b: Path) -> None:
    # vfe.onnx replaced by the 3dnet graph of the same export: same config in its metadata.
    (b / "vfe.onnx").write_bytes((b / "3dnet.onnx").read_bytes())
    _fix_hash(b, "vfe.onnx")


def _truncated_graph(b: Path) -> None:
    raw = (b / "3dnet.onnx").read_bytes()
    (b / "3dnet.onnx").write_bytes(raw[:len(raw) // 2])
    _fix_hash(b, "3dnet.onnx")


def _no_manifest(b: Path) -> None:
    (b / "model.json").unlink()


def _truncated_manifest(b: Path) -> None:
    raw = (b / "model.json").read_bytes()
    (b / "model.json").write_bytes(raw[:len(raw) // 3])


def _other_format(b: Path) -> None:
    _edit_manifest(b, lambda m: m.update(format="yolo3d-bundle-0"))


def _invalid_config(b: Path) -> None:
    _edit_manifest(b, lambda m: m["config"].update(max_voxels=-5))


def _graph_missing(b: Path) -> None:
    (b / "vfe.onnx").unlink()


def _a_file(b: Path) -> None:
    shutil.rmtree(b)
    b.write_bytes(b"not a bundle")


# name, damage, exit status (None: any non-zero), words that must be in the output.
# The first three pass the hash check and fail when the pipeline loads the graphs; every one is
# refused by the command before the port is bound (exit 2, one line, no traceback).
BUNDLE_FAULTS = [
    ("graphs exported with another config", _other_config, 2,
     ["vfe.onnx was exported with another config than the manifest's"]),
    ("vfe.onnx is the 3dnet graph", _swapped_graphs, 2,
     ["vfe.onnx is the '3dnet' graph, not the vfe graph"]),
    ("truncated 3dnet.onnx, hash fixed up", _truncated_graph, 2,
     ["3dnet.onnx could not be loaded by onnxruntime"]),
    ("model.json missing", _no_manifest, 2, ["has no model.json"]),
    ("model.json truncated", _truncated_manifest, 2, ["model.json is not readable JSON"]),
    ("model.json of another format", _other_format, 2, ["format 'yolo3d-bundle-0'", "expected"]),
    ("invalid config", _invalid_config, 2, ["the config is not valid", "max_voxels"]),
    ("a graph file missing", _graph_missing, 2, ["'vfe.onnx' is missing"]),
    ("a file, not a folder", _a_file, 2, ["is not a folder"]),
]


@pytest.mark.parametrize("case", [c[0] for c in BUNDLE_FAULTS])
def test_a_bad_bundle_exits_non_zero_with_the_reason(case, tmp_path):
    _, damage, status, words = next(c for c in BUNDLE_FAULTS if c[0] == case)
    bundle = tmp_path / "bundle"
    shutil.copytree(DEFAULT_BUNDLE, bundle)
    damage(bundle)
    r = subprocess.run([sys.executable, "-m", "yolo3d.cli", "serve", "--model", str(bundle),
                        "--port", str(free_port()), "--provider", "cpu"], cwd=REPO,
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    out = r.stdout + r.stderr
    assert r.returncode != 0, out
    if status is not None:
        assert r.returncode == status, out
        assert "Traceback" not in out and len(r.stderr.strip().splitlines()) == 1, out
        assert r.stderr.startswith("yolo3d serve: error: model bundle") or \
            r.stderr.startswith("yolo3d serve: error: " + str(bundle)), out
    else:
        # One log line says why, before uvicorn's own report of the failed start-up.
        reason = next((line for line in out.splitlines() if "cannot serve:" in line), "")
        assert reason.startswith("ERROR: cannot serve: "), out
        words = [w for w in words if w != "cannot serve:"]
        out = reason
    for w in words:
        assert w in out, (w, out)
    assert "Uvicorn running" not in out and "Application startup complete" not in out


# ---- SIGTERM with several requests in flight -----------------------------------------------

def _held_upload(data: bytes, release: threading.Event):
    yield data[:4096]
    release.wait(HANG_S)
    yield data[4096:]


def test_sigterm_drains_queued_requests_and_stops_accepting(frames):
    """Three requests admitted (one runs at a time, the others queue): SIGTERM closes the
    listener at once, yet all three are answered in full and the exit status is 0."""
    with _server({"YOLO3D_MAX_CONCURRENT": "1", "YOLO3D_MAX_QUEUE": "8"}) as (url, proc, log):
        release = threading.Event()
        results: dict[str, object] = {}

        def post(frame: Frame) -> None:
            try:
                with httpx.Client(timeout=TIMEOUT) as c:
                    results[frame.id] = c.post(f"{url}/v1/detect",
                                               content=_held_upload(frame.bin, release),
                                               params={"score_threshold": THRESHOLD},
                                               headers=OCTET)
            except httpx.HTTPError as e:
                results[frame.id] = e

        threads = [threading.Thread(target=post, args=(f,), daemon=True) for f in frames]
        try:
            for t in threads:
                t.start()
            _wait_in_flight(url, len(frames))
            proc.send_signal(signal.SIGTERM)
            # The listener closes while the three are still uploading.
            deadline = time.monotonic() + HANG_S
            while True:
                try:
                    _connect(url).close()
                except ConnectionRefusedError:
                    break
                assert time.monotonic() < deadline, "still accepting connections after SIGTERM"
                time.sleep(0.05)
            assert not results and proc.poll() is None
        finally:
            release.set()
        for t in threads:
            t.join(HANG_S)
        assert not any(t.is_alive() for t in threads)
        for f in frames:
            assert isinstance(results[f.id], httpx.Response), results[f.id]
            _same(results[f.id], f)
        assert proc.wait(HANG_S) == 0
        assert "Shutting down" in log.read_text()


# ---- disconnects and slow clients ----------------------------------------------------------

@pytest.mark.parametrize("body", ["raw", "multipart"])
@pytest.mark.parametrize("how", ["close", "reset"])
def test_a_client_that_disconnects_mid_upload_frees_its_slot(guarded, frames, body, how):
    url, proc = guarded
    f = frames[1]
    prefix, suffix, ctype = (b"", b"", OCTET["content-type"]) if body == "raw" else \
        _multipart_parts()
    before = {r: _metric(url, "yolo3d_rejected_total", reason=r) for r in ("400", "408")}
    s = _connect(url)
    s.sendall(_head(url, len(prefix) + len(f.bin) + len(suffix), ctype) + prefix + f.bin[:65536])
    _wait_in_flight(url, 1)  # admitted: it holds the only slot
    if how == "reset":
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    s.close()
    _wait_in_flight(url, 0)
    # Freed because the disconnect was seen (a 400 counted), not by the upload deadline.
    assert _metric(url, "yolo3d_rejected_total", reason="400") == before["400"] + 1
    assert _metric(url, "yolo3d_rejected_total", reason="408") == before["408"]
    assert proc.poll() is None
    _same(_detect(url, f), f)  # one slot, no queue: a slot still held would make this a 503


def test_a_slow_loris_upload_is_cut_off_and_frees_its_slot(guarded, frames):
    """A body trickled 256 bytes at a time (all of it would take many minutes) is refused with
    408 at the upload deadline, although bytes keep arriving."""
    url, proc = guarded
    f = frames[2]
    s = _connect(url)
    s.sendall(_head(url, len(f.bin)))
    stop = threading.Event()
    sent = [0]

    def trickle():
        for i in range(0, len(f.bin), 256):
            if stop.wait(0.1):
                return
            try:
                s.sendall(f.bin[i:i + 256])
            except OSError:
                return
            sent[0] = i + 256

    sender = threading.Thread(target=trickle, daemon=True)
    sender.start()
    try:
        _wait_in_flight(url, 1)
        busy = _detect(url, f)  # the trickler holds the only slot meanwhile
        assert busy.status_code == 503 and busy.headers["retry-after"] == "1", busy.text
        status, _, answer = _read_answer(s)  # bounded by the socket's timeout
        assert sent[0] < len(f.bin) // 2  # answered long before the trickle could have ended
    finally:
        stop.set()
        sender.join(HANG_S)
        s.close()
    assert status == 408, answer
    assert f"within {BODY_TIMEOUT_S} s" in json.loads(answer)["detail"]
    _wait_in_flight(url, 0)
    assert proc.poll() is None
    _same(_detect(url, f), f)


def test_idle_connections_and_trickled_headers_do_not_take_the_slot(guarded, frames):
    """Connections that never finish their headers are not requests yet: the one slot stays
    free for a real one while they are open (until their head deadline closes them,
    tests/server/test_connections.py)."""
    url, _ = guarded
    idle = [_connect(url) for _ in range(4)]
    slow = _connect(url)
    slow.sendall(f"POST /v1/detect HTTP/1.1\r\nHost: x\r\n"
                 f"Authorization: {AUTH['authorization']}\r\n".encode())
    try:
        with trickling(slow):
            for f in frames:
                _same(_detect(url, f), f)
            assert _metric(url, "yolo3d_in_flight") == 0
    finally:
        for s in [*idle, slow]:
            s.close()


# ---- the API key on every route ------------------------------------------------------------

def test_the_api_key_guards_every_route_but_health_and_docs(guarded):
    url, _ = guarded
    schema = httpx.get(f"{url}/openapi.json", timeout=TIMEOUT).json()
    routes = [(path, method.upper()) for path, ops in schema["paths"].items() for method in ops]
    guarded_routes = [(p, m) for p, m in routes if p not in OPEN_ROUTES]
    assert OPEN_ROUTES <= {p for p, _ in routes}
    assert {("/v1/detect", "POST"), ("/v1/model", "GET")} <= set(guarded_routes)
    with httpx.Client(base_url=url, timeout=TIMEOUT) as c:
        model = c.get("/v1/model", headers=AUTH).json()
        for template, method in guarded_routes:
            # The Open Inference Protocol's paths name the model and its version (the hash).
            path = template.format(name=model["name"], version=model["hash"])
            for headers in ({}, {"authorization": "Bearer wrong"}, {"authorization": KEY},
                            {"authorization": f"Basic {KEY}"}):
                r = c.request(method, path, content=b"", headers={**OCTET, **headers})
                assert r.status_code == 401, (method, path, headers, r.status_code, r.text)
                assert r.headers["www-authenticate"] == "Bearer"
                # /v2 answers in the protocol's shape, {"error": ...}
                assert "API key" in r.json()["error" if path.startswith("/v2") else "detail"]
            ok = c.request(method, path, content=b"", headers={**OCTET, **AUTH})
            # With the key, the request itself is judged: an empty body is an empty cloud for
            # /v1/detect (200) and not an inference request for /v2 (400).
            want = 400 if path.endswith("/infer") else 200
            assert ok.status_code == want, (method, path, ok.text)
        for path in sorted(OPEN_ROUTES | {"/docs", "/openapi.json"}):
            assert c.get(path).status_code == 200, path
    # No route escapes the schema (include_in_schema=False) and so this check: the app's own
    # route table holds only the schema's paths and FastAPI's docs pages. iter_route_contexts
    # walks the included routers too (app.routes holds them unexpanded).
    from fastapi.routing import iter_route_contexts

    from yolo3d.server.app import create_app
    from yolo3d.server.settings import Settings

    app = create_app(Settings(api_key=KEY))
    served = {route.path for route in iter_route_contexts(app.routes)}
    assert served - set(schema["paths"]) <= DOCS_ROUTES, served - set(schema["paths"])


# ---- no file loading from requests ---------------------------------------------------------

def test_a_request_cannot_name_a_file_to_load(guarded, frames):
    url, _ = guarded
    f = frames[0]
    other = str(kitti.FramePaths(KITTI_SAMPLES, "000001").velodyne)
    with httpx.Client(base_url=url, timeout=TIMEOUT, headers=AUTH) as c:
        for name in ("model", "path", "bundle", "file", "checkpoint", "config", "url", "points"):
            for value in (str(DEFAULT_BUNDLE), other, "/etc/passwd"):
                r = c.post("/v1/detect", params={name: value}, content=f.bin, headers=OCTET)
                assert r.status_code == 422, (name, r.text)
                assert r.json()["detail"] == f"invalid request: {name}: unknown parameter"
        # /v1/model takes no parameters: one naming a file changes nothing in its answer.
        plain = c.get("/v1/model").json()
        assert c.get("/v1/model", params={"path": other, "model": "/etc"}).json() == plain
        # A part's filename is a label, never opened: the bytes sent are the cloud.
        few = f.points[:1000]
        r = c.post("/v1/detect",
                   files={"points": (other, few.tobytes(), "application/octet-stream")})
        assert r.status_code == 200, r.text
        assert r.json()["points"]["received"] == 1000
        r = c.post("/v1/detect", files={"points": (other, b"", "application/octet-stream"),
                                        "calib": ("/etc/passwd", b"not a calib", "text/plain")})
        assert r.status_code == 400 and "calib" in r.json()["detail"], r.text


UNSAFE_MODULES = {"pickle", "_pickle", "cPickle", "dill", "cloudpickle", "joblib", "marshal",
                  "shelve", "torch"}
UNSAFE_CALLS = {"eval", "exec", "__import__", "importlib.import_module", "np.load", "numpy.load",
                "torch.load", "yaml.load", "yaml.unsafe_load", "pickle.load", "pickle.loads"}


def _dotted(node: ast.AST) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return ""


def _unsafe(source: str, name: str) -> list[str]:
    """Deserialisers and dynamic code in `source`: imports of pickle-like modules, calls of
    np.load (unless it says allow_pickle=False: then it reads plain arrays only) / eval /
    exec / __import__ ..., and any allow_pickle keyword that is not False."""
    found = []
    for node in ast.walk(ast.parse(source, name)):
        if isinstance(node, ast.Import):
            found += [f"{name}:{node.lineno} import {a.name}" for a in node.names
                      if a.name.split(".")[0] in UNSAFE_MODULES]
        elif isinstance(node, ast.ImportFrom) and node.module and \
                node.module.split(".")[0] in UNSAFE_MODULES:
            found.append(f"{name}:{node.lineno} from {node.module} import")
        elif isinstance(node, ast.Call):
            no_pickle = any(kw.arg == "allow_pickle" and isinstance(kw.value, ast.Constant)
                            and kw.value.value is False for kw in node.keywords)
            if _dotted(node.func) in UNSAFE_CALLS and not (
                    no_pickle and _dotted(node.func) in ("np.load", "numpy.load")):
                found.append(f"{name}:{node.lineno} {_dotted(node.func)}()")
            for kw in node.keywords:
                if kw.arg == "allow_pickle" and not (isinstance(kw.value, ast.Constant)
                                                     and kw.value.value is False):
                    found.append(f"{name}:{node.lineno} allow_pickle")
    return found


def test_the_scan_finds_what_it_looks_for():
    bad = ("import pickle\nfrom joblib import load\nimport numpy as np\nx = np.load(f)\n"
           "y = np.fromfile(f).view()\nz = something.read(allow_pickle=True)\neval('1')\n")
    found = _unsafe(bad, "bad.py")
    assert [f.split(" ", 1)[1] for f in found] == [
        "import pickle", "from joblib import", "np.load()", "allow_pickle", "eval()"], found
    assert _unsafe("import json\nnp.frombuffer(b, dtype='<f4')\nnp.load(f, allow_pickle=False)\n",
                   "ok.py") == []
    assert len(_unsafe("np.load(f, allow_pickle=flag)\n", "bad.py")) == 2


def test_nothing_the_server_imports_can_deserialise_objects():
    """Every module of this repository that `import server.app` loads, and all of server/, is
    free of pickle-like loaders and dynamic code: a request's bytes only ever become floats."""
    probe = ("import json, sys, server.app; print(json.dumps(sorted({m.__file__ for m in "
             "list(sys.modules.values()) if getattr(m, '__file__', None)})))")
    r = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True,
                       timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)}, check=True)
    loaded = {Path(p).resolve() for p in json.loads(r.stdout)}
    ours = {p for p in loaded if p.is_relative_to(REPO) and ".venv" not in p.parts}
    ours |= set((REPO / "server").glob("*.py"))
    names = {str(p.relative_to(REPO)) for p in ours}
    assert {"server/app.py", "server/pipeline.py", "server/bundle.py", "model/voxelize.py",
            "model/kitti.py"} <= names, names
    found = [hit for p in sorted(ours) for hit in _unsafe(p.read_text(), str(p.relative_to(REPO)))]
    assert found == []


# ---- memory --------------------------------------------------------------------------------

def test_rss_stays_flat_over_500_requests(guarded, frames):
    """500 requests: every 5th a real frame through the graphs (answers checked), every 5th a
    400 (not whole rows, after the body was read), the rest full-size clouds out of range
    (upload, parse, voxelize, answer). RSS after request 100 vs after request 500."""
    url, proc = guarded
    behind = []
    for f in frames:
        pts = f.points.copy()
        pts[:, 0] = -np.abs(pts[:, 0]) - 1.0
        behind.append(pts.tobytes())
    rss = {}
    with httpx.Client(base_url=url, timeout=TIMEOUT, headers={**OCTET, **AUTH},
                      params={"score_threshold": THRESHOLD}) as c:
        for i in range(1, 501):
            f = frames[i % len(frames)]
            if i % 5 == 0:
                _same(c.post("/v1/detect", content=f.bin), f)
            elif i % 5 == 4:
                r = c.post("/v1/detect", content=f.bin[:-3])
                assert r.status_code == 400, r.text
            else:
                r = c.post("/v1/detect", content=behind[i % len(frames)])
                assert r.status_code == 200 and r.json()["detections"] == [], r.text
            if i in (100, 500):
                rss[i] = _rss_mb(proc.pid)
    assert proc.poll() is None
    growth = rss[500] - rss[100]
    print(f"server RSS after 100 requests {rss[100]:.1f} MB, after 500 {rss[500]:.1f} MB")
    assert growth < 30.0, rss
