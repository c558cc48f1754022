"""`yolo3d serve --ray`: the service's app on a real local Ray Serve (one for the module, started
by the command itself, 2 CPUs, its files under pytest's tmp dir), over real HTTP on localhost:
the same routes and wire schemas, the SDK and `yolo3d detect --url` unchanged, and Ray Serve's
own backpressure answering 503 + Retry-After as `yolo3d serve` does."""
from __future__ import annotations

import importlib.util
import json
import os
import select
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.conftest import REPO
from tests.serving import read_answer, serve_process

pytestmark = [pytest.mark.filterwarnings("ignore::DeprecationWarning")]
# Ray is a pinned test tool (the dev extra): without it this module fails, it does not skip.
if importlib.util.find_spec("ray") is None:
    raise ImportError("Ray is not installed: pip install -c requirements-lock.txt -e '.[dev]' "
                      "(the dev extra pins ray[data,serve])")
# One running and one queued, so that a few held uploads fill the deployment; a Retry-After
# other than the default, to see that it is the settings' that Ray Serve sends.
ENV = {"YOLO3D_PROVIDER": "cpu", "YOLO3D_MAX_CONCURRENT": "1", "YOLO3D_MAX_QUEUE": "1",
       "YOLO3D_RETRY_AFTER_S": "2", "YOLO3D_BODY_TIMEOUT_S": "300"}
FRAME = REPO / "samples" / "kitti" / "training" / "velodyne" / "000001.bin"


def _settings():
    """The settings the served deployment was made from (ENV over the defaults)."""
    from yolo3d.server.settings import Settings

    return Settings(provider="cpu", max_concurrent=1, max_queue=1, retry_after_s=2,
                    body_timeout_s=300)


@pytest.fixture(scope="module")
def ray_server(tmp_path_factory):
    """(base URL, process, Ray's folder) of one `yolo3d serve --ray` for the module: a Ray
    started by the command on this machine, one replica of one CPU."""
    # A short folder: Ray's socket paths below it must stay under the 107 bytes Linux allows.
    temp = tmp_path_factory.mktemp("ray")
    with serve_process(env={**ENV, "RAY_TMPDIR": str(temp)},
                       args=["--ray", "--replicas", "1", "--cpus-per-replica", "1"],
                       ready_timeout=300) as (url, proc, _):
        yield url, proc, temp


@pytest.fixture(scope="module")
def url(ray_server) -> str:
    return ray_server[0]


def _raw_post(url: str, body: bytes) -> socket.socket:
    """A POST /v1/detect whose headers announce all of `body` but whose body stops after 1000
    bytes, so that it holds its place until the rest is sent -> the open socket."""
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=300)
    s.sendall(b"POST /v1/detect HTTP/1.1\r\nHost: %s\r\nContent-Type: application/octet-stream"
              b"\r\nContent-Length: %d\r\n\r\n" % (host.encode(), len(body)) + body[:1000])
    return s


def _read_chunked(s: socket.socket) -> str:
    """An answer sent in chunks (as Ray Serve's proxy sends its refusals), read up to its last
    chunk: the proxy keeps the connection open for the rest of the upload -> the answer."""
    data = b""
    while b"\r\n0\r\n\r\n" not in data:
        chunk = s.recv(65536)
        if not chunk:
            break
        data += chunk
    return data.decode("latin-1")


def test_the_same_routes_and_wire_schemas_as_yolo3d_serve(url):
    import httpx

    from yolo3d.server.app import create_app

    assert httpx.get(f"{url}/healthz").json() == {"status": "ok"}
    assert httpx.get(f"{url}/readyz").json() == {"status": "ready", "model": "default-fast"}
    model = httpx.get(f"{url}/v1/model").json()
    assert model["runtime"] == "CPUExecutionProvider fp32"
    assert model["limits"]["max_concurrent"] == 1
    # The schema the replica serves is the one create_app builds here: every route, every model.
    assert httpx.get(f"{url}/openapi.json").json() == create_app(_settings()).openapi()
    # The app's own error handlers run inside Ray Serve: a bad query is its 422 sentence.
    r = httpx.post(f"{url}/v1/detect", params={"score_threshold": 2}, content=FRAME.read_bytes())
    assert r.status_code == 422
    assert r.json() == {"detail": "invalid request: score_threshold: Input should be less than "
                                  "or equal to 1"}
    assert "yolo3d_requests_total" in httpx.get(f"{url}/metrics").text


