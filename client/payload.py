"""What the clients send: a point cloud and a calib as the bytes and text of /v1/detect, its
query string, and the request that carries them (built once, sent perhaps several times).

A file is sent as it is on disk, with the media type of its format (yolo3d.pointcloud's
MEDIA_TYPES: a .pcd as application/x-pcd, a .bin as application/octet-stream): the server is
the one place that reads files, so the SDK, `yolo3d detect` and curl get the same reading, its
answer says what was read, and a client needs neither pypcd4 nor plyfile to send one.

Input that cannot be sent (a missing file, an array of the wrong shape) is refused here, before
anything goes on the wire: ValueError, FileNotFoundError or TypeError."""
from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from yolo3d import pointcloud, sensor_frame
from yolo3d.client.models import API_VERSION
from yolo3d.pointcloud import BIN, FORMATS, MEDIA_TYPES

# What `detect` takes as a point cloud: a path (.bin, .pcd, .ply, .npy, .npz), a file's raw
# bytes (a .bin's unless input_format says otherwise), or an (N, D) array.
PointsInput = str | os.PathLike | bytes | bytearray | memoryview | np.ndarray
# A KITTI calib: a file path, or the file's text (a str holding a newline, or bytes).
CalibInput = str | os.PathLike | bytes
# A sensor -> KITTI LiDAR extrinsic: a 4x4 array-like, or a file holding one (.npy or text).
ExtrinsicInput = str | os.PathLike | np.ndarray | Sequence

DETECT_PATH = f"/{API_VERSION}/detect"
MODEL_PATH = f"/{API_VERSION}/model"


@dataclass
class _Request:
    """One HTTP request, prepared once and sent (perhaps several times) by either client."""

    method: str
    path: str
    params: dict[str, str] = field(default_factory=dict)
    content: bytes | None = None
    files: dict[str, tuple] | None = None
    headers: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class CloudPayload:
    """A point cloud as it goes out: the bytes, the point_dims to send (None: the server's
    default, and for every format but .bin), a file name and the media type."""

    body: bytes
    point_dims: int | None
    name: str
    media_type: str


def cloud_payload(points_or_path: PointsInput, input_format: str | None = None,
                  point_dims: int | None = None) -> CloudPayload:
    """A path, bytes or an array -> what is sent. A path's format is input_format, else its
    suffix's (an unknown suffix is a KITTI .bin, as every path was before the other formats);
    bytes are a .bin unless input_format says otherwise; an array always goes as .bin rows.
    point_dims (float32 columns) is for a .bin only."""
    if input_format is not None and input_format not in FORMATS:
        raise ValueError(f"input_format must be one of {', '.join(FORMATS)}, got {input_format!r}")
    if isinstance(points_or_path, np.ndarray):
        if input_format not in (None, BIN):
            raise ValueError(f"input_format={input_format!r}: an array is sent as float32 rows "
                             "(a .bin); input_format is for files and their bytes")
        body, dims, name = points_payload(points_or_path, point_dims)
        return CloudPayload(body, dims, name, MEDIA_TYPES[BIN])
    fmt = input_format
    if fmt is None and isinstance(points_or_path, (str, os.PathLike)):
        fmt = pointcloud.format_of_path(points_or_path)
    fmt = fmt or BIN
    if fmt != BIN and point_dims is not None:
        raise ValueError(f"point_dims is for the float32 rows of a .bin; a .{fmt} names its "
                         "own fields")
    body, dims, name = points_payload(points_or_path, point_dims)
    return CloudPayload(body, dims, name, MEDIA_TYPES[fmt])


def extrinsic_param(extrinsic: ExtrinsicInput) -> str:
    """A 4x4 array-like, or a file holding one -> the `extrinsic` query value (16 numbers,
    row-major). ValueError (not 4x4, not rigid) or FileNotFoundError before anything is sent."""
    if isinstance(extrinsic, (str, os.PathLike)):
        extrinsic = sensor_frame.load_extrinsic(extrinsic)
    return sensor_frame.format_extrinsic(extrinsic)


