"""The HTTP service: FastAPI over one `Pipeline`.

    POST /v1/detect   a .bin point cloud (raw body, or multipart with an optional KITTI calib)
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
"""
from __future__ import annotations

import asyncio
import dataclasses
import hmac
import logging
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from fastapi import Depends, FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import BaseModel, Field
from starlette.datastructures import Headers
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect

from yolo3d.model import geometry, kitti
from yolo3d.server.bundle import BundleError
from yolo3d.server.metrics import Metrics
from yolo3d.server.pipeline import Pipeline, PipelineResult
from yolo3d.server.schemas import (CameraBox, DetectResponse, Detection, ErrorResponse, ModelRef,
                            PointCounts, Timings)
from yolo3d.server.settings import Settings

log = logging.getLogger("yolo3d.server")
FLOAT32_BYTES = 4
KNOWN_PATHS = ("/v1/detect", "/v1/model", "/healthz", "/readyz", "/metrics")
ERRORS = {code: {"model": ErrorResponse} for code in (400, 401, 408, 413, 415, 422, 503)}


class DetectQuery(BaseModel):
    """Query parameters of /v1/detect; out-of-range values are answered with 422, and so are
    unknown names (a misspelt `score_treshold` must not silently mean the default)."""

    model_config = {"extra": "forbid"}

    score_threshold: float | None = Field(default=None, ge=0.0, le=1.0,
                                          description="default: the model's (manifest config)")
    nms_iou: float | None = Field(default=None, gt=0.0, le=1.0)
    classes: str | None = Field(default=None, description="comma-separated, e.g. Car,Cyclist")
    max_detections: int | None = Field(default=None, ge=1, le=10000)
    point_dims: int = Field(default=4, ge=4, le=16,
                            description="float32 columns per point: 4 for KITTI (x, y, z, r), 5 "
                                        "with a ring column; columns past the 4th are ignored")
    reflectance_scale: float = Field(default=1.0, ge=1e-6, le=1e6,
                                     description="the sensor's full-scale reflectance (255 for "
                                                 "0..255); divided out to give the model 0..1")
    corners: bool = Field(default=False, description="add the 8 corners of each box")
    image_width: int = Field(default=1242, ge=1, le=100000,
                             description="camera image size for 2D boxes (with a calib)")
    image_height: int = Field(default=375, ge=1, le=100000)


class ClientError(Exception):
    """A refusal: `status` and `detail` go to the client, `reason` labels yolo3d_rejected_total
    (the status code unless said otherwise)."""

    def __init__(self, status: int, detail: str, headers: dict | None = None,
                 reason: str | None = None):
        self.status, self.detail, self.headers = status, detail, headers
        self.reason = reason or str(status)


class Gate:
    """At most `concurrent` inferences at once and `queue` waiting; the rest are refused."""

    def __init__(self, concurrent: int, queue: int):
        self._sem = asyncio.Semaphore(concurrent)
        self.capacity = concurrent + queue
        self.inside = 0

    def enter(self) -> bool:
        if self.inside >= self.capacity:
            return False
        self.inside += 1
        return True

    def leave(self) -> None:
        self.inside -= 1

    async def run(self, fn, *args):
        async with self._sem:
            return await asyncio.to_thread(fn, *args)


@dataclass
class Service:
    settings: Settings
    metrics: Metrics = field(default_factory=Metrics)
    pipeline: Pipeline | None = None
    ready: bool = False
    gate: Gate | None = None


def load_pipeline(settings: Settings) -> Pipeline:
    """The bundle of the settings on its runtime, warmed up. BundleError / ValueError if not."""
    pipeline = Pipeline(settings.model, provider=settings.provider,
                        precision=settings.precision, threads=settings.threads)
    pipeline.warmup(settings.warmup_rounds)
    return pipeline


