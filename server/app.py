"""The HTTP service: FastAPI over one `Pipeline`.

    POST /v1/detect   a point cloud: KITTI .bin, PCD, PLY, .npy or .npz (raw body, or multipart
                      with an optional KITTI calib)
                      -> DetectResponse: boxes in the LiDAR frame, counts, stage timings
    GET  /v1/model    the bundle's manifest and the runtime serving it
    GET  /healthz     the process is alive
    GET  /readyz      the model is loaded and warmed up (503 until then)
    GET  /metrics     Prometheus text
    GET  /docs        OpenAPI docs

A request's path: admission (a bounded number may run or wait; past that, 503 + Retry-After at
once) -> the body, read with a byte cap and a deadline -> points -> the pipeline in a worker
thread (the event loop stays free for health checks and refusals) -> JSON. A client's mistake
is a 4xx with a sentence in `detail`; nothing a client sends is meant to reach the 500 handler.

The modules: routes (the endpoints), request (reading a detect request), service (the per-app
state and the dependencies that reach it), this one (the wiring).
"""
from __future__ import annotations

import asyncio
import functools
import logging
import time
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from yolo3d.server import routes
from yolo3d.server.bundle import BundleError
from yolo3d.server.metrics import Metrics
from yolo3d.server.pipeline import Pipeline
from yolo3d.server.service import ClientError, Gate, Service
from yolo3d.server.settings import Settings

log = logging.getLogger("yolo3d.server")
KNOWN_PATHS = ("/v1/detect", "/v1/model", "/healthz", "/readyz", "/metrics")


def load_pipeline(settings: Settings) -> Pipeline:
    """The bundle of the settings on its runtime, warmed up. BundleError / ValueError if not."""
    pipeline = Pipeline(settings.model, provider=settings.provider,
                        precision=settings.precision, threads=settings.threads)
    pipeline.warmup(settings.warmup_rounds)
    return pipeline


def create_app(settings: Settings | None = None, pipeline: Pipeline | None = None) -> FastAPI:
    """The app; `uvicorn --factory yolo3d.server.app:create_app` builds it from YOLO3D_* variables.
    With `pipeline` it serves that one instead of loading the settings' bundle at start-up."""
    service = Service(settings or Settings())
    app = FastAPI(title="yolo3d", version="1",
                  lifespan=functools.partial(_lifespan, given=pipeline),
                  description="3D YOLO: oriented 3D boxes from a LiDAR point cloud.")
    app.state.service = service
    app.add_middleware(_MetricsMiddleware, metrics=service.metrics)
    app.add_exception_handler(ClientError, _client_error)
    app.add_exception_handler(RequestValidationError, _invalid)
    app.add_exception_handler(Exception, _unexpected)
    app.include_router(routes.v1)
    app.include_router(routes.ops)
    return app


@asynccontextmanager
async def _lifespan(app: FastAPI, given: Pipeline | None):
    service: Service = app.state.service
    settings = service.settings
    service.gate = Gate(settings.max_concurrent, settings.max_queue)
    try:
        service.pipeline = given or await asyncio.to_thread(load_pipeline, settings)
    except (BundleError, ValueError) as e:
        log.error("cannot serve: %s", e)
        raise
    pipeline = service.pipeline
    log.info("serving %s (%s preset, %s) on %s", pipeline.bundle.name, pipeline.config.preset,
             pipeline.bundle.hash, pipeline.runtime)
    service.ready = True
    yield
    service.ready = False


async def _client_error(request: Request, e: ClientError) -> JSONResponse:
    request.app.state.service.metrics.rejected[e.reason] += 1
    return JSONResponse({"detail": e.detail}, status_code=e.status, headers=e.headers)


async def _invalid(request: Request, e: RequestValidationError) -> JSONResponse:
    """FastAPI's list of validation errors -> one sentence, `where: what; where: what`."""
    parts = []
    for err in e.errors():
        where = ".".join(str(x) for x in err.get("loc", ()) if x != "query")
        msg = "unknown parameter" if err.get("type") == "extra_forbidden" else err.get("msg")
        parts.append(f"{where}: {msg}")
    request.app.state.service.metrics.rejected["422"] += 1
    return JSONResponse({"detail": "invalid request: " + "; ".join(parts)}, status_code=422)


async def _unexpected(request: Request, e: Exception) -> JSONResponse:
    log.exception("unexpected error on %s", request.url.path)
    return JSONResponse({"detail": "internal error (logged by the server)"}, status_code=500)


class _MetricsMiddleware:
    """Counts every answer by endpoint and status, and times it (pure ASGI: no body buffering)."""

    def __init__(self, app, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope.get("path", "")
        endpoint = path if path in KNOWN_PATHS else "other"
        status = {"code": 500}
        t0 = time.perf_counter()

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            self.metrics.request(endpoint, status["code"], time.perf_counter() - t0)
