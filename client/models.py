"""The answers of a yolo3d server, as the client reads them (pydantic).

The client owns these models rather than importing the server's, so it installs and runs with
nothing of the server (docs/design.md §9). tests/client/test_models.py checks them against the
OpenAPI schema a real server publishes, so the two cannot drift apart silently.
"""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

API_VERSION = "v1"


class CameraBox(BaseModel):
    """A detection in KITTI's camera-2 frame (when a calib was sent)."""

    bbox: list[float]  # left, top, right, bottom, pixels
    location: list[float]  # bottom centre in the rectified camera frame, m
    dimensions: list[float]  # h, w, l, m
    rotation_y: float
    alpha: float
    truncated: float
    kitti_line: str


class Detection(BaseModel):
    """An oriented box in the LiDAR frame: centre x y z, l along the heading, w across, h up
    (metres), yaw about z from +x (radians)."""

    model_config = ConfigDict(populate_by_name=True)

    cls: str = Field(alias="class")
    score: float
    x: float
    y: float
    z: float
    l: float
    w: float
    h: float
    yaw: float
    corners: list[list[float]] | None = None  # 8 x (x, y, z), when asked for
    camera: CameraBox | None = None


class PointCounts(BaseModel):
    received: int
    kept: int
    dropped_invalid: int


class Timings(BaseModel):
    """Milliseconds per stage, as the server measured them."""

    model_config = ConfigDict(populate_by_name=True)

    parse: float
    voxelize: float
    vfe: float
    net: float = Field(alias="3dnet")
    decode_nms: float
    total: float


class ModelRef(BaseModel):
    name: str
    preset: str
    hash: str
    runtime: str


class InputInfo(BaseModel):
    """How the server read the points (format, fields, reflectance divisor, NaN / Inf rows it
    dropped) and the 4x4 it moved them by into the model's frame (None: none)."""

    format: str
    encoding: str | None = None  # PCD ascii / binary / binary_compressed, PLY ascii / binary_*
    fields: list[str]  # read as x, y, z
    reflectance_field: str | None = None  # None: none found, reflectance 0
    reflectance_scale: float
    reflectance_scale_auto: bool
    points_dropped: int
    sensor_height: float | None = None
    transform: list[list[float]] | None = None  # 4x4, sensor -> the model's frame
    warnings: list[str] = Field(default_factory=list)


class DetectResponse(BaseModel):
    """The answer of POST /v1/detect. `input` is None from a server older than the file formats."""

    detections: list[Detection]
    points: PointCounts
    voxels: int
    timings_ms: Timings
    model: ModelRef
    input: InputInfo | None = None