def create_app(settings: Settings | None = None, pipeline: Pipeline | None = None) -> FastAPI:
    """The app; `uvicorn --factory yolo3d.server.app:create_app` builds it from YOLO3D_* variables."""
    settings = settings or Settings()
    service = Service(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        service.gate = Gate(settings.max_concurrent, settings.max_queue)
        try:
            service.pipeline = pipeline or await asyncio.to_thread(load_pipeline, settings)
        except (BundleError, ValueError) as e:
            log.error("cannot serve: %s", e)
            raise
        p = service.pipeline
        log.info("serving %s (%s preset, %s) on %s", p.bundle.name, p.config.preset,
                 p.bundle.hash, p.runtime)
        service.ready = True
        yield
        service.ready = False

    app = FastAPI(title="yolo3d", version="1", lifespan=lifespan,
                  description="3D YOLO: oriented 3D boxes from a LiDAR point cloud.")
    app.state.service = service
    app.add_middleware(_MetricsMiddleware, metrics=service.metrics)

    @app.exception_handler(ClientError)
    async def _client_error(request: Request, e: ClientError):
        service.metrics.rejected[e.reason] += 1
        return JSONResponse({"detail": e.detail}, status_code=e.status, headers=e.headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, e: RequestValidationError):
        parts = []
        for err in e.errors():
            where = ".".join(str(x) for x in err.get("loc", ()) if x != "query")
            msg = "unknown parameter" if err.get("type") == "extra_forbidden" else err.get("msg")
            parts.append(f"{where}: {msg}")
        service.metrics.rejected["422"] += 1
        return JSONResponse({"detail": "invalid request: " + "; ".join(parts)}, status_code=422)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, e: Exception):
        log.exception("unexpected error on %s", request.url.path)
        return JSONResponse({"detail": "internal error (logged by the server)"}, status_code=500)

    def require_key(request: Request) -> None:
        key = settings.api_key.get_secret_value() if settings.api_key else None
        if not key:
            return
        got = request.headers.get("authorization", "")
        if not hmac.compare_digest(got.encode(), f"Bearer {key}".encode()):
            raise ClientError(401, "missing or wrong API key: send 'Authorization: Bearer KEY'",
                              {"WWW-Authenticate": "Bearer"})

    def ready_pipeline() -> Pipeline:
        if not service.ready or service.pipeline is None:
            raise ClientError(503, "the model is not loaded yet",
                              {"Retry-After": str(settings.retry_after_s)})
        return service.pipeline

    @app.post("/v1/detect", response_model=DetectResponse, response_model_by_alias=True,
              response_model_exclude_none=True,
              responses=ERRORS, dependencies=[Depends(require_key)],
              openapi_extra={"requestBody": {"required": True, "content": {
                  "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
                  "multipart/form-data": {"schema": {
                      "type": "object", "required": ["points"], "additionalProperties": False,
                      "properties": {"points": {"type": "string", "format": "binary"},
                                     "calib": {"type": "string", "format": "binary"}}}}}}})
    async def detect(request: Request, q: Annotated[DetectQuery, Query()]):
        """Detect objects in one point cloud (float32 rows of `point_dims` columns)."""
        p = ready_pipeline()
        classes = _parse_classes(q.classes, p)
        if not service.gate.enter():
            raise ClientError(503, f"server busy: {service.gate.capacity} requests are already "
                                   "running or queued; retry shortly",
                              {"Retry-After": str(settings.retry_after_s)}, reason="overloaded")
        try:
            t0 = time.perf_counter()
            body, calib_text = await _read_upload(request, settings)
            points = _parse_points(body, q.point_dims, q.reflectance_scale, settings.max_points)
            calib = None
            if calib_text is not None:
                try:
                    calib = kitti.parse_calib(calib_text, "the calib part")
                except ValueError as e:
                    raise ClientError(400, str(e)) from None
                _check_calib(calib)
            parse_ms = (time.perf_counter() - t0) * 1e3
            result: PipelineResult = await service.gate.run(
                lambda: p.detect(points, q.score_threshold, q.nms_iou, classes, q.max_detections))
        finally:
            service.gate.leave()
        timings = {"parse": parse_ms, **result.timings_ms}
        timings["total"] = (time.perf_counter() - t0) * 1e3
        service.metrics.stage_times(timings)
        # Serialised here, once: returning the model would have FastAPI validate and encode it
        # a second time (about a millisecond per answer); response_model still documents it.
        body = _response(result, p, calib, q, timings).model_dump_json(by_alias=True,
                                                                        exclude_none=True)
        return Response(body, media_type="application/json")

    @app.get("/v1/model", dependencies=[Depends(require_key)])
    async def model_info() -> dict:
        """The bundle's manifest, the runtime serving it and the service's limits."""
        p = ready_pipeline()
        return {"name": p.bundle.name, "preset": p.config.preset, "hash": p.bundle.hash,
                "runtime": p.runtime, "provider": p.provider, "precision": p.precision,
                "classes": list(p.config.classes),
                "limits": {"max_points": settings.max_points,
                           "max_body_bytes": settings.max_body_bytes,
                           "max_concurrent": settings.max_concurrent,
                           "max_queue": settings.max_queue},
                "manifest": p.bundle.manifest}

    @app.get("/healthz")
    async def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", responses={503: {"model": ErrorResponse}})
    async def readyz():
        if not service.ready:
            return JSONResponse({"detail": "loading the model"}, status_code=503,
                                headers={"Retry-After": str(settings.retry_after_s)})
        return {"status": "ready", "model": service.pipeline.bundle.name}

    @app.get("/metrics", response_class=PlainTextResponse)
    async def metrics() -> str:
        return service.metrics.render(in_flight=service.gate.inside if service.gate else 0)

    return app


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


