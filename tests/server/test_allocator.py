"""server/allocator.py: the served NumPy steps stop taking fresh pages from the kernel on every
request. Each case runs in a process of its own, since the setting is the process's."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# Requests as the server runs them: a fresh body each time, its level + voxelize on a worker
# thread (the inference gate's), some churn of the event loop's between them. Prints the minor
# page faults per request over the last 6 of 12, and what retain_freed_memory returned.
REQUESTS = r"""
import json, resource, sys
from concurrent.futures import ThreadPoolExecutor
import numpy as np
from yolo3d.model.ground import level_points
from yolo3d.model.voxelize import voxelize
from yolo3d.server.allocator import retain_freed_memory
from yolo3d.server.bundle import load_bundle

applied = retain_freed_memory() if sys.argv[2] == "retain" else None
config = load_bundle().config
body = open(sys.argv[1], "rb").read()

def request():
    points = np.frombuffer(bytes(body), np.float32).reshape(-1, 4)
    voxelize(level_points(points, config)[0], config)

pool = ThreadPoolExecutor(1)
for i in range(12):
    if i == 6:
        start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    pool.submit(request).result()
    churn = bytearray(3_000_000)
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start) / 6
print(json.dumps({"applied": applied, "faults": faults}))
"""


def run(kitti_root: Path, mode: str, **env: str) -> dict:
    frame = kitti_root / "training" / "velodyne" / "000001.bin"
    out = subprocess.run([sys.executable, "-c", REQUESTS, str(frame), mode], check=True,
                         capture_output=True, text=True, cwd=ROOT,
                         env={**os.environ, **env}, timeout=300)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc: Linux")
def test_requests_reuse_the_memory_the_last_one_freed(kitti_root):
    default = run(kitti_root, "default")
    kept = run(kitti_root, "retain")
    assert kept["applied"] is True
    # The default takes a KITTI frame's working set anew each time (about 1,900 faults a
    # request here); retained, the same pages serve the next request.
    assert kept["faults"] <= max(50, default["faults"] / 10), (default, kept)


def test_an_operator_s_malloc_setting_wins(kitti_root):
    for name in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"):
        assert run(kitti_root, "retain", **{name: "131072"})["applied"] is False
