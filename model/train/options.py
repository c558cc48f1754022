"""What a training run does beyond its config: where its data is, what it validates on,
where it writes, how long it runs (`RunOptions`, what `yolo3d train`'s flags become)."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from yolo3d.model.results import split_frame_ids


@dataclass
class RunOptions:
    """What a run does beyond the config: where, on what, how long.

    data: one KITTI-layout root, or several trained on together; train_split names the frames
    of each (one ImageSets name or list file for all, or one per root), mix the share of every
    epoch each root gets (default: in proportion to its frames, i.e. plain concatenation).
    val_data: the roots validated on after each due epoch, each with its val_split (default:
    the first data root's "val"); the first one's AP decides best.pt, the others are logged as
    "NAME/3d_R40_moderate" and so on. init: start from this checkpoint's weights with a new
    optimiser and schedule (ignored when --resume finds the run's own last.pt). gt_database:
    objects to paste into the training frames of every root (train.gt_paste says how many)."""

    data: Path | Sequence[Path]
    out: Path
    val_data: Path | Sequence[Path] | None = None
    resume: bool = False
    device: str | None = None  # default: cuda when available, else cpu
    max_train_frames: int | None = None
    max_val_frames: int | None = None
    steps_per_epoch: int | None = None  # cap, for smoke tests
    stop_after: int | None = None  # epochs to run in this invocation; --resume continues
    progress: bool = True
    extra: dict = field(default_factory=dict)
    mix: Sequence[float] | None = None
    train_split: str | Path | Sequence[str | Path] = "train"
    val_split: str | Path | Sequence[str | Path] = "val"
    init: Path | None = None
    gt_database: Path | None = None

    @property
    def data_roots(self) -> list[Path]:
        return _paths(self.data)

    @property
    def data_description(self) -> str:
        """What the checkpoint (and so the bundle's manifest) records as the training data."""
        return ", ".join(str(r) for r in self.data_roots)


@dataclass(frozen=True)
class ValSet:
    """One validation source: its frames, and the prefix of its columns in metrics.csv ("" for
    the first, whose columns keep their plain names)."""

    label: str
    root: Path
    frame_ids: list[str]


def _paths(value: Path | Sequence[Path] | None) -> list[Path]:
    if value is None:
        return []
    if isinstance(value, (str, Path)):
        return [Path(value)]
    return [Path(v) for v in value]


def per_root(value, n: int, what: str) -> list:
    """One value for all n roots, or one per root."""
    values = [value] if isinstance(value, (str, Path)) else list(value)
    if len(values) == 1:
        return values * n
    if len(values) != n:
        raise ValueError(f"{len(values)} {what} values for {n} data roots: give one for all, "
                         "or one per root")
    return values


def validation_sets(opts: RunOptions) -> list[ValSet]:
    """The val sources of a run, labelled by their folder's name (made unique)."""
    roots = _paths(opts.val_data) or opts.data_roots[:1]
    sets, seen = [], set()
    for i, (root, split) in enumerate(zip(roots, per_root(opts.val_split, len(roots),
                                                           "--val-split"))):
        label = "" if i == 0 else root.name or f"val{i}"
        while label in seen:
            label += f"#{i}"
        seen.add(label)
        sets.append(ValSet(label, root, split_frame_ids(root, split)[: opts.max_val_frames]))
    return sets
