"""Schemathesis against the service's own OpenAPI schema, on one real `yolo3d serve` process.

The schema is read from the running server (`/openapi.json`, the session's `server_url`), and
schemathesis' engine (what `schemathesis run` drives) generates cases for every operation in it,
in its coverage and fuzzing phases, positive and negative, sends them over HTTP and checks each
answer: no 5xx (`not_a_server_error`), a documented status code and content type, a body that
conforms to the documented response schema, and schema-violating input refused.

Schemathesis' own binary bodies (a few file signatures and random bytes) are almost never a
whole number of float32 rows, and its `classes` strings are never class names, so /v1/detect
would never get past a 400 or a 422. Two hooks fix that for part of the cases: `flatmap_body`
puts in float32 clouds (fuzzed values with NaN, Inf and huge ones, random bit patterns, dense
seeded clouds, real KITTI frames) and, for multipart, a calib part that is a real one, a broken
one or random bytes; `flatmap_query` puts in real lists of class names. Explicit cases follow:
random bytes, all-NaN and all-Inf rows, a 5-column cloud with point_dims=5, wrong content types
and broken multipart bodies, a calib with NaN or overflowing matrices.

After all of it the same process must still be alive and healthy, and its /metrics must count no
500 (nor any 5xx but an overload's 503), whatever the other modules sharing the session server
sent it.
"""
from __future__ import annotations

import collections
import functools
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest
import schemathesis
from hypothesis import strategies as st
from schemathesis.config import SchemathesisConfig
from schemathesis.engine import Status, events
from schemathesis.transport.serialization import Binary

from tests.conftest import KITTI_SAMPLES, SAMPLE_IDS

# Bounded: the whole module runs in well under a minute on two busy cores.
CONFIG = """
[generation]
mode = "all"
max-examples = 30
deterministic = false
database = "none"

# The operation with a body gets the larger share of the fuzzing.
[[operations]]
include-path = "/v1/detect"
generation.max-examples = 150

[phases.stateful]
enabled = false

[checks]
not_a_server_error.enabled = true
status_code_conformance.enabled = true
content_type_conformance.enabled = true
response_schema_conformance.enabled = true
negative_data_rejection.enabled = true
# Valid data can still be a refused body (a byte count that is not whole rows is not something
# the schema can say), so 4xx answers to schema-valid cases are expected.
positive_data_acceptance.enabled = false
"""
TIMEOUT = httpx.Timeout(120.0)
F32_MAX = float(np.finfo(np.float32).max)
SPECIAL = np.array([np.nan, np.inf, -np.inf, 1e30, -1e30, F32_MAX, -F32_MAX, 0.0, -0.0, 70.4,
                    -40.0, 40.0, -3.0, 1.0])

# Every case this module sent, with the status it got: for the summary checks at the end.
SENT: list[tuple[str, str, int]] = []


@functools.lru_cache
def _frames() -> tuple[bytes, ...]:
    return tuple((KITTI_SAMPLES / "training" / "velodyne" / f"{i}.bin").read_bytes()
                 for i in SAMPLE_IDS)


def _calib_text() -> str:
    return (KITTI_SAMPLES / "training" / "calib" / f"{SAMPLE_IDS[1]}.txt").read_text()


def _with_values(text: str, key: str, value: str) -> str:
    """The calib with every number of `key` replaced by `value`."""
    out = []
    for line in text.splitlines():
        name, sep, rest = line.partition(":")
        if sep and name.strip() == key:
            rest = " " + " ".join([value] * len(rest.split()))
        out.append(name + sep + rest)
    return "\n".join(out) + "\n"


