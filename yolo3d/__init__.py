"""yolo3d: the `yolo3d` command line. The detector itself lives in the `model` package."""

__version__ = "0.1.0"