def test_the_sdk_and_detect_command_get_the_pipelines_answer(url):
    from yolo3d.client import Yolo3DClient
    from yolo3d.model import kitti
    from yolo3d.server.pipeline import Pipeline

    with Yolo3DClient(url) as client:
        r = client.detect(FRAME)
    pipeline = Pipeline(provider="cpu")
    det = pipeline.detect(kitti.read_velodyne(FRAME)).detections
    assert len(r.detections) == len(det.scores) >= 1
    assert [d.cls for d in r.detections] == [pipeline.config.classes[c] for c in det.classes]
    np.testing.assert_allclose([[d.x, d.y, d.z, d.l, d.w, d.h, d.yaw] for d in r.detections],
                               det.boxes, atol=1e-4)
    np.testing.assert_allclose([d.score for d in r.detections], det.scores, atol=1e-5)
    assert r.model.name == "default-fast" and r.points.received == 120268
    out = subprocess.run([sys.executable, "-m", "yolo3d.cli", "detect", str(FRAME), "--url", url,
                          "--format", "json"], cwd=REPO, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    answer = json.loads(out.stdout)
    assert [d["class"] for d in answer["detections"]] == [d.cls for d in r.detections]
    assert [d["score"] for d in answer["detections"]] == [d.score for d in r.detections]


def test_past_ongoing_plus_queued_ray_serve_answers_503_with_retry_after(url):
    """Uploads that hold their place fill the replica (max_ongoing_requests) and the proxy's
    queue (max_queued_requests); the next request is refused at once with 503 + Retry-After,
    which the SDK reports as such; the held ones are then served."""
    from yolo3d.client import Yolo3DClient, Yolo3DHTTPError
    from yolo3d.server.ray_serve import ray_limits

    body = FRAME.read_bytes()
    max_ongoing, max_queued = ray_limits(_settings())
    capacity = 1 * max_ongoing + max_queued  # one replica
    held, refused = [], None
    try:
        # One at a time: Ray Serve counts a request as queued a moment after it arrives, and
        # requests that arrive together may all pass its check.
        for _ in range(capacity + 3):
            s = _raw_post(url, body)
            if select.select([s], [], [], 2.0)[0]:
                refused = _read_chunked(s)
                s.close()
                break
            held.append(s)
        assert refused is not None, f"{len(held)} requests were all admitted"
        assert len(held) >= capacity
        head, _, text = refused.partition("\r\n\r\n")
        assert head.lower().startswith("http/1.1 503"), refused
        assert "\r\nretry-after: 2\r\n" in head.lower(), refused
        assert f"max_queued_requests={max_queued}" in text, refused
        with Yolo3DClient(url, retries=0) as client:
            with pytest.raises(Yolo3DHTTPError) as e:
                client.detect(FRAME)
        assert (e.value.status, e.value.retry_after) == (503, 2.0)
        assert "backpressure" in e.value.detail
    finally:
        for s in held:
            s.sendall(body[1000:])
    for s in held:
        answer = read_answer(s)
        s.close()
        assert answer.startswith(b"HTTP/1.1 200"), answer[:200]
        assert b'"detections"' in answer
    with Yolo3DClient(url) as client:  # with its retries, as a user would
        assert client.detect(FRAME).detections



def test_the_serve_run_target_builds_the_deployment_from_its_arguments():
    """`serve run yolo3d.server.ray_serve:app_builder ...`: the settings and sizes reach the
    deployment (checked in a process of its own: importing Ray here would fix its node address
    for the module fixtures of this process)."""
    code = (
        "import json, sys\n"
        "from ray.serve._private.api import call_user_app_builder_with_args_if_necessary as run\n"
        "from yolo3d.server.ray_serve import app_builder\n"
        "# What `serve run TARGET key=value ...` calls with its arguments:\n"
        "app = run(app_builder, {'replicas': '2', 'max_replicas': '3', 'cpus_per_replica': '2',\n"
        "                        'max_concurrent': '2', 'max_queue': '5', 'retry_after_s': '4'})\n"
        "d = app._bound_deployment\n"
        "settings = d.init_args[0]\n"
        "print(json.dumps({'name': d.name, 'ongoing': d.max_ongoing_requests,\n"
        "                  'queued': d.max_queued_requests,\n"
        "                  'cpus': d.ray_actor_options['num_cpus'],\n"
        "                  'scaling': [d._deployment_config.autoscaling_config.min_replicas,\n"
        "                              d._deployment_config.autoscaling_config.max_replicas],\n"
        "                  'retry': d.backpressure_config.retry_after_s,\n"
        "                  'threads': settings.threads, 'gate': settings.max_queue}))\n"
        "# Ray Serve sending a replica more than its gate holds: the gate is widened to match.\n"
        "from yolo3d.server.ray_serve import deployment\n"
        "from yolo3d.server.settings import Settings\n"
        "wide = deployment(Settings(max_concurrent=1, max_queue=1), max_ongoing_requests=4)\n"
        "assert wide._bound_deployment.init_args[0].max_queue == 3\n"
        "assert wide._bound_deployment.max_ongoing_requests == 4\n"
        "try:\n"
        "    app_builder({'replicas': 'two'})\n"
        "except ValueError as e:\n"
        "    print(e)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    built, error = r.stdout.strip().splitlines()[-2:]
    assert json.loads(built) == {"name": "yolo3d", "ongoing": 2, "queued": 5, "cpus": 2,
                                 "scaling": [2, 3], "retry": 4.0, "threads": 2, "gate": 5}
    assert error == "replicas must be a whole number, got 'two'"


def test_ray_only_flags_and_workers_are_refused_in_one_line():
    for args, says in ((["--replicas", "2"], "size the Ray Serve deployment of --ray"),
                       (["--ray", "--workers", "2"], "--workers is uvicorn's"),
                       (["--ray", "--replicas", "3", "--max-replicas", "2"],
                        "--max-replicas 2 is below --replicas 3")):
        r = subprocess.run([sys.executable, "-m", "yolo3d.cli", "serve", "--port", "1", *args],
                           cwd=REPO, capture_output=True, text=True, timeout=120,
                           env={**os.environ, "YOLO3D_PROVIDER": "cpu"})
        assert r.returncode == 2, r.stderr
        (line,) = r.stderr.strip().splitlines()
        assert line.startswith("yolo3d serve: error:") and says in line, line


def test_sigterm_takes_down_serve_and_the_ray_it_started(ray_server):
    """Last in the module: it stops the server the others used."""
    _, proc, temp = ray_server
    proc.terminate()
    assert proc.wait(timeout=120) == 0
    # The Ray processes of that cluster, those whose command lines name its folder, are gone
    # (polled: the last of them may still be exiting when the command has returned).
    deadline = time.monotonic() + 60
    while (left := _processes_naming(temp)) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not left, left


def _processes_naming(folder) -> str:
    """pgrep -a's lines for the processes whose command line holds `folder` ("" for none)."""
    return subprocess.run(["pgrep", "-af", str(folder)], capture_output=True,
                          text=True).stdout.strip()