def _cloud(seed: int) -> bytes:
    """float32 rows (4 columns mostly, else 5, 6 or 16) of one of four kinds, all from the seed:
    fuzzed values (specials among them), random bit patterns, a cloud over the model's range with
    some rows broken, or a (subset of a) real KITTI frame."""
    rng = np.random.default_rng(seed)
    point_dims = int(rng.choice([4, 4, 4, 4, 5, 6, 16]))
    kind = rng.choice(["fuzzed", "bits", "dense", "kitti"], p=[0.25, 0.15, 0.3, 0.3])
    if kind == "fuzzed":
        n = int(rng.integers(0, 64))
        shape = (n, point_dims)
        values = np.where(rng.random(shape) < 0.3, rng.choice(SPECIAL, shape),
                          rng.uniform(-80, 80, shape))
        return values.astype("<f4").tobytes()
    if kind == "bits":
        return rng.bytes(4 * point_dims * int(rng.integers(1, 2000)))
    if kind == "dense":
        n = int(10 ** rng.uniform(0, 4.5))
        pts = np.c_[rng.uniform([-5, -45, -4], [75, 45, 2], (n, 3)), rng.uniform(0, 1, n)]
        bad = rng.random(n) < rng.choice([0.0, 0.01, 0.5])
        pts[bad, rng.integers(0, 4, int(bad.sum()))] = rng.choice(SPECIAL[:4], int(bad.sum()))
    else:
        frame = np.frombuffer(_frames()[int(rng.integers(0, len(SAMPLE_IDS)))], "<f4")
        frame = frame.reshape(-1, 4)
        pts = frame[rng.random(len(frame)) < rng.choice([1.0, 0.3, 0.01])]
    pts = pts.astype(np.float32)
    if point_dims > 4:  # a ring column and more, which the parser drops
        pts = np.c_[pts, rng.integers(0, 64, (len(pts), point_dims - 4))].astype(np.float32)
    return pts.astype("<f4").tobytes()


# A seed per body: hypothesis varies integers well, where it would keep re-drawing the simplest
# branch of a strategy tree (the same real frame, say) across a run's few dozen cases.
CLOUDS = st.integers(0, 2**32 - 1).map(_cloud)


def calib_bytes() -> st.SearchStrategy[bytes]:
    text = _calib_text()
    return st.one_of(
        st.just(text.encode()),
        st.sampled_from(["P2", "R0_rect", "Tr_velo_to_cam"]).flatmap(
            lambda key: st.sampled_from(["nan", "inf", "0", "1e308", "x"]).map(
                lambda v: _with_values(text, key, v).encode())),
        st.binary(max_size=300),
        st.text(max_size=200).map(str.encode),
    )


@pytest.fixture(scope="module")
def api_schema(server_url):
    schema = schemathesis.openapi.from_url(f"{server_url}/openapi.json",
                                           config=SchemathesisConfig.from_str(CONFIG))

    @schema.hook
    def flatmap_body(context, body):
        """A /v1/detect body: schemathesis' own (one time in three), or one that gets past the
        parser. Only bodies the schema accepts are replaced (points, and calib if present, are
        binary, and no other part: the server refuses one), so a negative body stays negative. The
        query is not known here: the rows have 4 columns mostly, which matches a case's
        point_dims or is a 400."""
        if context.operation is None or context.operation.path != "/v1/detect":
            return st.just(body)
        if isinstance(body, Binary):
            ours = CLOUDS.map(Binary)
        elif (isinstance(body, dict) and set(body) <= {"points", "calib"}
              and isinstance(body.get("points"), Binary)
              and isinstance(body.get("calib", Binary(b"")), Binary)):
            parts = {"points": CLOUDS.map(Binary)}
            if "calib" in body:
                parts["calib"] = calib_bytes().map(Binary)
            ours = st.fixed_dictionaries(parts)
        else:
            return st.just(body)
        return st.one_of(ours, ours, st.just(body))

    @schema.hook
    def flatmap_query(context, query):
        """`classes` is any string to the schema, and an unknown name is a 422 before the body is
        read: most of the time put in a real list of names instead (or a near miss). Any string
        is as valid as another here, so the case's positive or negative mode stays right."""
        if (context.operation is None or context.operation.path != "/v1/detect"
                or not isinstance(query, dict) or not isinstance(query.get("classes"), str)):
            return st.just(query)
        names = st.sampled_from(["Car", "Pedestrian,Cyclist", " Cyclist , Car ", "Car,Car",
                                 "car", "Car,,Cyclist", ","])
        return st.one_of(names.map(lambda c: {**query, "classes": c}), st.just(query))

    return schema


