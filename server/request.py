"""A /v1/detect request, read: its query, its body (raw or multipart, with a byte cap and a
deadline), its points (a KITTI .bin, PCD, PLY, .npy or .npz, put into the model's frame) and its
calib. Each refusal is a ClientError with a sentence for the client.
"""
from __future__ import annotations

import asyncio
import dataclasses

from typing import Annotated, Literal

import numpy as np
from fastapi import Request
from pydantic import BaseModel, Field, field_validator
from starlette.datastructures import Headers
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import ClientDisconnect

from yolo3d import pointcloud, sensor_frame
from yolo3d.model import kitti
from yolo3d.pointcloud import AUTO, BIN, FORMATS, CloudFileError, CloudInfo, CloudTooLarge
from yolo3d.server.pipeline import DetectOptions, Pipeline
from yolo3d.server.service import ClientError
from yolo3d.server.settings import Settings

FLOAT32_BYTES = pointcloud.FLOAT32_BYTES
MULTIPART = "multipart/form-data"


class DetectQuery(BaseModel):
    """Query parameters of /v1/detect; out-of-range values are answered with 422, and so are
    unknown names (a misspelt `score_treshold` must not silently mean the default)."""

    model_config = {"extra": "forbid"}

    score_threshold: float | None = Field(default=None, ge=0.0, le=1.0,
                                          description="default: the model's (manifest config)")
    nms_iou: float | None = Field(default=None, gt=0.0, le=1.0)
    classes: str | None = Field(default=None, description="comma-separated, e.g. Car,Cyclist")
    max_detections: int | None = Field(default=None, ge=1, le=10000)
    format: Literal[FORMATS] | None = Field(
        default=None, description="the points' file format; default: from the Content-Type (of "
                                  "the body, or of the multipart 'points' part, else its file "
                                  "name's suffix); application/octet-stream is a KITTI .bin")
    point_dims: int = Field(default=4, ge=4, le=16,
                            description="float32 columns per point of a .bin: 4 for KITTI (x, y, "
                                        "z, r), 5 with a ring column; columns past the 4th are "
                                        "ignored")
    reflectance_scale: Literal[AUTO] | Annotated[float, Field(
        ge=pointcloud.SCALE_RANGE[0], le=pointcloud.SCALE_RANGE[1])] = Field(
        default=AUTO, description="divides the reflectance to give the model 0..1: 'auto' (255 "
                                  "when the largest is above 1, else 1), or the sensor's full "
                                  "scale (255 for 0..255, 1 to keep it)")
    sensor_height: float | None = Field(
        default=None, ge=sensor_frame.SENSOR_HEIGHT_RANGE[0],
        le=sensor_frame.SENSOR_HEIGHT_RANGE[1],
        description="metres from the road up to a level sensor; z moves by sensor_height minus "
                    "the model's (KITTI's 1.73 m)")
    extrinsic: str | None = Field(
        default=None, description="4x4 rigid transform sensor -> KITTI LiDAR frame, 16 numbers "
                                  "row-major, comma-separated; not with sensor_height")
    corners: bool = Field(default=False, description="add the 8 corners of each box")
    image_width: int = Field(default=kitti.DEFAULT_IMAGE_SIZE[0], ge=1, le=100000,
                             description="camera image size for 2D boxes (with a calib)")
    image_height: int = Field(default=kitti.DEFAULT_IMAGE_SIZE[1], ge=1, le=100000)

    @field_validator("reflectance_scale", mode="before")
    @classmethod
    def _reflectance_scale(cls, value):
        # One sentence for any bad value, rather than one error per member of the union.
        return pointcloud.reflectance_option(value)


@dataclasses.dataclass(frozen=True)
class Upload:
    """What a detect request carried: the points' bytes, their media type (of the body, or of
    the multipart 'points' part; None when the part had none) and file name (a part's), and the
    calib text (None without a calib part)."""

    data: bytes
    media_type: str | None
    filename: str | None = None
    calib: str | None = None


@dataclasses.dataclass(frozen=True)
class CloudInput:
    """The points as the pipeline gets them, how they were read, and the 4x4 (None: none) that
    moved them into the model's frame."""

    points: np.ndarray
    info: CloudInfo
    transform: np.ndarray | None


