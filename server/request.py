"""A /v1/detect request, read: its query, its body (raw or multipart, with a byte cap and a
deadline), its points and its calib. Each refusal is a ClientError with a sentence for the client.
"""
from __future__ import annotations

import asyncio
import dataclasses
import time

import numpy as np
from fastapi import Request
from pydantic import BaseModel, Field
from starlette.datastructures import Headers
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect

from yolo3d.model import kitti
from yolo3d.server.pipeline import DetectOptions, Pipeline
from yolo3d.server.service import ClientError
from yolo3d.server.settings import Settings

FLOAT32_BYTES = 4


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
    image_width: int = Field(default=kitti.DEFAULT_IMAGE_SIZE[0], ge=1, le=100000,
                             description="camera image size for 2D boxes (with a calib)")
    image_height: int = Field(default=kitti.DEFAULT_IMAGE_SIZE[1], ge=1, le=100000)


def detect_options(query: DetectQuery, pipeline: Pipeline) -> DetectOptions:
    """The query's thresholds and classes ('Car,Cyclist') as the pipeline's options, checked
    against the model before any upload is read: 422 for a class name it does not have."""
    names = None
    if query.classes is not None:
        names = tuple(c.strip() for c in query.classes.split(",") if c.strip())
        if not names:
            raise ClientError(422, f"classes: no class name in {query.classes!r}; this model "
                                   f"detects {', '.join(pipeline.config.classes)}")
    try:
        return pipeline.options(query.score_threshold, query.nms_iou, names, query.max_detections)
    except ValueError as e:
        # DetectQuery bounds the numbers as the pipeline does: only a class name fails here.
        raise ClientError(422, f"classes: {e}") from None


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


async def read_upload(request: Request, settings: Settings) -> tuple[bytes, str | None]:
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


def parse_points(body: bytes, point_dims: int, reflectance_scale: float,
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


def parse_calib(text: str) -> kitti.Calib:
    """The calib part's text -> Calib; 400 when it does not parse or holds NaN or Inf (which
    would come out as null in the camera boxes: JSON has no NaN, and the schema and the client
    SDK refuse null)."""
    try:
        calib = kitti.parse_calib(text, "the calib part")
    except ValueError as e:
        raise ClientError(400, str(e)) from None
    bad = [f.name for f in dataclasses.fields(calib)
           if getattr(calib, f.name) is not None and not np.isfinite(getattr(calib, f.name)).all()]
    if bad:
        raise ClientError(400, f"the calib part: {', '.join(bad)} holds NaN or Inf")
    return calib
