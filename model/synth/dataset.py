"""A synthetic data set in the KITTI layout, written by `generate_dataset` (tqdm; frames in
worker processes, each frame the same for any number of them): the frame files under training/,
the seeded train/val split under ImageSets/, the MARKER that lets a later run overwrite the
folder, and `SynthSummary`, what was written.
"""
from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from yolo3d.model import kitti
from yolo3d.model.synth.frame import generate_frame

MARKER = ".yolo3d_synth"  # written into a data set's root; lets a rerun overwrite it


@dataclass(frozen=True)
class SynthSummary:
    """What `generate_dataset` wrote."""

    out: Path
    frames: int
    workers: int
    seconds: float
    points_per_frame: tuple[float, int, int]  # mean, min, max
    objects: dict[str, int]  # label lines per class, DontCare included
    train: int
    val: int

    @property
    def frames_per_second(self) -> float:
        """Frames generated and written per second of wall time."""
        return self.frames / self.seconds if self.seconds > 0 else float("inf")

    def describe(self) -> str:
        """The summary `yolo3d synth` prints, four lines."""
        mean, lo, hi = self.points_per_frame
        objs = ", ".join(f"{k} {v}" for k, v in sorted(self.objects.items(), key=lambda kv: -kv[1]))
        return (f"wrote {self.frames} frames to {self.out} (train {self.train}, val {self.val})\n"
                f"points per frame: mean {mean:.0f}, min {lo}, max {hi}\n"
                f"objects: {objs or 'none'}\n"
                f"{self.seconds:.1f} s with {self.workers} worker(s), "
                f"{self.frames_per_second:.2f} frames/s")


def _write_one(job: tuple[Path, int, int, bool]) -> tuple[int, dict[str, int]]:
    """Generate and write one frame -> (points, label lines per class). Runs in a worker."""
    out, seed, index, furniture = job
    fr = generate_frame(seed, index, furniture=furniture)
    paths = kitti.FramePaths(out, f"{index:06d}")
    kitti.write_velodyne(paths.velodyne, fr.points)
    kitti.write_labels(paths.label, fr.labels)
    kitti.write_calib(paths.calib, fr.calib)
    types, counts = np.unique(fr.labels.type.astype(str), return_counts=True)
    return len(fr.points), {str(t): int(c) for t, c in zip(types, counts)}


def split_ids(frames: int, seed: int, val_fraction: float) -> tuple[list[str], list[str]]:
    """(train ids, val ids), sorted; a seeded random split of round(val_fraction * frames) to val."""
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(1,)))
    n_val = int(round(val_fraction * frames))
    val = set(rng.permutation(frames)[:n_val].tolist())
    ids = [f"{i:06d}" for i in range(frames)]
    return [ids[i] for i in range(frames) if i not in val], [ids[i] for i in range(frames) if i in val]


_FRAME_FILE = re.compile(r"^\d{6}\.(bin|txt)$")


def _prepare(out: Path) -> None:
    """Make the layout; refuse a non-empty folder unless an earlier synth run wrote it, whose
    frame files are then removed so no stale frames survive."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        if not (out / MARKER).exists():
            raise ValueError(f"{out} is not empty and was not written by `yolo3d synth` "
                             f"(no {MARKER} file); choose an empty or new folder")
        for sub in ("velodyne", "label_2", "calib"):
            folder = out / "training" / sub
            if folder.is_dir():
                for p in folder.iterdir():
                    if _FRAME_FILE.match(p.name):
                        p.unlink()
    for sub in ("velodyne", "label_2", "calib"):
        (out / "training" / sub).mkdir(parents=True, exist_ok=True)
    (out / "ImageSets").mkdir(parents=True, exist_ok=True)


def generate_dataset(out: Path, frames: int, seed: int, workers: int | None = None,
                     val_fraction: float = 0.5, progress: bool = True,
                     furniture: bool = False) -> SynthSummary:
    """Write `frames` synthetic frames in the KITTI layout under `out`:
    training/{velodyne,label_2,calib}/NNNNNN.{bin,txt,txt}, ImageSets/{train,val,trainval}.txt.
    furniture: streets with unlabelled street furniture too (`generate_frame`).

    workers: processes (default os.cpu_count()); frame i is identical for any worker count."""
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"frames must be an integer >= 1, got {frames!r}")
    if not 0.0 <= float(val_fraction) <= 1.0:
        raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction!r}")
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    out = Path(out)
    _prepare(out)
    (out / MARKER).write_text(f"yolo3d synth seed={seed} frames={frames}"
                              f"{' furniture' if furniture else ''}\n")
    workers = int(min(workers, frames))
    jobs = [(out, int(seed), i, bool(furniture)) for i in range(int(frames))]
    from tqdm import tqdm

    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(jobs), desc="synth", unit="frame", disable=not progress)
    if workers == 1:
        for job in jobs:
            results.append(_write_one(job))
            bar.update()
    else:
        with get_context("spawn" if os.name == "nt" else "fork").Pool(workers) as pool:
            for r in pool.imap(_write_one, jobs, chunksize=1):
                results.append(r)
                bar.update()
    bar.close()
    seconds = time.perf_counter() - t0
    train, val = split_ids(int(frames), seed, float(val_fraction))
    kitti.write_image_set(out / "ImageSets" / "train.txt", train)
    kitti.write_image_set(out / "ImageSets" / "val.txt", val)
    kitti.write_image_set(out / "ImageSets" / "trainval.txt", sorted(train + val))
    npts = np.array([r[0] for r in results])
    objects: dict[str, int] = {}
    for _, counts in results:
        for k, v in counts.items():
            objects[k] = objects.get(k, 0) + v
    return SynthSummary(out=out, frames=int(frames), workers=workers, seconds=seconds,
                        points_per_frame=(float(npts.mean()), int(npts.min()), int(npts.max())),
                        objects=objects, train=len(train), val=len(val))
