"""A sensor's frame -> the frame the model was trained in: KITTI's LiDAR frame (x forward, y
left, z up, metres), with the sensor `sensor_height` metres above the road (the bundle's
config.sensor_height, 1.73 m for KITTI's HDL-64E).

Two ways to say where the sensor is, one at a time:

- sensor_height H: the sensor sits level, H metres above the road. Its road lies at z = -H,
  the model's at z = -1.73, so every point moves by dz = H - 1.73 (z' = z + H - 1.73): a sensor
  mounted higher (H = 2.0) sees the road lower, and its points move up by 0.27 m.
- extrinsic E: a 4x4 rigid transform, sensor frame -> KITTI's LiDAR frame, row-major:
  [x' y' z' 1] = E [x y z 1]. Its translation includes the height difference (E[2, 3] =
  H - 1.73 for a sensor H metres up); its rotation levels a tilted mount or turns a sensor
  whose x does not point forward.

Boxes come back in the model's frame, the frame the points were moved into; the answer carries
the 4x4 that was applied, so a caller can take boxes back with its inverse.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

EXTRINSIC_SHAPE = (4, 4)
EXTRINSIC_VALUES = 16
# R^T R may differ from I by this much: room for a matrix written with 4 decimals.
RIGID_TOLERANCE = 1e-3
SENSOR_HEIGHT_RANGE = (0.0, 10.0)  # metres above the road: a car's roof to a mast
_SEPARATORS = re.compile(r"[\s,;]+")


def check_extrinsic(matrix: object) -> np.ndarray:
    """Anything array-like -> the extrinsic (4, 4) float64, if it is a rigid transform: finite,
    a bottom row of 0 0 0 1 and a rotation (orthonormal, determinant +1) top-left. ValueError
    with a sentence otherwise (the model needs metres in a right-handed frame, so a scale or a
    mirror would detect nothing that is there)."""
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"the extrinsic must be 4x4 numbers, got "
                         f"{type(matrix).__name__}") from None
    if m.size == EXTRINSIC_VALUES and m.shape != EXTRINSIC_SHAPE and m.ndim == 1:
        m = m.reshape(EXTRINSIC_SHAPE)
    if m.shape != EXTRINSIC_SHAPE:
        raise ValueError(f"the extrinsic must be 4x4 (16 numbers, row-major), got shape {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError("the extrinsic holds NaN or Inf")
    if not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0), rtol=0, atol=1e-9):
        raise ValueError(f"the extrinsic's bottom row must be 0 0 0 1, got {_row(m[3])}")
    r = m[:3, :3]
    off = float(np.abs(r.T @ r - np.eye(3)).max())
    if off > RIGID_TOLERANCE or np.linalg.det(r) < 0:
        raise ValueError(f"the extrinsic's top-left 3x3 is not a rotation (R^T R is {off:.3g} from "
                         f"I, det {np.linalg.det(r):.3g}): it must be a rigid transform, sensor "
                         "frame -> KITTI LiDAR frame, in metres")
    return m


def parse_extrinsic(text: str) -> np.ndarray:
    """'r00,r01,r02,tx,r10,...,0,0,0,1' (16 numbers, row-major; commas, spaces or semicolons
    between them) -> the checked extrinsic (4, 4) float64. ValueError with a sentence."""
    words = [w for w in _SEPARATORS.split(text.strip()) if w]
    try:
        values = [float(w) for w in words]
    except ValueError:
        raise ValueError(f"the extrinsic must be {EXTRINSIC_VALUES} numbers, row-major, got "
                         f"{text[:80]!r}") from None
    if len(values) != EXTRINSIC_VALUES:
        raise ValueError(f"the extrinsic must be {EXTRINSIC_VALUES} numbers (4x4, row-major), got "
                         f"{len(values)}")
    return check_extrinsic(values)


def format_extrinsic(matrix: object) -> str:
    """The extrinsic (4, 4) -> the query string's 16 comma-separated numbers, each written so
    that it reads back as the same float64."""
    return ",".join(repr(float(v)) for v in check_extrinsic(matrix).ravel())


def load_extrinsic(path: str | os.PathLike) -> np.ndarray:
    """A file holding the extrinsic -> (4, 4) float64: an .npy of 16 numbers, or text with 16
    numbers (4 lines of 4 as `np.savetxt` writes them; '#' starts a comment)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no extrinsic file {path}")
    if path.suffix.lower() == ".npy":
        try:
            return check_extrinsic(np.load(path, allow_pickle=False))
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
    text = "\n".join(line.split("#", 1)[0] for line in path.read_text().splitlines())
    try:
        return parse_extrinsic(text)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def check_sensor_height(height: float) -> float:
    lo, hi = SENSOR_HEIGHT_RANGE
    if not lo <= height <= hi:  # NaN fails too
        raise ValueError(f"sensor_height must be in [{lo:g}, {hi:g}] metres above the road, "
                         f"got {height!r}")
    return float(height)