def describe_errors(errors: list[dict]) -> str:
    """pydantic's (or FastAPI's) validation errors -> one sentence, `where: what; where: what`
    (the "query" of FastAPI's locations left out, an unknown name said as such)."""
    parts = []
    for err in errors:
        where = ".".join(str(x) for x in err.get("loc", ()) if x != "query")
        msg = "unknown parameter" if err.get("type") == "extra_forbidden" else err.get("msg")
        parts.append(f"{where}: {msg}")
    return "; ".join(parts)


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
    deadline = asyncio.get_running_loop().time() + settings.body_timeout_s
    stream = request.stream().__aiter__()
    while True:
        try:
            # timeout_at, not wait_for: wait_for makes a task for each of a 2 MB body's chunks
            async with asyncio.timeout_at(deadline):
                chunk = await stream.__anext__()
        except StopAsyncIteration:
            return
        except TimeoutError:
            raise ClientError(408, f"the upload did not arrive within {settings.body_timeout_s:g} s")
        except ClientDisconnect:
            raise ClientError(400, "the client disconnected during the upload")
        total += len(chunk)
        if total > settings.max_body_bytes:
            raise ClientError(413, f"request body over the limit of {settings.max_body_bytes} bytes")
        yield chunk


def input_transform(query: DetectQuery, pipeline: Pipeline) -> np.ndarray | None:
    """sensor_height or extrinsic -> the 4x4 into the model's frame (None: neither), checked
    before any upload is read: 422 for both at once or an extrinsic that is not rigid."""
    try:
        return sensor_frame.sensor_transform(query.sensor_height, query.extrinsic,
                                             pipeline.config.sensor_height)
    except ValueError as e:
        raise ClientError(422, str(e)) from None


def _check_length(request: Request, settings: Settings) -> None:
    """413 at once for a Content-Length over the cap, 400 for one that is not a number."""
    length = request.headers.get("content-length")
    if length is not None:
        if not length.isdigit():
            raise ClientError(400, f"Content-Length {length!r} is not a number")
        if int(length) > settings.max_body_bytes:
            raise ClientError(413, f"request body of {length} bytes is over the limit of "
                                   f"{settings.max_body_bytes} bytes")


async def read_body(request: Request, settings: Settings) -> bytes:
    """The whole body, capped in size (413) and time (408), whatever its type."""
    _check_length(request, settings)
    return b"".join([c async for c in _limited_stream(request, settings)])


async def read_upload(request: Request, settings: Settings) -> Upload:
    """The points (and the calib, if any) of a raw or a multipart body."""
    _check_length(request, settings)
    ctype = _media_type(request.headers.get("content-type"))
    if ctype in pointcloud.FORMAT_OF_MEDIA_TYPE:
        return Upload(b"".join([c async for c in _limited_stream(request, settings)]), ctype)
    if ctype == MULTIPART:
        parser = MultiPartParser(Headers(scope=request.scope), _limited_stream(request, settings),
                                 max_files=2, max_fields=2, max_part_size=settings.max_body_bytes)
        try:
            form = await parser.parse()
        except MultiPartException as e:
            raise ClientError(400, f"malformed multipart body: {e.message}") from None
        try:
            # A misspelt part ("calb") must not silently mean "no calib", as an unknown query
            # parameter is refused, and the schema lists these two parts only.
            unknown = [k for k in form.keys() if k not in ("points", "calib")]
            if unknown:
                raise ClientError(400, f"multipart body: unknown part {unknown[0]!r}; the parts "
                                       "are 'points' (the cloud) and 'calib' (optional)")
            points = form.get("points")
            if points is None or isinstance(points, str):
                raise ClientError(400, "multipart body needs a file part named 'points'")
            data = await points.read()
            calib = form.get("calib")
            if calib is not None and not isinstance(calib, str):
                calib = (await calib.read()).decode("utf-8", errors="replace")
            return Upload(data, _media_type(points.content_type) or None, points.filename, calib)
        finally:
            await form.close()
    raise ClientError(415, f"content type {ctype or 'none'!r}: send the points as "
                           f"{_media_list()}, or {MULTIPART} with a 'points' file")