@dataclass
class Run:
    """What one schemathesis run sent and got: (phase, operation, media type, body bytes, status)
    per request, the failed checks, the engine's errors."""

    requests: list[tuple[str, str, str, int, int]] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    finished: events.EngineFinished | None = None


def _describe(case) -> str:
    body = case.body
    if isinstance(body, dict):
        body = {k: f"{type(v).__name__} of {len(getattr(v, 'data', v) or '')}"
                for k, v in body.items()}
    elif isinstance(body, Binary):
        body = f"{len(body.data)} bytes"
    mode = case.meta.generation.mode.value if case.meta else "?"
    return f"{mode} case: query={case.query} media={case.media_type} body={str(body)[:300]}"


@pytest.fixture(scope="module")
def run(api_schema) -> Run:
    """One schemathesis run over every operation of the schema (coverage and fuzzing phases; the
    schema has no examples, and no links for the stateful phase), with the checks of CONFIG, on
    the engine `schemathesis run` uses, in-process. (Its pytest plugin needs the schema loaded at
    import time, before the server fixture exists, or `schemathesis.pytest.from_fixture`, which
    writes `Function._nodeid` and so fails on pytest 9.)"""
    out = Run()
    for event in schemathesis.engine.from_schema(api_schema).execute():
        if isinstance(event, events.ScenarioFinished):
            rec = event.recorder
            for case_id, interaction in rec.interactions.items():
                req, resp = interaction.request, interaction.response
                out.requests.append((event.phase.value, rec.label,
                                     req.headers.get("Content-Type", ["-"])[0].split(";")[0],
                                     req.body_size or 0, resp.status_code if resp else -1))
            for case_id, checks in rec.checks.items():
                for check in checks:
                    if check.status in (Status.FAILURE, Status.ERROR):
                        info = check.failure_info
                        why = f"{info.failure.title}: {info.failure.message}" if info else ""
                        out.failures.append(f"{event.phase.value} {rec.label} {check.name}: "
                                            f"{why}\n  {_describe(rec.cases[case_id].value)}")
        elif isinstance(event, (events.NonFatalError, events.FatalError)):
            out.errors.append(f"{type(event).__name__}: "
                              f"{getattr(event, 'info', None) or getattr(event, 'exception', '')}")
        elif isinstance(event, events.EngineFinished):
            out.finished = event
    for phase, label, media, size, status in out.requests:
        SENT.append((label, media, status))
    return out


def test_schemathesis_checks_pass_on_every_operation(run, api_schema):
    assert not run.errors, "\n".join(run.errors)
    assert not run.failures, "\n\n".join(run.failures[:10])
    assert run.finished is not None and run.finished.stop_reason.value == "completed"
    assert not run.finished.failures
    statuses = collections.Counter(status for *_, status in run.requests)
    assert not [s for s in statuses if s >= 500 or s < 0], statuses
    # Every operation of the schema was called, in more than one phase.
    labels = {op.ok().label for op in api_schema.get_all_operations()}
    assert labels == {label for _, label, *_ in run.requests} == {
        "POST /v1/detect", "GET /v1/model", "GET /healthz", "GET /readyz", "GET /metrics",
        "GET /v2", "GET /v2/health/live", "GET /v2/health/ready", "GET /v2/models/{name}",
        "GET /v2/models/{name}/versions/{version}", "GET /v2/models/{name}/ready",
        "GET /v2/models/{name}/versions/{version}/ready", "POST /v2/models/{name}/infer",
        "POST /v2/models/{name}/versions/{version}/infer"}
    assert {phase for phase, *_ in run.requests} >= {"coverage", "fuzzing"}


