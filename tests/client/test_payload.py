"""What the clients send, built without a server: the point cloud's bytes and the calib's text
(tests/client/test_sdk.py checks what reaches the wire)."""
from __future__ import annotations

import numpy as np

from yolo3d.client.payload import calib_text, points_payload


def test_payload_helpers(tmp_path):
    strided = np.arange(24, dtype=np.float32).reshape(3, 8)[:, ::2]  # not C-contiguous
    body, dims, _ = points_payload(strided)
    assert body == np.ascontiguousarray(strided).tobytes() and dims == 4
    body, dims, name = points_payload(bytearray(b"x" * 16), point_dims=4)
    assert body == b"x" * 16 and dims == 4 and name == "points.bin"
    f = tmp_path / "c.txt"
    f.write_text("P0: 1 2 3\n")
    assert calib_text(str(f)) == calib_text(f) == calib_text(b"P0: 1 2 3\n") == "P0: 1 2 3\n"
