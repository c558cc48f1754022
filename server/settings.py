"""Every setting of the service, from the command line or from YOLO3D_* environment variables."""
from __future__ import annotations

from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

from yolo3d.server.pipeline import Precision, Provider


class Settings(BaseSettings):
    """`YOLO3D_MODEL=/bundles/x yolo3d serve` is the same as `yolo3d serve --model /bundles/x`."""

    model_config = SettingsConfigDict(env_prefix="YOLO3D_", extra="ignore")

    model: Path | None = Field(default=None, description="bundle folder; default: the shipped one")
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    workers: int = Field(default=1, ge=1, description="uvicorn worker processes")
    provider: Provider = Field(default="auto", description="auto, cuda, openvino or cpu")
    precision: Precision = Field(default="auto", description="auto, fp32, fp16, bf16 or int8")
    threads: int | None = Field(default=None, ge=1,
                                description="onnxruntime threads of the 3dnet graph (default: all "
                                            "cores; the VFE's kernels run on one, and on the "
                                            "OpenVINO runtime in one part a thread, side by side)")
    api_key: SecretStr | None = Field(default=None,
                                      description="when set, /v1/* needs 'Authorization: Bearer KEY'")
    # Inference runs one at a time by default: each run already uses every core, so two at once
    # only interleave and both get slower. Requests beyond that wait in a short queue; past it
    # they are refused at once with 503 rather than piling up latency.
    max_concurrent: int = Field(default=1, ge=1)
    max_queue: int = Field(default=8, ge=0)
    retry_after_s: int = Field(default=1, ge=1)
    # A KITTI frame is about 120k points (1.9 MB); the caps leave room for denser sensors.
    max_points: int = Field(default=2_000_000, ge=1)
    max_body_bytes: int = Field(default=64 * 1024 * 1024, ge=1)
    # An upload that has not arrived whole after this long is cut off (a slow or stalled client
    # must not hold a connection and its buffer forever).
    body_timeout_s: float = Field(default=30.0, gt=0)
    # A connection must send a whole request head this soon after it opens (or after its last
    # response), else it is closed (server/connections.py): idle and trickling connections
    # otherwise held their sockets without end.
    header_timeout_s: float = Field(default=10.0, gt=0)
    warmup_rounds: int = Field(default=2, ge=0)
    log_level: str = "info"