def test_schemathesis_sent_real_bodies_that_reached_the_model(run):
    """The fuzzed /v1/detect cases had bodies, in both media types, and several different ones
    got past every check into the model (a run of 400s and 422s only would test the parser
    alone). Real frames and the calib path have explicit cases below as well."""
    detect = [r for r in run.requests if r[1] == "POST /v1/detect" and r[0] == "fuzzing"]
    by_media = collections.defaultdict(list)
    for _, _, media, size, status in detect:
        by_media[media].append((size, status))
    assert set(by_media) >= {"application/octet-stream", "multipart/form-data"}
    for media, sent in by_media.items():
        assert any(size > 0 for size, _ in sent), media
    ok = [size for _, _, _, size, status in detect if status == 200 and size > 0]
    assert len(ok) >= 3 and len(set(ok)) >= 2, sorted(ok)
    refused = {status for *_, status in detect if status != 200}
    assert refused >= {400, 422}  # and the parser's and the query's refusals


# ---- explicit cases -----------------------------------------------------------------------

def _detect(api_schema, *, body, media_type="application/octet-stream", query=None):
    """Send one /v1/detect case through schemathesis and validate the answer against the schema
    (status, content type, body)."""
    op = api_schema["/v1/detect"]["POST"]
    case = op.Case(body=body, media_type=media_type, query=query or {})
    response = case.call_and_validate(timeout=120)
    SENT.append(("POST /v1/detect explicit", media_type, response.status_code))
    return response


def test_random_bytes_body_is_a_400(api_schema):
    rng = np.random.default_rng(1)
    for size in (1, 15, 17, 1001, 4 * 4 * 1000 + 3):
        r = _detect(api_schema, body=Binary(rng.bytes(size)))
        assert r.status_code == 400 and "whole number of points" in r.json()["detail"]
    # Whole rows of random bytes are points (NaN, Inf, huge): a 200, with the bad rows counted.
    body = rng.bytes(16 * 5000)
    r = _detect(api_schema, body=Binary(body))
    assert r.status_code == 200
    pts = np.frombuffer(body, "<f4").reshape(-1, 4)
    assert r.json()["points"]["received"] == 5000
    assert r.json()["points"]["dropped_invalid"] == int((~np.isfinite(pts).all(axis=1)).sum())


def test_all_nan_and_all_inf_bodies_have_no_boxes(api_schema):
    for value in (np.nan, np.inf, -np.inf):
        r = _detect(api_schema, body=Binary(np.full((3000, 4), value, "<f4").tobytes()),
                    query={"score_threshold": 0.0})
        assert r.status_code == 200
        got = r.json()
        assert got["points"] == {"received": 3000, "kept": 0, "dropped_invalid": 3000}
        assert got["detections"] == [] and got["voxels"] == 0


def test_five_column_body_with_point_dims_5(api_schema):
    frame = np.frombuffer(_frames()[1], "<f4").reshape(-1, 4)
    five = np.c_[frame, np.arange(len(frame)) % 64].astype("<f4")
    r5 = _detect(api_schema, body=Binary(five.tobytes()),
                 query={"point_dims": 5, "score_threshold": 0.3})
    r4 = _detect(api_schema, body=Binary(frame.tobytes()), query={"score_threshold": 0.3})
    assert r5.status_code == r4.status_code == 200
    assert r5.json()["points"] == r4.json()["points"]
    assert r5.json()["detections"] == r4.json()["detections"] and r4.json()["detections"]
    # 600 rows of 5 columns are not whole rows of 7.
    r7 = _detect(api_schema, body=Binary(five[:600].tobytes()), query={"point_dims": 7})
    assert r7.status_code == 400 and "point_dims=7" in r7.json()["detail"]


