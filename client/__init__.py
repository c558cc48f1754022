"""The Python client SDK of the yolo3d service and the `yolo3d detect` command.

    from yolo3d.client import Yolo3DClient
    with Yolo3DClient("http://localhost:8000") as c:
        print(c.detect("000001.bin").detections)

It imports nothing of the project's other packages (its response models are its own,
`yolo3d.client.models`, checked against the server's OpenAPI schema by a test); no torch, onnx,
onnxruntime or FastAPI. The names below are
resolved on first use (PEP 562): `import yolo3d.client.command`, which the `yolo3d` CLI does to list
its subcommands, must not need httpx or pydantic, which a base install (numpy, tqdm,
matplotlib) does not have.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "Yolo3DClient": "yolo3d.client.sdk", "AsyncYolo3DClient": "yolo3d.client.sdk",
    "Yolo3DError": "yolo3d.client.errors", "Yolo3DHTTPError": "yolo3d.client.errors",
    "Yolo3DConnectionError": "yolo3d.client.errors",
    "DetectResponse": "yolo3d.client.models", "Detection": "yolo3d.client.models",
    "CameraBox": "yolo3d.client.models", "PointCounts": "yolo3d.client.models",
    "Timings": "yolo3d.client.models",
    "ModelRef": "yolo3d.client.models", "InputInfo": "yolo3d.client.models",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'yolo3d.client' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