def _parse_classes(text: str | None, pipeline: Pipeline) -> tuple[str, ...] | None:
    """'Car,Cyclist' -> ('Car', 'Cyclist'), checked against the model before any upload is read."""
    if text is None:
        return None
    names = tuple(c.strip() for c in text.split(",") if c.strip())
    if not names:
        raise ClientError(422, f"classes: no class name in {text!r}; this model detects "
                               f"{', '.join(pipeline.config.classes)}")
    try:
        pipeline.class_indices(names)
    except ValueError as e:
        raise ClientError(422, f"classes: {e}") from None
    return names


async def _limited_stream(request: Request, settings: Settings):
    """The request body in chunks, refused with 413 past the byte cap (before it is buffered)
    and with 408 when it has not arrived whole within the deadline."""
    total = 0
    deadline = time.monotonic() + settings.body_timeout_s
    stream = request.stream().__aiter__()
    while True:
        left = deadline - time.monotonic()
        try:
            chunk = await asyncio.wait_for(stream.__anext__(), timeout=max(left, 0.001))
        except StopAsyncIteration:
            return
        except asyncio.TimeoutError:
            raise ClientError(408, f"the upload did not arrive within {settings.body_timeout_s:g} s")
        except ClientDisconnect:
            raise ClientError(400, "the client disconnected during the upload")
        total += len(chunk)
        if total > settings.max_body_bytes:
            raise ClientError(413, f"request body over the limit of {settings.max_body_bytes} bytes")
        yield chunk


async def _read_upload(request: Request, settings: Settings) -> tuple[bytes, str | None]:
    """-> (the points' bytes, the calib text or None), from a raw or a multipart body."""
    length = request.headers.get("content-length")
    if length is not None:
        if not length.isdigit():
            raise ClientError(400, f"Content-Length {length!r} is not a number")
        if int(length) > settings.max_body_bytes:
            raise ClientError(413, f"request body of {length} bytes is over the limit of "
                                   f"{settings.max_body_bytes} bytes")
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/octet-stream":
        chunks = [c async for c in _limited_stream(request, settings)]
        return b"".join(chunks), None
    if ctype == "multipart/form-data":
        parser = MultiPartParser(Headers(scope=request.scope), _limited_stream(request, settings),
                                 max_files=2, max_fields=2, max_part_size=settings.max_body_bytes)
        try:
            form = await parser.parse()
        except MultiPartException as e:
            raise ClientError(400, f"malformed multipart body: {e.message}") from None
        try:
            points = form.get("points")
            if points is None or isinstance(points, str):
                raise ClientError(400, "multipart body needs a file part named 'points'")
            data = await points.read()
            calib = form.get("calib")
            if calib is not None and not isinstance(calib, str):
                calib = (await calib.read()).decode("utf-8", errors="replace")
            return data, calib
        finally:
            await form.close()
    raise ClientError(415, f"content type {ctype or 'none'!r}: send the .bin as "
                           "application/octet-stream, or multipart/form-data with a 'points' file")


