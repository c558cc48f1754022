"""What a model bundle is on disk, shared by the side that writes it (export) and the side that
reads it (server): the manifest's name and format tag, the graphs a variant holds, the hash.
Standard library only."""
from __future__ import annotations

import hashlib
from pathlib import Path

# 2: the VFE takes the voxels' points (P, 7) and their voxel (P,), not the padded (N, T, 7).
BUNDLE_FORMAT = "yolo3d-bundle-2"
MANIFEST = "model.json"
GRAPHS = ("vfe", "3dnet")
# A variant may also hold a graph's form for one runtime: key -> the graph it stands for. The
# OpenVINO runtime runs "3dnet_openvino" where a bundle has one (the same function, its sparse
# front in scatters, which OpenVINO runs faster and onnxruntime's CPU EP slower than the
# gathers of 3dnet.onnx: export/onnx_export.py), else "3dnet".
RUNTIME_GRAPHS = {"3dnet_openvino": "3dnet"}


def sha256(path: Path) -> str:
    """Hex SHA-256 of a file, read in 1 MB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
