"""KITTI object-benchmark files: velodyne scans, labels, calibration, image sets (NumPy only).

Layout (docs/design.md §6): `ROOT/training/{velodyne,label_2,calib,image_2}/NNNNNN.*` and
`ROOT/ImageSets/{train,val}.txt`. Labels live in the rectified camera frame: dimensions
h w l, the bottom centre of the box x y z, rotation_y about the camera's y axis.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

POINT_DIMS = 4  # x, y, z, reflectance
POINT_BYTES = POINT_DIMS * 4


class KittiFormatError(ValueError):
    """A KITTI file that cannot be parsed; the message names the file and what is wrong."""


# ---- velodyne ----------------------------------------------------------------------------

def read_velodyne(path: str | Path) -> np.ndarray:
    """A velodyne scan -> points (N, 4) float32: x, y, z (m, LiDAR frame), reflectance (0..1)."""
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) % POINT_BYTES:
        raise KittiFormatError(
            f"{path}: {len(raw)} bytes is not a whole number of {POINT_BYTES}-byte points "
            f"(float32 x, y, z, reflectance); the file is truncated or not a KITTI velodyne scan"
        )
    return np.frombuffer(raw, dtype="<f4").reshape(-1, POINT_DIMS).copy()


def write_velodyne(path: str | Path, points: np.ndarray) -> None:
    """points (N, 4) -> a little-endian float32 `.bin` file."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != POINT_DIMS:
        raise ValueError(f"points must be (N, {POINT_DIMS}), got {points.shape}")
    Path(path).write_bytes(points.astype("<f4", copy=False).tobytes())


# ---- calibration -------------------------------------------------------------------------