def sensor_transform(sensor_height: float | None, extrinsic: object | None,
                     model_sensor_height: float) -> np.ndarray | None:
    """What moves a sensor's points into the model's frame -> (4, 4) float64, None for nothing
    (neither given). sensor_height: the translation dz = sensor_height - model_sensor_height;
    extrinsic: itself, checked (a 4x4 array-like, or the text of parse_extrinsic). ValueError
    when both are given (the extrinsic's translation already places the sensor)."""
    if sensor_height is not None and extrinsic is not None:
        raise ValueError("give sensor_height or extrinsic, not both: the extrinsic's translation "
                         "already holds the sensor's height (its z row: height - "
                         f"{model_sensor_height:g})")
    if isinstance(extrinsic, str):
        return parse_extrinsic(extrinsic)
    if extrinsic is not None:
        return check_extrinsic(extrinsic)
    if sensor_height is None:
        return None
    transform = np.eye(4)
    transform[2, 3] = check_sensor_height(sensor_height) - model_sensor_height
    return transform


def apply_transform(points: np.ndarray, transform: np.ndarray | None) -> np.ndarray:
    """points (N, 4+) float32 -> the same with x, y, z moved by transform (4, 4): x' = R x + t,
    in float64, back to float32; the other columns as they were. None: the points themselves.
    NaN / Inf rows stay non-finite (the voxelizer counts them)."""
    if transform is None:
        return points
    out = points.astype(np.float32, copy=True)
    with np.errstate(invalid="ignore", over="ignore"):
        xyz = points[:, :3].astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
        out[:, :3] = xyz
    return out


def boxes_to_sensor(boxes: np.ndarray, transform: np.ndarray | None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (M, 7) in the model's frame (x, y, z centre, l, w, h, yaw about z) -> their
    centres (M, 3) and orientations (M, 4) quaternions x, y, z, w in the sensor's frame, the
    frame transform (4, 4) (sensor -> model; None: the same frame) came from. A box stays
    upright in the model's frame; in a tilted sensor's frame it is tilted too, so the
    orientation is a full rotation, not a yaw."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    yaw = boxes[:, 6]
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.zeros((len(boxes), 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    centres = boxes[:, :3]
    if transform is not None:
        r_inv = np.asarray(transform, dtype=np.float64)[:3, :3].T
        centres = (centres - transform[:3, 3]) @ r_inv.T
        rot = r_inv[None] @ rot
    return centres, rotation_quaternions(rot)


def rotation_quaternions(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices (M, 3, 3) -> unit quaternions (M, 4) x, y, z, w with w >= 0. Each is
    taken from the largest of the four diagonal combinations, so none divides by a number
    near zero (a rotation near 180 degrees)."""
    rot = np.asarray(rot, dtype=np.float64).reshape(-1, 3, 3)
    q = np.zeros((len(rot), 4))
    for i, m in enumerate(rot):
        trace = m[0, 0] + m[1, 1] + m[2, 2]
        diag = [trace, m[0, 0], m[1, 1], m[2, 2]]
        k = int(np.argmax(diag))
        if k == 0:
            w = np.sqrt(1.0 + trace) / 2
            q[i] = [(m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w),
                    (m[1, 0] - m[0, 1]) / (4 * w), w]
        else:
            a, b, c = {1: (0, 1, 2), 2: (1, 2, 0), 3: (2, 0, 1)}[k]
            v = np.sqrt(1.0 + m[a, a] - m[b, b] - m[c, c]) / 2
            out = np.zeros(4)
            out[a] = v
            out[b] = (m[b, a] + m[a, b]) / (4 * v)
            out[c] = (m[c, a] + m[a, c]) / (4 * v)
            out[3] = (m[c, b] - m[b, c]) / (4 * v)
            q[i] = out
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, 3:] < 0, -q, q)


def _row(values: np.ndarray) -> str:
    return " ".join(f"{v:g}" for v in values)
