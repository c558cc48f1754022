"""`yolo3d serve`: the settings, the checks made before the port is bound, logging, and uvicorn
with one worker (the model loaded here, first) or several (each loads its own; their metrics
meet in one directory, so that any worker's /metrics reports the whole server)."""
from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import signal
import sys
import tempfile
from pathlib import Path
from typing import Iterator

import uvicorn
from pydantic import ValidationError

from yolo3d.server import connections
from yolo3d.server.app import create_app, load_pipeline
from yolo3d.server.bundle import Bundle, load_bundle
from yolo3d.server.metrics import MULTIPROC_ENV
from yolo3d.server.pipeline import resolve_runtime
from yolo3d.server.settings import Settings


def serve(given: dict[str, object]) -> int:
    """Serve until SIGTERM or SIGINT; -> the exit status. `given` holds the settings set on the
    command line (field name -> value), which win over YOLO3D_* variables and the defaults.
    ValueError, one line, for anything wrong that can be found before the port is bound."""
    settings = settings_from(given)
    # Check the bundle before binding the port: a bad one is one clear line and exit 2.
    bundle = load_bundle(settings.model)
    resolve_runtime(settings.provider, settings.precision, bundle)  # cuda asked, none here: say so
    logging.basicConfig(level=settings.log_level.upper(), format="%(levelname)s: %(message)s")
    # Every worker's connections read their deadline from the environment they inherit.
    os.environ[connections.HEADER_TIMEOUT_ENV] = str(settings.header_timeout_s)
    common = dict(host=settings.host, port=settings.port, log_level=settings.log_level,
                  timeout_graceful_shutdown=30, timeout_keep_alive=5,
                  http=connections.IMPORT_PATH,
                  # asyncio's loop whatever else is installed (Ray brings uvloop): the service
                  # runs on the loop its image has and its tests ran on.
                  loop="asyncio")
    with _metrics_dir(settings.workers) as metrics_dir:
        return _run(settings, given, bundle, metrics_dir, common)


def _run(settings: Settings, given: dict[str, object], bundle: Bundle, metrics_dir: str | None,
         common: dict) -> int:
    """serve()'s part after the checks: takes the settings, what the command line set, the
    checked bundle, the multiprocess metrics directory (or None) and uvicorn's common options;
    serves until a signal and -> 0."""
    pipeline = None
    if settings.workers == 1:
        # Loaded before the port is bound, so that a bundle failing at load time (a graph's
        # embedded config or role, onnxruntime refusing a file) is one line and exit 2 too.
        pipeline = load_pipeline(settings)
    print(f"yolo3d serve: {bundle.name} ({bundle.preset}, {bundle.hash}) on "
          f"http://{settings.host}:{settings.port}", file=sys.stderr, flush=True)
    if metrics_dir:
        print(f"yolo3d serve: metrics of every worker in {metrics_dir} ({MULTIPROC_ENV})",
              file=sys.stderr, flush=True)
    # uvicorn drains in-flight requests on SIGTERM, then re-raises the signal; a drained
    # shutdown is a clean exit, so the re-raised signal ends the process with status 0.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    if pipeline is not None:
        uvicorn.run(create_app(settings, pipeline), **common)
    else:
        # Each worker process builds its own app, from the environment.
        for key, value in given.items():
            os.environ[f"YOLO3D_{key.upper()}"] = str(value)
        uvicorn.run("yolo3d.server.app:create_app", factory=True, workers=settings.workers, **common)
    return 0


# What prometheus-client writes there (counter_PID.db, gauge_livesum_PID.db, ...).
_METRICS_FILE = re.compile(r"(counter|histogram|summary|gauge_[a-z]+)_[^/]+\.db")


@contextlib.contextmanager
def _metrics_dir(workers: int) -> Iterator[str | None]:
    """The directory where the `workers` worker processes keep their metrics, set as
    PROMETHEUS_MULTIPROC_DIR for them to inherit; yields its path, or None for one worker (its
    metrics stay in memory). An operator's PROMETHEUS_MULTIPROC_DIR is used as given (emptied of
    an earlier run's metrics files, and kept); else a fresh temporary directory is made, and
    removed when the server stops. ValueError when the operator's is not a directory."""
    given = os.environ.get(MULTIPROC_ENV)
    if given:
        if not Path(given).is_dir():
            raise ValueError(f"{MULTIPROC_ENV}: {given} is not a directory")
        # An earlier run's counts would be added to this one's, and its workers' gauges would
        # never go away.
        for f in Path(given).iterdir():
            if _METRICS_FILE.fullmatch(f.name):
                f.unlink(missing_ok=True)
        yield given
        return
    if workers == 1:
        yield None
        return
    path = tempfile.mkdtemp(prefix="yolo3d-metrics-")
    os.environ[MULTIPROC_ENV] = path
    try:
        yield path
    finally:
        del os.environ[MULTIPROC_ENV]
        shutil.rmtree(path, ignore_errors=True)


def settings_from(given: dict[str, object]) -> Settings:
    """Settings(**given), with pydantic's report of a bad value (several lines, a URL) made one
    line that names where the value came from: `--port: ...` or `YOLO3D_PORT: ...`."""
    try:
        return Settings(**given)
    except ValidationError as e:
        problems = []
        for err in e.errors():
            name = str(err["loc"][0]) if err["loc"] else "settings"
            where = f"--{name}" if name in given else f"YOLO3D_{name.upper()}"
            problems.append(f"{where}: {err['msg']}, got {err['input']!r}")
        raise ValueError("; ".join(problems)) from None