def test_calib_with_nan_or_overflow_is_a_400_not_a_null(api_schema):
    frame, text = _frames()[1], _calib_text()
    ok = _detect(api_schema, media_type="multipart/form-data",
                 body={"points": Binary(frame), "calib": Binary(text.encode())},
                 query={"score_threshold": 0.05})
    assert ok.status_code == 200 and ok.json()["detections"]
    assert all("camera" in d for d in ok.json()["detections"])
    for key, value in (("R0_rect", "nan"), ("Tr_velo_to_cam", "inf"), ("P2", "nan"),
                       ("Tr_velo_to_cam", "1e308")):
        r = _detect(api_schema, media_type="multipart/form-data",
                    body={"points": Binary(frame),
                          "calib": Binary(_with_values(text, key, value).encode())},
                    query={"score_threshold": 0.05})
        assert r.status_code == 400, (key, value, r.text[:300])
        assert "calib" in r.json()["detail"]


@pytest.mark.parametrize("content_type, body", [
    ("text/plain", b"\x00" * 32),
    ("application/json", b'{"points": [[1, 2, 3, 4]]}'),
    ("application/x-www-form-urlencoded", b"points=1,2,3,4"),
    (None, b"\x00" * 32),
    ("multipart/form-data", b"\x00" * 32),                        # no boundary
    ("multipart/form-data; boundary=xyz", b"--xyz\r\nnot a part"),  # truncated
    ("multipart/form-data; boundary=xyz",
     b'--xyz\r\nContent-Disposition: form-data; name="calib"\r\n\r\nP2: 1\r\n--xyz--\r\n'),
    ("multipart/form-data; boundary=xyz",
     b'--xyz\r\nContent-Disposition: form-data; name="points"\r\n\r\n' + b"\x00" * 16
     + b"\r\n--xyz--\r\n"),                                        # points as a field, not a file
    ("application/octet-stream; charset=utf-8", b"\x00" * 31),
])
def test_wrong_content_types_and_broken_multipart_are_4xx(api_schema, server_url, content_type,
                                                          body):
    headers = {} if content_type is None else {"content-type": content_type}
    with httpx.Client(base_url=server_url, timeout=TIMEOUT) as client:
        r = client.post("/v1/detect", content=body, headers=headers)
    SENT.append(("POST /v1/detect raw", content_type or "-", r.status_code))
    assert 400 <= r.status_code < 500, r.text[:300]
    assert r.headers["content-type"] == "application/json"
    assert isinstance(r.json()["detail"], str) and r.json()["detail"]
    # The answer is one the schema documents, in the shape it documents.
    case = api_schema["/v1/detect"]["POST"].Case(media_type="application/octet-stream",
                                                 body=Binary(b""))
    case.validate_response(r)


# ---- after everything ---------------------------------------------------------------------

def _server_pid(server_url: str) -> int:
    """The `yolo3d serve` child of this pytest process that listens on the fixture's port."""
    port = server_url.rsplit(":", 1)[1]
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == os.getpid() and b"serve" in cmd and port.encode() in cmd:
            found.append(int(entry.name))
    assert len(found) == 1, found
    return found[0]


def test_zz_server_survived_and_counted_no_5xx(server_url, run):
    """Runs after the cases above (pytest keeps the file's order)."""
    assert len(SENT) >= 60 and any(op == "POST /v1/detect" for op, _, _ in SENT)
    assert {s for _, _, s in SENT} & {200} and {s for _, _, s in SENT} & {400, 413, 415, 422}
    pid = _server_pid(server_url)
    state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    assert state != "Z", "the server process has exited"
    with httpx.Client(base_url=server_url, timeout=TIMEOUT) as client:
        assert client.get("/healthz").json() == {"status": "ok"}
        assert client.get("/readyz").status_code == 200
        metrics = client.get("/metrics").text
    assert 'status="500"' not in metrics
    # No 5xx at all but 503, which another module sharing this server may provoke on purpose.
    assert not re.search(r'yolo3d_requests_total\{[^}]*status="5(?!03)\d\d"', metrics), metrics
    # The same process answered everything this module sent: its counter has all of it.
    detect = sum(int(n) for n in re.findall(
        r'yolo3d_requests_total\{endpoint="/v1/detect",status="\d+"\} (\d+)', metrics))
    assert detect >= sum(1 for op, _, _ in SENT if op.startswith("POST /v1/detect"))
