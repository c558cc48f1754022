"""The endpoints, on two routers that create_app includes:

    v1    POST /v1/detect, GET /v1/model   (the API key, when one is set)
    ops   GET /healthz, /readyz, /metrics  (open: for probes and scrapers)

Each route takes the app's Service through `Depends(get_service)`.
"""
from __future__ import annotations

import asyncio
import time
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from yolo3d import pointcloud
from yolo3d.server.answer import build_response, model_summary
from yolo3d.server.pipeline import Pipeline
from yolo3d.server.request import (DetectQuery, cloud_format, detect_options, input_transform,
                                   parse_calib, read_points, read_upload)
from yolo3d.server.schemas import DetectResponse, ErrorResponse
from yolo3d.server.service import ServiceDep, admit, ready_pipeline, require_key

ERRORS = {code: {"model": ErrorResponse} for code in (400, 401, 408, 413, 415, 422, 503)}
# The body is read by hand (streamed, capped), so FastAPI cannot describe it: the schema says it.
BINARY = {"schema": {"type": "string", "format": "binary"}}
DETECT_BODY = {"requestBody": {"required": True, "content": {
    **{media: BINARY for media in pointcloud.MEDIA_TYPES.values()},
    "multipart/form-data": {"schema": {
        "type": "object", "required": ["points"], "additionalProperties": False,
        "properties": {"points": {"type": "string", "format": "binary"},
                       "calib": {"type": "string", "format": "binary"}}}}}}}

v1 = APIRouter(dependencies=[Depends(require_key)])
ops = APIRouter()


@v1.post("/v1/detect", response_model=DetectResponse, response_model_by_alias=True,
         response_model_exclude_none=True, responses=ERRORS, openapi_extra=DETECT_BODY)
async def detect(request: Request, query: Annotated[DetectQuery, Query()], service: ServiceDep):
    """Detect objects in one point cloud: a KITTI .bin (float32 rows of `point_dims` columns),
    PCD, PLY, .npy or .npz, in the format its Content-Type (or `format`) names."""
    # Called here, not as a dependency: dependencies run before the query is validated, and a
    # bad query is a 422 whether or not the model is loaded.
    pipeline = ready_pipeline(service)
    options = detect_options(query, pipeline)
    transform = input_transform(query, pipeline)
    settings, gate = service.settings, service.gate
    admit(service)
    try:
        t0 = time.perf_counter()
        upload = await read_upload(request, settings)
        # A .bin is a view of the body and one copy (0.3 ms for a KITTI frame): read on the
        # loop, which spares the hop to a thread and back (0.4 ms of the parse stage, measured
        # on a KITTI frame: docs/performance.md). The other formats in a thread: an ascii PLY
        # or PCD takes a while to parse, and the loop serves the probes meanwhile.
        if cloud_format(query.format, upload) == pointcloud.BIN:
            cloud = read_points(upload, query, transform, settings)
        else:
            cloud = await asyncio.to_thread(read_points, upload, query, transform, settings)
        calib = parse_calib(upload.calib) if upload.calib is not None else None
        parse_ms = (time.perf_counter() - t0) * 1e3
        result = await gate.run(pipeline.run, cloud.points, options, calib,
                                (query.image_width, query.image_height))
    finally:
        gate.leave()
    timings = {"parse": parse_ms, **result.timings_ms}
    timings["total"] = (time.perf_counter() - t0) * 1e3
    service.metrics.stage_times(timings)
    # Serialised here, once: returning the model would have FastAPI validate and encode it
    # a second time (about a millisecond per answer); response_model still documents it.
    answer = build_response(result, pipeline, query.corners, timings, cloud, query.sensor_height)
    return Response(answer.model_dump_json(by_alias=True, exclude_none=True),
                    media_type="application/json")


@v1.get("/v1/model")
async def model_info(service: ServiceDep,
                     pipeline: Annotated[Pipeline, Depends(ready_pipeline)]) -> dict:
    """The bundle's manifest, the runtime serving it and the service's limits."""
    settings = service.settings
    return {**model_summary(pipeline),
            "limits": {"max_points": settings.max_points,
                       "max_body_bytes": settings.max_body_bytes,
                       "max_concurrent": settings.max_concurrent,
                       "max_queue": settings.max_queue}}


@ops.get("/healthz")
async def healthz() -> dict:
    return {"status": "ok"}


@ops.get("/readyz", responses={503: {"model": ErrorResponse}})
async def readyz(service: ServiceDep):
    if not service.ready:
        return JSONResponse({"detail": "loading the model"}, status_code=503,
                            headers={"Retry-After": str(service.settings.retry_after_s)})
    return {"status": "ready", "model": service.pipeline.bundle.name}


@ops.get("/metrics", response_class=PlainTextResponse)
async def metrics(service: ServiceDep) -> str:
    return service.metrics.render(in_flight=service.gate.inside if service.gate else 0)