def _parse_points(body: bytes, point_dims: int, reflectance_scale: float,
                  max_points: int) -> np.ndarray:
    """Raw little-endian float32 rows -> points (N, 4) float32 (x, y, z, reflectance 0..1)."""
    row = FLOAT32_BYTES * point_dims
    if len(body) % row:
        raise ClientError(400, f"body of {len(body)} bytes is not a whole number of points: "
                               f"{point_dims} float32 columns make {row} bytes per point "
                               f"(point_dims={point_dims}; KITTI .bin files have 4)")
    n = len(body) // row
    if n > max_points:
        raise ClientError(413, f"{n} points is over the limit of {max_points}")
    points = np.frombuffer(body, dtype="<f4").reshape(n, point_dims)[:, :4].astype(np.float32)
    if reflectance_scale != 1.0:
        points[:, 3] /= np.float32(reflectance_scale)
    return points


def _check_calib(calib: kitti.Calib) -> None:
    """NaN or Inf in a calib matrix would come out as null in the camera boxes (JSON has no NaN),
    which the schema and the client SDK refuse: such a calib is malformed input, a 400."""
    bad = [f.name for f in dataclasses.fields(calib)
           if getattr(calib, f.name) is not None and not np.isfinite(getattr(calib, f.name)).all()]
    if bad:
        raise ClientError(400, f"the calib part: {', '.join(bad)} holds NaN or Inf")


def _response(result: PipelineResult, p: Pipeline, calib, q: DetectQuery,
              timings: dict[str, float]) -> DetectResponse:
    det, vox, cfg = result.detections, result.voxels, p.config
    names = [cfg.classes[c] for c in det.classes]
    corners = geometry.lidar_box_corners(det.boxes) if q.corners and len(det) else None
    camera = None
    if calib is not None and len(det):
        labels = geometry.lidar_boxes_to_labels(det.boxes, names, det.scores, calib,
                                                (q.image_width, q.image_height))
        if not all(np.isfinite(a).all() for a in (labels.bbox, labels.location, labels.dimensions,
                                                   labels.rotation_y, labels.alpha,
                                                   labels.truncated)):
            # Finite matrices can still overflow float64 (entries near 1e308).
            raise ClientError(400, "the calib part maps the boxes to non-finite camera "
                                   "coordinates: its matrices overflow float64")
        lines = kitti.format_labels(labels).splitlines()
        camera = [CameraBox(bbox=labels.bbox[i].tolist(), location=labels.location[i].tolist(),
                            dimensions=labels.dimensions[i].tolist(),
                            rotation_y=float(labels.rotation_y[i]), alpha=float(labels.alpha[i]),
                            truncated=float(labels.truncated[i]), kitti_line=lines[i])
                  for i in range(len(det))]
    detections = []
    for i, name in enumerate(names):
        x, y, z, l, w, h, yaw = (float(v) for v in det.boxes[i])
        detections.append(Detection(
            cls=name, score=min(1.0, max(0.0, float(det.scores[i]))), x=x, y=y, z=z, l=l, w=w, h=h,
            yaw=yaw, corners=corners[i].tolist() if corners is not None else None,
            camera=camera[i] if camera else None))
    return DetectResponse(
        detections=detections,
        points=PointCounts(received=vox.points_received, kept=vox.points_in_range,
                           dropped_invalid=vox.points_nonfinite),
        voxels=len(vox.coords),
        timings_ms=Timings.model_validate({k: round(v, 3) for k, v in timings.items()}),
        model=ModelRef(name=p.bundle.name, preset=cfg.preset, hash=p.bundle.hash,
                       runtime=p.runtime),
    )