def _media_type(header: str | None) -> str:
    """'Application/X-PCD; charset=x' -> 'application/x-pcd'; '' for none."""
    return (header or "").split(";")[0].strip().lower()


def _media_list() -> str:
    names = [f"{media} ({'KITTI .bin' if fmt == BIN else '.' + fmt})"
             for fmt, media in pointcloud.MEDIA_TYPES.items()]
    return ", ".join(names[:-1]) + " or " + names[-1]


def cloud_format(requested: str | None, upload: Upload) -> str:
    """The format to read the points as: `format=` if given, else the media type's, else (a
    multipart part typed as no format but a .bin's: octet-stream, text/plain, none) its file
    name's suffix, as `curl -F points=@scan.pcd` sends it, else a .bin. 415 when `format=` and
    a media type that names another format disagree."""
    typed = pointcloud.FORMAT_OF_MEDIA_TYPE.get(upload.media_type or "")
    if requested is not None:
        if typed not in (None, BIN, requested):
            raise ClientError(415, f"format={requested}, but the points are sent as "
                                   f"{upload.media_type} ({typed}): say one format")
        return requested
    if typed not in (None, BIN):
        return typed
    if upload.filename:
        return pointcloud.format_of_path(upload.filename) or BIN
    return BIN


def read_points(upload: Upload, query: DetectQuery, transform: np.ndarray | None,
                settings: Settings) -> CloudInput:
    """The upload's points in the model's frame, (N, 4) float32, and how they were read.

    A .bin goes through parse_points and keeps its NaN / Inf rows (the voxelizer drops and
    counts them); the other formats are read by yolo3d.pointcloud, which drops them (counted
    in info.points_dropped). 400 for a file that cannot be read, 413 for too many points, 415
    for another format's file sent as a .bin (or a reader this server lacks), 422 for
    point_dims with a format that names its own fields. Sync: runs in a worker thread."""
    fmt = cloud_format(query.format, upload)
    if fmt == BIN:
        sniffed = pointcloud.sniff_format(upload.data)
        if sniffed is not None:
            raise ClientError(415, f"the points start as a .{sniffed} file does, but are sent as "
                                   f"a KITTI .bin: send them as {pointcloud.MEDIA_TYPES[sniffed]} "
                                   f"or with format={sniffed}")
        points = parse_points(upload.data, query.point_dims, 1.0, settings.max_points)
        scale, auto, notes = pointcloud.scale_reflectance(points, query.reflectance_scale)
        info = CloudInfo(BIN, None, pointcloud.COLUMNS[:3], pointcloud.COLUMNS[3], scale, auto,
                         len(points), 0, tuple(notes))
    else:
        if query.point_dims != pointcloud.KITTI_BIN_COLUMNS:
            raise ClientError(422, f"point_dims: it is for the KITTI .bin layout; a .{fmt} "
                                   "names its own fields")
        try:
            points, info = pointcloud.read_cloud(upload.data, fmt,
                                                 reflectance_scale=query.reflectance_scale,
                                                 max_points=settings.max_points)
        except CloudTooLarge as e:
            raise ClientError(413, str(e)) from None
        except CloudFileError as e:
            raise ClientError(400, str(e)) from None
        except ImportError as e:  # the serve extra installs the readers; a bare install may not
            raise ClientError(415, f"this server cannot read .{fmt} files: {e}") from None
    return CloudInput(sensor_frame.apply_transform(points, transform), info, transform)


def parse_points(body: bytes, point_dims: int, reflectance_scale: float,
                 max_points: int) -> np.ndarray:
    """Raw little-endian float32 rows (a KITTI .bin) -> points (N, 4) float32 (x, y, z,
    reflectance divided by reflectance_scale), NaN / Inf rows kept."""
    try:
        rows = pointcloud.bin_rows(body, point_dims)
    except CloudFileError as e:
        raise ClientError(400, str(e)) from None
    n = len(rows)
    if n > max_points:
        raise ClientError(413, f"{n} points is over the limit of {max_points}")
    points = rows[:, :4].astype(np.float32)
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