@dataclass(frozen=True)
class Calib:
    """One frame's calibration. P0..P3 (3, 4) project the rectified camera frame to images 0..3;
    R0_rect (3, 3) rectifies camera 0; Tr_velo_to_cam (3, 4) takes LiDAR to camera 0."""

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    Tr_imu_to_velo: np.ndarray | None = None

    @property
    def velo_to_rect(self) -> np.ndarray:
        """(4, 4) homogeneous LiDAR -> rectified camera transform."""
        t = np.eye(4)
        t[:3, :4] = self.Tr_velo_to_cam
        r = np.eye(4)
        r[:3, :3] = self.R0_rect
        return r @ t

    def lidar_to_rect(self, pts: np.ndarray) -> np.ndarray:
        """pts (N, 3) LiDAR frame -> (N, 3) rectified camera frame."""
        m = self.velo_to_rect
        return np.asarray(pts, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]

    def rect_to_lidar(self, pts: np.ndarray) -> np.ndarray:
        """pts (N, 3) rectified camera frame -> (N, 3) LiDAR frame."""
        m = np.linalg.inv(self.velo_to_rect)
        return np.asarray(pts, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]

    def rect_to_image(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pts (N, 3) rectified camera frame -> pixels (N, 2) in image 2 and depth (N,)."""
        pts = np.asarray(pts, dtype=np.float64)
        uvw = pts @ self.P2[:, :3].T + self.P2[:, 3]
        depth = uvw[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / depth[:, None]
        return uv, depth


_CALIB_KEYS = ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo")
_CALIB_SHAPES = {"R0_rect": (3, 3)}


def read_calib(path: str | Path) -> Calib:
    return parse_calib(Path(path).read_text(), str(path))


def parse_calib(text: str, source: str = "<calib>") -> Calib:
    """The text of a KITTI calib file -> Calib; KittiFormatError naming `source` if malformed."""
    path = source
    values: dict[str, np.ndarray] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise KittiFormatError(f"{path}:{n}: expected 'KEY: values', got {line[:60]!r}")
        key = key.strip()
        if key not in _CALIB_KEYS:
            continue
        shape = _CALIB_SHAPES.get(key, (3, 4))
        try:
            arr = np.array(rest.split(), dtype=np.float64)
        except ValueError as e:
            raise KittiFormatError(f"{path}:{n}: {key} holds a non-number ({e})") from None
        if arr.size != shape[0] * shape[1]:
            raise KittiFormatError(f"{path}:{n}: {key} has {arr.size} values, expected "
                                   f"{shape[0] * shape[1]}")
        values[key] = arr.reshape(shape)
    missing = [k for k in _CALIB_KEYS[:-1] if k not in values]
    if missing:
        raise KittiFormatError(f"{path}: missing {', '.join(missing)}")
    return Calib(**values)


def write_calib(path: str | Path, calib: Calib) -> None:
    lines = []
    for key in _CALIB_KEYS:
        m = getattr(calib, key)
        if m is None:
            continue
        lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in np.asarray(m).ravel()))
    Path(path).write_text("\n".join(lines) + "\n")


# ---- labels ------------------------------------------------------------------------------

@dataclass
class Labels:
    """The objects of one label (or result) file, one array entry per line.

    type (N,) str; truncated (N,) float; occluded (N,) int (0 visible .. 3 unknown, -1 DontCare);
    alpha (N,) observation angle; bbox (N, 4) left, top, right, bottom px in image 2;
    dimensions (N, 3) h, w, l m; location (N, 3) bottom centre, rectified camera frame;
    rotation_y (N,); score (N,) for result files, NaN where the file has no score column.
    """

    type: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    truncated: np.ndarray = field(default_factory=lambda: np.zeros(0))
    occluded: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    alpha: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bbox: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    dimensions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    location: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rotation_y: np.ndarray = field(default_factory=lambda: np.zeros(0))
    score: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __len__(self) -> int:
        return len(self.type)

    def __getitem__(self, index) -> "Labels":
        """Select objects by a boolean mask, an index array or a slice."""
        if isinstance(index, (int, np.integer)):
            index = [index]
        return Labels(**{name: getattr(self, name)[index] for name in _LABEL_FIELDS})

    @property
    def has_score(self) -> bool:
        return len(self) > 0 and not np.all(np.isnan(self.score))

    @staticmethod
    def concatenate(parts: Iterable["Labels"]) -> "Labels":
        parts = list(parts)
        if not parts:
            return Labels()
        return Labels(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in _LABEL_FIELDS})


_LABEL_FIELDS = ("type", "truncated", "occluded", "alpha", "bbox", "dimensions", "location",
                 "rotation_y", "score")


def parse_labels(text: str, source: str = "<labels>") -> Labels:
    """The text of a label_2 / result file -> Labels. 15 fields per line, 16 with a score."""
    rows = [line.split() for line in text.splitlines() if line.strip()]
    n = len(rows)
    types = np.empty(n, dtype=object)
    nums = np.full((n, 15), np.nan)
    for i, row in enumerate(rows):
        if len(row) not in (15, 16):
            raise KittiFormatError(f"{source}:{i + 1}: {len(row)} fields, expected 15 "
                                   f"(label) or 16 (result with score)")
        types[i] = row[0]
        try:
            nums[i, : len(row) - 1] = [float(v) for v in row[1:]]
        except ValueError as e:
            raise KittiFormatError(f"{source}:{i + 1}: {e}") from None
    return Labels(
        type=types,
        truncated=nums[:, 0],
        occluded=nums[:, 1].astype(np.int64),
        alpha=nums[:, 2],
        bbox=nums[:, 3:7],
        dimensions=nums[:, 7:10],
        location=nums[:, 10:13],
        rotation_y=nums[:, 13],
        score=nums[:, 14],
    )


def read_labels(path: str | Path) -> Labels:
    path = Path(path)
    return parse_labels(path.read_text(), str(path))


def format_labels(labels: Labels) -> str:
    """Labels -> label-file text, with the score column when any score is set."""
    with_score = labels.has_score
    lines = []
    for i in range(len(labels)):
        if labels.type[i] == "DontCare":
            # KITTI's own form for a region: only the 2D box carries information.
            box = " ".join(f"{v:.2f}" for v in labels.bbox[i])
            lines.append(f"DontCare -1 -1 -10 {box} -1 -1 -1 -1000 -1000 -1000 -10"
                         + (f" {labels.score[i]:.4f}" if with_score else ""))
            continue
        occ = int(labels.occluded[i])
        fields = [
            str(labels.type[i]),
            f"{labels.truncated[i]:.2f}",
            str(occ),
            f"{labels.alpha[i]:.2f}",
            *(f"{v:.2f}" for v in labels.bbox[i]),
            *(f"{v:.2f}" for v in labels.dimensions[i]),
            *(f"{v:.2f}" for v in labels.location[i]),
            f"{labels.rotation_y[i]:.2f}",
        ]
        if with_score:
            fields.append(f"{labels.score[i]:.4f}")
        lines.append(" ".join(fields))
    return "".join(line + "\n" for line in lines)


def write_labels(path: str | Path, labels: Labels) -> None:
    Path(path).write_text(format_labels(labels))


# ---- image sets, images, frames ----------------------------------------------------------

def read_image_set(path: str | Path) -> list[str]:
    """ImageSets/*.txt -> frame ids ('000123'), in file order."""
    path = Path(path)
    ids = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    bad = [i for i in ids if not i.isdigit()]
    if bad:
        raise KittiFormatError(f"{path}: not frame ids: {bad[:3]}")
    return ids


def write_image_set(path: str | Path, ids: Iterable[str]) -> None:
    Path(path).write_text("".join(f"{i}\n" for i in ids))


def png_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of a PNG, read from its header (no image library needed)."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise KittiFormatError(f"{path}: not a PNG file")
    return struct.unpack(">II", head[16:24])


# KITTI's images are about 1242 x 375; frames without image_2 (e.g. synthetic) assume this.
DEFAULT_IMAGE_SIZE = (1242, 375)


@dataclass
class FramePaths:
    """The files of one frame of a KITTI-layout root (they need not exist)."""

    root: Path
    frame_id: str
    split: str = "training"

    def __post_init__(self) -> None:
        self.root = Path(self.root)

    def _file(self, folder: str, ext: str) -> Path:
        """ROOT/SPLIT/folder/FRAME.ext: where KITTI keeps each kind of file of a frame."""
        return self.root / self.split / folder / f"{self.frame_id}.{ext}"

    @property
    def velodyne(self) -> Path:
        return self._file("velodyne", "bin")

    @property
    def label(self) -> Path:
        return self._file("label_2", "txt")

    @property
    def calib(self) -> Path:
        return self._file("calib", "txt")

    @property
    def image(self) -> Path:
        return self._file("image_2", "png")

    def image_size(self) -> tuple[int, int]:
        """(width, height) of image 2, or KITTI's usual size when the frame has no image."""
        return png_size(self.image) if self.image.exists() else DEFAULT_IMAGE_SIZE


def frame_ids(root: str | Path, split: str = "training") -> list[str]:
    """All frame ids that have a velodyne scan under ROOT/SPLIT, sorted."""
    return sorted(p.stem for p in (Path(root) / split / "velodyne").glob("*.bin"))
