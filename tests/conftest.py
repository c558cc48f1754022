"""Shared fixtures: the three real KITTI frames that ship in ../shared/kitti_samples."""
from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
KITTI_SAMPLES = REPO.parent / "shared" / "kitti_samples"
SAMPLE_IDS = ("000000", "000001", "000002")


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    if not (KITTI_SAMPLES / "training" / "velodyne").is_dir():
        raise RuntimeError(
            f"the real KITTI sample frames are expected in {KITTI_SAMPLES} (the project's shared/ "
            "folder beside the checkout); the tests use them as real data"
        )
    return KITTI_SAMPLES


@pytest.fixture(scope="session")
def server_url() -> str:
    """Base URL of one real `yolo3d serve` (the shipped bundle, CPU EP) for the whole session."""
    from tests.serving import serve

    with serve(env={"YOLO3D_PROVIDER": "cpu"}) as url:
        yield url
