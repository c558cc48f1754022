"""The HTTP service: FastAPI over one `Pipeline`.

    POST /v1/detect   a point cloud: KITTI .bin, PCD, PLY, .npy or .npz (raw body, or multipart
                      with an optional KITTI calib)
                      -> DetectResponse: boxes in the LiDAR frame, counts, stage timings
    GET  /v1/model    the bundle's manifest and the runtime serving it
    GET  /healthz     the process is alive
    GET  /readyz      the model is loaded and warmed up (503 until then)
    GET  /metrics     Prometheus text (of every worker of the server)
    GET  /docs        OpenAPI docs: Swagger UI (and /redoc: ReDoc), from files in the package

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

from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import (get_redoc_html, get_swagger_ui_html,
                                  get_swagger_ui_oauth2_redirect_html)
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from yolo3d.server import inference_protocol, routes
from yolo3d.server.allocator import retain_freed_memory
from yolo3d.server.bundle import BundleError
from yolo3d.server.metrics import Metrics
from yolo3d.server.pipeline import Pipeline
from yolo3d.server.request import describe_errors
from yolo3d.server.service import ClientError, Gate, Service
from yolo3d.server.settings import Settings

log = logging.getLogger("yolo3d.server")
KNOWN_PATHS = ("/v1/detect", "/v1/model", "/healthz", "/readyz", "/metrics")
V2_PATHS = ("/v2", "/v2/health/live", "/v2/health/ready")
V2_MODEL_PATHS = ("/v2/models/{name}", "/v2/models/{name}/ready", "/v2/models/{name}/infer")
# Swagger UI's and ReDoc's files, as the fastapi-standalone-docs package ships them (its ReDoc
# loads its logo from beside the page, not from a CDN), served under the pages' own paths:
# FastAPI's own pages load them from a CDN, which left /docs blank without internet access.
# Only the files: the package's StandaloneDocs would patch FastAPI for every app in the process.
_STATIC = "fastapi_standalone_docs"
SWAGGER_FILES = [(_STATIC, "static/swagger"), (_STATIC, "static/fastapi")]  # + the favicon
REDOC_FILES = [(_STATIC, "static/redoc"), (_STATIC, "static/fastapi")]


def endpoint_label(path: str) -> str:
    """A request's path -> its `endpoint` label: a known path, an Open Inference Protocol
    path with its model named as {name} (one label per operation, not per model name a client
    tries), else "other"."""
    if path in KNOWN_PATHS or path in V2_PATHS:
        return path
    parts = path.split("/")
    if path.startswith("/v2/models/") and len(parts) >= 4 and parts[3]:
        tail = "/".join(parts[6:] if len(parts) > 5 and parts[4] == "versions" else parts[4:])
        label = "/v2/models/{name}" + (f"/{tail}" if tail else "")
        if label in V2_MODEL_PATHS:
            return label
    return "other"


def load_pipeline(settings: Settings) -> Pipeline:
    """The bundle of the settings on its runtime, warmed up. BundleError / ValueError if not.
    Every process that serves loads its pipeline here, so this is also where its allocator is
    told to keep what a request frees (server/allocator.py)."""
    retain_freed_memory()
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
                  description="3D YOLO: oriented 3D boxes from a LiDAR point cloud.",
                  docs_url=None, redoc_url=None)  # served by `docs`, below, without a CDN
    app.state.service = service
    app.add_middleware(_MetricsMiddleware, metrics=service.metrics)
    app.add_exception_handler(ClientError, _client_error)
    app.add_exception_handler(RequestValidationError, _invalid)
    app.add_exception_handler(Exception, _unexpected)
    app.include_router(routes.v1)
    app.include_router(routes.ops)
    app.include_router(inference_protocol.v2)
    app.include_router(inference_protocol.v2_models)
    app.include_router(docs)
    # After every router: a mount takes every path below it.
    app.mount("/docs", StaticFiles(packages=SWAGGER_FILES), name="swagger-files")
    app.mount("/redoc", StaticFiles(packages=REDOC_FILES), name="redoc-files")
    return app


@asynccontextmanager
async def _lifespan(app: FastAPI, given: Pipeline | None):
    service: Service = app.state.service
    settings = service.settings
    service.gate = _CountedGate(settings.max_concurrent, settings.max_queue, service.metrics)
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
    service.metrics.close()


async def _client_error(request: Request, e: ClientError) -> JSONResponse:
    """A refusal -> its answer: {"detail": ...} on /v1, the Open Inference Protocol's
    {"error": ...} on /v2 (Triton's client reads only that key, e.g. for a 401)."""
    request.app.state.service.metrics.reject(e.reason)
    key = "error" if request.url.path.startswith("/v2") else "detail"
    return JSONResponse({key: e.detail}, status_code=e.status, headers=e.headers)


async def _invalid(request: Request, e: RequestValidationError) -> JSONResponse:
    """FastAPI's list of validation errors -> one sentence, `where: what; where: what`."""
    request.app.state.service.metrics.reject("422")
    return JSONResponse({"detail": "invalid request: " + describe_errors(e.errors())},
                        status_code=422)


async def _unexpected(request: Request, e: Exception) -> JSONResponse:
    log.exception("unexpected error on %s", request.url.path)
    return JSONResponse({"detail": "internal error (logged by the server)"}, status_code=500)


class _CountedGate(Gate):
    """A Gate that keeps yolo3d_in_flight equal to its count as it changes, not only when this
    process answers a scrape: with several workers, another one may answer it."""

    def __init__(self, concurrent: int, queue: int, metrics: Metrics):
        """As Gate(concurrent, queue), reporting to `metrics`."""
        super().__init__(concurrent, queue)
        self.metrics = metrics

    def enter(self) -> bool:
        """As Gate.enter: -> whether the request is admitted."""
        admitted = super().enter()
        self.metrics.set_in_flight(self.inside)
        return admitted

    def leave(self) -> None:
        """As Gate.leave; -> None."""
        super().leave()
        self.metrics.set_in_flight(self.inside)


# ---- the API docs, offline -------------------------------------------------------------------

docs = APIRouter(include_in_schema=False)


def _root(request: Request) -> str:
    """The prefix a proxy serves the app under (`root_path`), for the pages' links; -> it."""
    return request.scope.get("root_path", "").rstrip("/")


@docs.get("/docs")
async def swagger_ui(request: Request) -> HTMLResponse:
    """Swagger UI on this app's OpenAPI schema, its script, style and icon served from here."""
    app, root = request.app, _root(request)
    return get_swagger_ui_html(
        openapi_url=root + app.openapi_url, title=f"{app.title} - Swagger UI",
        swagger_js_url=f"{root}/docs/swagger-ui-bundle.js",
        swagger_css_url=f"{root}/docs/swagger-ui.css",
        swagger_favicon_url=f"{root}/docs/favicon.png",
        oauth2_redirect_url=root + app.swagger_ui_oauth2_redirect_url,
        # No online validator: it would send the schema's address to swagger.io.
        swagger_ui_parameters={"validatorUrl": None})


@docs.get("/docs/oauth2-redirect")
async def swagger_ui_redirect() -> HTMLResponse:
    """The page Swagger UI's OAuth2 login returns to (FastAPI's own, which loads nothing)."""
    return get_swagger_ui_oauth2_redirect_html()


@docs.get("/redoc")
async def redoc(request: Request) -> HTMLResponse:
    """ReDoc on this app's OpenAPI schema, its script and icon served from here (and no Google
    fonts: the system's)."""
    app, root = request.app, _root(request)
    return get_redoc_html(openapi_url=root + app.openapi_url, title=f"{app.title} - ReDoc",
                          redoc_js_url=f"{root}/redoc/redoc.standalone.js",
                          redoc_favicon_url=f"{root}/redoc/favicon.png",
                          with_google_fonts=False)


class _MetricsMiddleware:
    """Counts every answer by endpoint and status, and times it (pure ASGI: no body buffering)."""

    def __init__(self, app, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope.get("path", "")
        endpoint = endpoint_label(path)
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
