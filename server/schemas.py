"""The service's wire format: what `POST /v1/detect` answers, as pydantic models.

The server builds these and publishes them in its OpenAPI schema; the client keeps its own
models of the same answers (client/models.py), and tests/client/test_models.py checks the two
against each other through that schema.
"""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

API_VERSION = "v1"


class CameraBox(BaseModel):
    """The detection in KITTI's camera-2 frame (present when a calib was sent)."""

    bbox: list[float] = Field(description="2D box in the image, pixels: left, top, right, bottom")
    location: list[float] = Field(description="bottom centre x, y, z in the rectified camera frame, m")
    dimensions: list[float] = Field(description="h, w, l in metres (KITTI's order)")
    rotation_y: float
    alpha: float
    truncated: float
    kitti_line: str = Field(description="the detection as a line of a KITTI result file")


class Detection(BaseModel):
    """One oriented 3D box in the LiDAR frame (x forward, y left, z up, metres, radians)."""

    model_config = ConfigDict(populate_by_name=True)

    cls: str = Field(alias="class", description="class name, e.g. Car")
    score: float = Field(ge=0.0, le=1.0)
    x: float
    y: float
    z: float = Field(description="height of the box's centre")
    l: float = Field(description="length along the heading")
    w: float = Field(description="width across the heading")
    h: float = Field(description="height")
    yaw: float = Field(description="heading about z, radians, 0 = +x, counter-clockwise")
    corners: list[list[float]] | None = Field(
        default=None, description="8 corners (x, y, z) in the LiDAR frame, when asked for")
    camera: CameraBox | None = None


class PointCounts(BaseModel):
    received: int = Field(description="rows in the upload")
    kept: int = Field(description="finite rows inside the model's range")
    dropped_invalid: int = Field(description="rows with NaN or Inf, dropped")


class Timings(BaseModel):
    """Wall time of each stage of this request, milliseconds."""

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
    hash: str = Field(description="short SHA-256 of the bundle's manifest")
    runtime: str = Field(description="execution provider and precision, e.g. CPUExecutionProvider fp32")


class InputInfo(BaseModel):
    """How the points were read and put into the model's frame."""

    format: str = Field(description="the file format read: bin, pcd, ply, npy or npz")
    encoding: str | None = Field(
        default=None, description="PCD: ascii, binary or binary_compressed; PLY: ascii, "
                                  "binary_little_endian or binary_big_endian")
    fields: list[str] = Field(description="the fields (or columns) read as x, y, z")
    reflectance_field: str | None = Field(
        default=None, description="the field read as reflectance; absent: none was found and "
                                  "every reflectance is 0")
    reflectance_scale: float = Field(description="what the reflectance was divided by")
    reflectance_scale_auto: bool = Field(description="whether 'auto' chose reflectance_scale")
    points_dropped: int = Field(
        description="rows with NaN or Inf dropped while reading the file (padding of an "
                    "organised cloud); counted in points.received and points.dropped_invalid")
    sensor_height: float | None = Field(default=None, description="as given, metres")
    transform: list[list[float]] | None = Field(
        default=None, description="the 4x4 applied to x, y, z (sensor -> the model's frame, "
                                  "from sensor_height or extrinsic); absent: none. The "
                                  "detections are in the frame it leads to")
    warnings: list[str] = Field(default_factory=list,
                                description="what the caller should know, e.g. no reflectance")


class DetectResponse(BaseModel):
    model_config = ConfigDict(populate_by_name=True)

    detections: list[Detection]
    points: PointCounts
    voxels: int
    timings_ms: Timings
    model: ModelRef
    input: InputInfo | None = Field(default=None, description="how the upload was read")


class ErrorResponse(BaseModel):
    detail: str
