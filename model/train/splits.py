"""Train / validation splits by drive (grouped k-fold), NumPy and stdlib only.

Frames of one KITTI drive are scans of the same street a fraction of a second apart: a frame in
validation whose neighbour was trained on measures memory, not detection. So frames are split by
their drive (drives.txt: frame id, raw date, raw drive, raw frame), never one by one, and
`drive_weights` lets a metric or a sampler count each drive once rather than each frame.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from yolo3d.model import kitti

DRIVES_FIELDS = ("frame", "raw_date", "raw_drive", "raw_frame")
TABLE_CLASSES = ("Car", "Pedestrian", "Cyclist")

Fold = tuple[list[str], list[str]]


def read_drives(path: str | Path) -> dict[str, str]:
    """drives.txt (`frame raw_date raw_drive raw_frame` a line, '#' comments) -> {frame id:
    raw drive name}. A malformed or repeated line is a ValueError naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no drives file (a line per frame: "
                                f"{' '.join(DRIVES_FIELDS)})")
    drives: dict[str, str] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        row = line.split()
        if len(row) != len(DRIVES_FIELDS) or not row[0].isdigit():
            raise ValueError(f"{path}:{n}: expected '{' '.join(DRIVES_FIELDS)}', got {line.strip()!r}")
        if row[0] in drives:
            raise ValueError(f"{path}:{n}: frame {row[0]} listed twice")
        drives[row[0]] = row[2]  # the drive's name carries its date: unique across days
    return drives


def _frames_by_drive(frame_ids: list[str], groups: dict[str, str]) -> dict[str, list[str]]:
    """frame ids (each once), {frame id: drive} -> {drive: its frame ids, sorted}; a frame without
    a drive is a ValueError listing them."""
    repeated = sorted(f for f, n in Counter(frame_ids).items() if n > 1)
    if repeated:
        raise ValueError(f"frame ids listed more than once: {', '.join(repeated[:10])}")
    missing = sorted(f for f in frame_ids if f not in groups)
    if missing:
        more = f" (and {len(missing) - 10} more)" if len(missing) > 10 else ""
        raise ValueError(f"{len(missing)} frames have no drive: {', '.join(missing[:10])}{more}")
    by_drive: dict[str, list[str]] = {}
    for f in sorted(frame_ids):
        by_drive.setdefault(groups[f], []).append(f)
    return by_drive


def grouped_folds(frame_ids: list[str], groups: dict[str, str], k: int, seed: int) -> list[Fold]:
    """frame ids, {frame id: drive}, k folds, seed -> k (train ids, val ids), each list sorted.

    Every drive is in the val of exactly one fold. Greedy balance by frame count: drives in a
    seeded random order, then stably sorted by size (largest first, so the seed only orders
    drives of equal size), each put into the fold with the fewest val frames so far (the first
    of equals). So a fold's val, less its smallest drive, never holds more than the smallest
    fold's val. The same seed gives the same folds."""
    by_drive = _frames_by_drive(frame_ids, groups)
    if not 2 <= k <= len(by_drive):
        raise ValueError(f"{k} folds: k must be 2 to the number of drives ({len(by_drive)})")
    names = sorted(by_drive)  # independent of the dict's order before the seed shuffles
    order = [names[i] for i in np.random.default_rng(seed).permutation(len(names))]
    order.sort(key=lambda d: -len(by_drive[d]))
    val: list[list[str]] = [[] for _ in range(k)]
    for drive in order:
        min(val, key=len).extend(by_drive[drive])
    every = sorted(frame_ids)
    return [([f for f in every if f not in held], sorted(held)) for held in map(set, val)]


def drive_weights(frame_ids: list[str], groups: dict[str, str]) -> np.ndarray:
    """frame ids (N), {frame id: drive} -> (N,) float64: 1 / (frames of its drive among these),
    scaled to sum to N, so that every drive weighs the same in total."""
    by_drive = _frames_by_drive(frame_ids, groups)
    size = np.array([len(by_drive[groups[f]]) for f in frame_ids], dtype=np.float64)
    return len(frame_ids) / (len(by_drive) * size)


def write_folds(out: str | Path, folds: list[Fold]) -> list[Path]:
    """(train ids, val ids) per fold -> OUT/fold{i}/train.txt and val.txt (KITTI ImageSets
    files: what `yolo3d train` takes as a split path); returns them, train then val a fold."""
    paths = []
    for i, (train, val) in enumerate(folds):
        folder = Path(out) / f"fold{i}"
        folder.mkdir(parents=True, exist_ok=True)
        for name, ids in (("train", train), ("val", val)):
            kitti.write_image_set(folder / f"{name}.txt", ids)
            paths.append(folder / f"{name}.txt")
    return paths


def root_frame_ids(root: str | Path) -> list[str]:
    """A KITTI-layout root -> its frame ids: ImageSets/trainval.txt where it has one, else every
    frame with a velodyne scan."""
    listed = Path(root) / "ImageSets" / "trainval.txt"
    return kitti.read_image_set(listed) if listed.is_file() else kitti.frame_ids(root)


def format_folds(root: str | Path, folds: list[Fold], groups: dict[str, str]) -> str:
    """KITTI-layout root (label_2 of every frame), folds, {frame id: drive} -> a text table a
    fold: train and val frames, val drives, val objects of Car, Pedestrian and Cyclist."""
    objects = {f: Counter(kitti.read_labels(kitti.FramePaths(root, f).label).type)
               for f in sorted({f for train, val in folds for f in train + val})}
    head = ("fold", "train", "val", "val drives", *TABLE_CLASSES)
    rows = []
    for i, (train, val) in enumerate(folds):
        counts = sum((objects[f] for f in val), Counter())
        rows.append((str(i), str(len(train)), str(len(val)), str(len({groups[f] for f in val})),
                     *(str(counts[c]) for c in TABLE_CLASSES)))
    widths = [max(len(h), *(len(r[j]) for r in rows)) for j, h in enumerate(head)]
    return "\n".join("  ".join(cell.rjust(w) for cell, w in zip(line, widths))
                     for line in (head, *rows))
