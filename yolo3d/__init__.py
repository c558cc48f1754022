"""yolo3d: a LiDAR 3D object detector and the service that runs it.

One installed package. Its sub-packages are the folders at the repository's root:
`yolo3d.model` (model/, the detector), `yolo3d.export` (export/, torch -> ONNX bundles),
`yolo3d.server` (server/, the HTTP service), `yolo3d.client` (client/, the SDK and
`yolo3d detect`); `yolo3d.cli` (this folder) is the command line.
"""
from importlib import metadata

# The one place the version is written is pyproject.toml; the installed metadata carries it.
__version__ = metadata.version("yolo3d")
