"""What the clients send: a point cloud and a calib as the bytes and text of /v1/detect, its
query string, and the request that carries them (built once, sent perhaps several times).

Input that cannot be sent (a missing file, an array of the wrong shape) is refused here, before
anything goes on the wire: ValueError, FileNotFoundError or TypeError."""
from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from yolo3d.client.models import API_VERSION

# What `detect` takes as a point cloud: a .bin path, the raw .bin bytes, or an (N, D) array.
PointsInput = str | os.PathLike | bytes | bytearray | memoryview | np.ndarray
# A KITTI calib: a file path, or the file's text (a str holding a newline, or bytes).
CalibInput = str | os.PathLike | bytes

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
                  point_dims: int | None = None, reflectance_scale: float | None = None,
                  corners: bool = False, image_width: int | None = None,
                  image_height: int | None = None) -> dict[str, str]:
    """The query string of /v1/detect; options left as None are not sent (the server's defaults
    apply). Ranges are checked by the server, which answers 422 with a sentence."""
    if isinstance(classes, str):
        classes = [c.strip() for c in classes.split(",")]
    values: dict[str, Any] = {
        "score_threshold": score_threshold, "nms_iou": nms_iou,
        "classes": ",".join(c for c in classes if c) if classes is not None else None,
        "max_detections": max_detections, "point_dims": point_dims,
        "reflectance_scale": reflectance_scale,
        "corners": _bool(True) if corners else None,
        "image_width": image_width, "image_height": image_height,
    }
    return {k: str(v) for k, v in values.items() if v is not None}


def _detect_request(points_or_path: PointsInput, calib: CalibInput | None,
                    headers: dict[str, str], options: dict[str, Any]) -> _Request:
    """One `detect` call (options: detect_params' keywords) -> its POST /v1/detect: the raw
    points as the body, or, with a calib, both as a multipart upload."""
    options = dict(options)
    body, dims, name = points_payload(points_or_path, options.pop("point_dims", None))
    params = detect_params(point_dims=dims, **options)
    if calib is None:
        return _Request("POST", DETECT_PATH, params, content=body,
                        headers={**headers, "Content-Type": "application/octet-stream"})
    files = {"points": (name, body, "application/octet-stream"),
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