def points_payload(points_or_path: PointsInput, point_dims: int | None = None
                   ) -> tuple[bytes, int | None, str]:
    """A point cloud as the bytes of a KITTI .bin -> (body, point_dims to send, a name for it).

    A path is read as it is (the server checks its length); raw bytes are sent untouched; an
    array (N, D) float-convertible with D >= 4 becomes float32 little-endian, C-contiguous rows,
    and D is the point_dims sent unless `point_dims` is given (then it must equal D).
    point_dims None in the result means "the server's default" (4)."""
    if isinstance(points_or_path, np.ndarray):
        arr = points_or_path
        if arr.ndim != 2:
            raise ValueError(f"points must be a 2-D array (N, D), got shape {arr.shape}")
        if arr.shape[1] < 4:
            raise ValueError(f"points need at least 4 columns (x, y, z, reflectance), got shape "
                             f"{arr.shape}")
        if point_dims is not None and point_dims != arr.shape[1]:
            raise ValueError(f"point_dims={point_dims} but the array has {arr.shape[1]} columns")
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise ValueError(f"points must be numeric, got dtype {arr.dtype}")
        body = np.ascontiguousarray(arr, dtype="<f4").tobytes()
        return body, arr.shape[1], f"array{arr.shape[0]}x{arr.shape[1]}.bin"
    if isinstance(points_or_path, (bytes, bytearray, memoryview)):
        return bytes(points_or_path), point_dims, "points.bin"
    if isinstance(points_or_path, (str, os.PathLike)):
        path = Path(points_or_path)
        if not path.is_file():
            raise FileNotFoundError(f"no point cloud file {path}")
        return path.read_bytes(), point_dims, path.name
    raise TypeError(f"points_or_path must be a path, bytes or a NumPy array, got "
                    f"{type(points_or_path).__name__}")


def calib_text(calib: CalibInput) -> str:
    """A KITTI calib given as a path or as its text -> the text.

    A str holding a newline is the text itself (a calib file has 7 lines); any other str, or a
    Path, names a file. bytes are the file's content, UTF-8."""
    if isinstance(calib, (bytes, bytearray)):
        return bytes(calib).decode("utf-8")
    if isinstance(calib, str) and "\n" in calib:
        return calib
    if isinstance(calib, (str, os.PathLike)):
        path = Path(calib)
        if not path.is_file():
            raise FileNotFoundError(f"no calib file {path}")
        return path.read_text()
    raise TypeError(f"calib must be a path or the calib text, got {type(calib).__name__}")


def _bool(v: bool) -> str:
    return "true" if v else "false"


def detect_params(*, score_threshold: float | None = None, nms_iou: float | None = None,
                  classes: str | Iterable[str] | None = None, max_detections: int | None = None,
                  point_dims: int | None = None, reflectance_scale: float | str | None = None,
                  corners: bool = False, image_width: int | None = None,
                  image_height: int | None = None, sensor_height: float | None = None,
                  extrinsic: ExtrinsicInput | None = None,
                  input_format: str | None = None) -> dict[str, str]:
    """The query string of /v1/detect; options left as None are not sent (the server's defaults
    apply). Ranges are checked by the server, which answers 422 with a sentence; an extrinsic
    is checked here, as it is turned into its 16 numbers. input_format goes as `format`: the
    Content-Type says it too, but a multipart part's file name would otherwise outweigh it."""
    if isinstance(classes, str):
        classes = [c.strip() for c in classes.split(",")]
    values: dict[str, Any] = {
        "score_threshold": score_threshold, "nms_iou": nms_iou,
        "classes": ",".join(c for c in classes if c) if classes is not None else None,
        "max_detections": max_detections, "point_dims": point_dims,
        "reflectance_scale": reflectance_scale,
        "corners": _bool(True) if corners else None,
        "image_width": image_width, "image_height": image_height,
        "sensor_height": sensor_height,
        "extrinsic": extrinsic_param(extrinsic) if extrinsic is not None else None,
        "format": input_format,
    }
    return {k: str(v) for k, v in values.items() if v is not None}


def _detect_request(points_or_path: PointsInput, calib: CalibInput | None,
                    headers: dict[str, str], options: dict[str, Any]) -> _Request:
    """One `detect` call (options: detect_params' keywords and input_format) -> its POST
    /v1/detect: the points as the body, with their format's media type, or, with a calib, both
    as a multipart upload (the points part typed the same)."""
    options = dict(options)
    cloud = cloud_payload(points_or_path, options.get("input_format"),
                          options.pop("point_dims", None))
    params = detect_params(point_dims=cloud.point_dims, **options)
    if calib is None:
        return _Request("POST", DETECT_PATH, params, content=cloud.body,
                        headers={**headers, "Content-Type": cloud.media_type})
    files = {"points": (cloud.name, cloud.body, cloud.media_type),
             "calib": ("calib.txt", calib_text(calib).encode("utf-8"), "text/plain")}
    return _Request("POST", DETECT_PATH, params, files=files, headers=dict(headers))


def _per_item(calib: CalibInput | Sequence[CalibInput | None] | None, n: int
              ) -> list[CalibInput | None]:
    """`calib` of detect_many: one for every item, or a list/tuple with one per item -> n."""
    if isinstance(calib, (list, tuple)):
        if len(calib) != n:
            raise ValueError(f"calib has {len(calib)} entries for {n} items")
        return list(calib)
    return [calib] * n
