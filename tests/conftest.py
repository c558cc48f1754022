"""Shared fixtures: the three real KITTI frames that ship in samples/kitti, and the optional
larger real set (92 frames, ../shared/kitti_real) that is too large to ship."""
from __future__ import annotations

import os
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
KITTI_SAMPLES = REPO / "samples" / "kitti"
SAMPLE_IDS = ("000000", "000001", "000002")
# Not in the repository (about 170 MB); YOLO3D_KITTI_REAL points elsewhere.
KITTI_REAL = Path(os.environ.get("YOLO3D_KITTI_REAL", REPO.parent / "shared" / "kitti_real"))



def package_folders() -> dict[str, str]:
    """Each package pyproject.toml installs -> its folder in the repository, through the
    package-dir mapping (yolo3d.model.eval is model/eval)."""
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapped = setuptools.get("package-dir", {})
    folders = {}
    for package in setuptools["packages"]:
        prefix = max((m for m in mapped if package == m or package.startswith(m + ".")),
                     key=len, default=None)
        rest = package[len(prefix):] if prefix else "." + package
        folders[package] = (mapped[prefix] if prefix else "") + rest.replace(".", "/")
        folders[package] = folders[package].lstrip("/")
    return folders

@pytest.fixture(scope="session")
def kitti_root() -> Path:
    if not (KITTI_SAMPLES / "training" / "velodyne").is_dir():
        raise RuntimeError(f"the real KITTI sample frames that ship with the repository are "
                           f"missing from {KITTI_SAMPLES}")
    return KITTI_SAMPLES


@pytest.fixture(scope="session")
def kitti_real_root() -> Path:
    """The 92-frame real set, where this machine has it; a test that needs it is skipped, with
    the reason and the place it looked, where it does not."""
    if not (KITTI_REAL / "training" / "velodyne").is_dir():
        why = (f"needs the real KITTI set (92 frames, not shipped: about 170 MB), looked in "
               f"{KITTI_REAL}; set YOLO3D_KITTI_REAL to its folder")
        # The project's CI has the set beside the clone: there a missing set is a failure, so
        # that these tests can never pass by skipping.
        if os.environ.get("YOLO3D_REQUIRE_KITTI_REAL") == "1":
            pytest.fail(why)
        pytest.skip(why)
    return KITTI_REAL


@pytest.fixture(scope="session")
def frame_clouds(kitti_root, tmp_path_factory) -> dict[str, Path]:
    """Sample frame 000001 written in every format of tests/clouds.py (PCD ascii, binary,
    binary_compressed; PLY ascii, binary; .npy; .npz), intensity on 0..255: {kind: path}.
    Written once for the reader's, the service's, the SDK's and the CLI's tests."""
    from tests.clouds import kitti_points, write_all

    points = kitti_points(kitti_root / "training" / "velodyne" / "000001.bin")
    return write_all(points, tmp_path_factory.mktemp("clouds"), "000001")


@pytest.fixture(scope="session")
def server_url() -> str:
    """Base URL of one real `yolo3d serve` (the shipped bundle, CPU EP) for the whole session."""
    from tests.serving import serve

    with serve(env={"YOLO3D_PROVIDER": "cpu"}) as url:
        yield url
