"""The endpoints, on two routers that create_app includes:

    v1    POST /v1/detect, GET /v1/model   (the API key, when one is set)
    ops   GET /healthz, /readyz, /metrics  (open: for probes and scrapers)

Each route takes the app's Service through `Depends(get_service)`.
"""
from __future__ import annotations

import asyncio
import time
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from yolo3d import pointcloud
from yolo3d.model import geometry, kitti
from yolo3d.server.pipeline import Pipeline, PipelineResult
from yolo3d.server.request import (CloudInput, DetectQuery, detect_options, input_transform,
                                   parse_calib, read_points, read_upload)
from yolo3d.server.schemas import (CameraBox, DetectResponse, Detection, ErrorResponse, InputInfo,
                                   ModelRef, PointCounts, Timings)
from yolo3d.server.service import ClientError, ServiceDep, ready_pipeline, require_key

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
    if not gate.enter():
        raise ClientError(503, f"server busy: {gate.capacity} requests are already "
                               "running or queued; retry shortly",
                          {"Retry-After": str(settings.retry_after_s)}, reason="overloaded")
    try:
        t0 = time.perf_counter()
        upload = await read_upload(request, settings)
        # A thread: an ascii PLY or PCD takes a while to parse, and the loop serves the probes.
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
    answer = _response(result, pipeline, query.corners, timings, cloud, query.sensor_height)
    return Response(answer.model_dump_json(by_alias=True, exclude_none=True),
                    media_type="application/json")


@v1.get("/v1/model")
async def model_info(service: ServiceDep,
                     pipeline: Annotated[Pipeline, Depends(ready_pipeline)]) -> dict:
    """The bundle's manifest, the runtime serving it and the service's limits."""
    settings = service.settings
    return {"name": pipeline.bundle.name, "preset": pipeline.config.preset,
            "hash": pipeline.bundle.hash, "runtime": pipeline.runtime,
            "provider": pipeline.provider, "precision": pipeline.precision,
            "classes": list(pipeline.config.classes),
            "limits": {"max_points": settings.max_points,
                       "max_body_bytes": settings.max_body_bytes,
                       "max_concurrent": settings.max_concurrent,
                       "max_queue": settings.max_queue},
            "manifest": pipeline.bundle.manifest}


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


def _response(result: PipelineResult, pipeline: Pipeline, corners: bool,
              timings: dict[str, float], cloud: CloudInput,
              sensor_height: float | None) -> DetectResponse:
    """The pipeline's result -> the answer: boxes (N, 7) as detections, their corners (N, 8, 3)
    when asked for, their camera boxes when the result has labels, counts and timings, and how
    the upload was read. The rows the reader dropped count as received and dropped."""
    det, vox, cfg = result.detections, result.voxels, pipeline.config
    names = [cfg.classes[c] for c in det.classes]
    box_corners = geometry.lidar_box_corners(det.boxes) if corners and len(det) else None
    camera = _camera_boxes(result.labels) if result.labels is not None and len(det) else None
    detections = []
    for i, name in enumerate(names):
        x, y, z, l, w, h, yaw = (float(v) for v in det.boxes[i])
        detections.append(Detection(
            cls=name, score=min(1.0, max(0.0, float(det.scores[i]))), x=x, y=y, z=z, l=l, w=w, h=h,
            yaw=yaw, corners=box_corners[i].tolist() if box_corners is not None else None,
            camera=camera[i] if camera else None))
    info, dropped = cloud.info, cloud.info.points_dropped
    return DetectResponse(
        detections=detections,
        points=PointCounts(received=vox.points_received + dropped, kept=vox.points_kept,
                           dropped_invalid=vox.points_nonfinite + dropped),
        voxels=len(vox.coords),
        timings_ms=Timings.model_validate({k: round(v, 3) for k, v in timings.items()}),
        model=ModelRef(name=pipeline.bundle.name, preset=cfg.preset, hash=pipeline.bundle.hash,
                       runtime=pipeline.runtime),
        input=InputInfo(format=info.format, encoding=info.encoding, fields=list(info.fields),
                        reflectance_field=info.reflectance_field,
                        reflectance_scale=info.reflectance_scale,
                        reflectance_scale_auto=info.reflectance_scale_auto,
                        points_dropped=dropped, sensor_height=sensor_height,
                        transform=cloud.transform.tolist() if cloud.transform is not None else None,
                        warnings=list(info.warnings)),
    )


def _camera_boxes(labels: kitti.Labels) -> list[CameraBox]:
    """KITTI result labels (N) -> their camera boxes, each with its result-file line."""
    if not all(np.isfinite(a).all() for a in (labels.bbox, labels.location, labels.dimensions,
                                               labels.rotation_y, labels.alpha, labels.truncated)):
        # Finite matrices can still overflow float64 (entries near 1e308).
        raise ClientError(400, "the calib part maps the boxes to non-finite camera "
                               "coordinates: its matrices overflow float64")
    lines = kitti.format_labels(labels).splitlines()
    return [CameraBox(bbox=labels.bbox[i].tolist(), location=labels.location[i].tolist(),
                      dimensions=labels.dimensions[i].tolist(),
                      rotation_y=float(labels.rotation_y[i]), alpha=float(labels.alpha[i]),
                      truncated=float(labels.truncated[i]), kitti_line=lines[i])
            for i in range(len(labels))]
