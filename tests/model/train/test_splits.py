"""Grouped k-fold on the real KITTI frames: split by drive, balanced, seeded, torch-free."""
from __future__ import annotations

import re
from collections import Counter

import numpy as np
import pytest

from yolo3d.cli import main
from yolo3d.model import kitti
from yolo3d.model.train.splits import (drive_weights, grouped_folds, read_drives,
                                       root_frame_ids, write_folds)


@pytest.fixture(scope="module")
def real(kitti_real_root):
    """The real set -> (its frame ids, {frame id: drive})."""
    return root_frame_ids(kitti_real_root), read_drives(kitti_real_root / "drives.txt")


@pytest.mark.parametrize("k", (2, 5, 10))
def test_folds_split_by_drive_and_balance(real, k):
    ids, groups = real
    folds = grouped_folds(ids, groups, k, seed=0)
    assert len(folds) == k
    val_count = Counter(f for _, val in folds for f in val)
    assert sorted(val_count) == sorted(ids) and set(val_count.values()) == {1}
    for train, val in folds:
        assert train == sorted(train) and val == sorted(val)
        assert sorted(train + val) == sorted(ids)
        assert not {groups[f] for f in train} & {groups[f] for f in val}
    # The greedy's own bound: the drive that last joined a fold (its smallest) joined it when
    # that fold had the fewest frames, and the fewest only grow.
    drive_size = Counter(groups[f] for f in ids)
    smallest_val = min(len(val) for _, val in folds)
    for _, val in folds:
        assert len(val) - min(drive_size[groups[f]] for f in val) <= smallest_val
    assert max(len(v) for _, v in folds) - smallest_val <= max(drive_size.values())


def test_folds_are_seeded(real):
    ids, groups = real
    assert grouped_folds(ids, groups, 5, seed=0) == grouped_folds(ids, groups, 5, seed=0)
    assert grouped_folds(ids, groups, 5, seed=0) != grouped_folds(ids, groups, 5, seed=1)
    # The order the frames come in is not a second seed.
    assert grouped_folds(ids[::-1], groups, 5, seed=3) == grouped_folds(ids, groups, 5, seed=3)


def test_user_mistakes_are_value_errors(real, tmp_path):
    ids, groups = real
    n_drives = len(set(groups.values()))
    with pytest.raises(ValueError, match=r"2 frames have no drive: 999998, 999999"):
        grouped_folds(ids + ["999999", "999998"], groups, 5, seed=0)
    with pytest.raises(ValueError, match=rf"must be 2 to the number of drives \({n_drives}\)"):
        grouped_folds(ids, groups, n_drives + 1, seed=0)
    with pytest.raises(ValueError, match=r"must be 2"):
        grouped_folds(ids, groups, 1, seed=0)
    bad = tmp_path / "drives.txt"
    bad.write_text("# frame raw_date raw_drive raw_frame\n000000 2011_09_26 d1 0000000001\n"
                   "000001 2011_09_26\n")
    with pytest.raises(ValueError, match=rf"{re.escape(str(bad))}:3: expected 'frame raw_date raw_drive"):
        read_drives(bad)
    bad.write_text("000000 2011_09_26 d1 0000000001\n000000 2011_09_26 d2 0000000002\n")
    with pytest.raises(ValueError, match=rf"{re.escape(str(bad))}:2: frame 000000 listed twice"):
        read_drives(bad)


def test_drive_weights_count_each_drive_once(real):
    ids, groups = real
    w = drive_weights(ids, groups)
    assert w.shape == (len(ids),) and w.dtype == np.float64
    assert w.sum() == pytest.approx(len(ids))
    per_drive = Counter()
    for f, wi in zip(ids, w):
        per_drive[groups[f]] += wi
    assert np.allclose(list(per_drive.values()), len(ids) / len(per_drive))
    # The 25 scans of one street weigh together what a drive of a single frame weighs.
    assert max(Counter(groups.values()).values()) == 25


def test_write_folds_gives_image_sets(real, tmp_path):
    ids, groups = real
    folds = grouped_folds(ids, groups, 3, seed=0)
    paths = write_folds(tmp_path / "folds", folds)
    assert paths[:2] == [tmp_path / "folds" / "fold0" / "train.txt",
                         tmp_path / "folds" / "fold0" / "val.txt"]
    assert [kitti.read_image_set(p) for p in paths] == [part for fold in folds for part in fold]


def test_cli_split_writes_readable_folds(kitti_real_root, real, tmp_path, capsys):
    from yolo3d.model.results import split_frame_ids

    ids, groups = real
    assert main(["split", "--data", str(kitti_real_root), "--folds", "4", "--seed", "2",
                 "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["fold", "train", "val", "val", "drives", "Car", "Pedestrian",
                              "Cyclist"]
    folds = grouped_folds(ids, groups, 4, seed=2)
    cars = {f: int(np.sum(kitti.read_labels(kitti.FramePaths(kitti_real_root, f).label).type
                          == "Car")) for f in ids}
    for i, (train, val) in enumerate(folds):
        # Read back the way `yolo3d train` reads a split given as a path.
        assert split_frame_ids(kitti_real_root, tmp_path / f"fold{i}" / "train.txt") == train
        assert split_frame_ids(kitti_real_root, tmp_path / f"fold{i}" / "val.txt") == val
        row = out[1 + i].split()
        assert row[:4] == [str(i), str(len(train)), str(len(val)),
                           str(len({groups[f] for f in val}))]
        assert int(row[4]) == sum(cars[f] for f in val)


def test_cli_missing_drives_file_is_one_line(kitti_real_root, tmp_path, capsys):
    missing = tmp_path / "nope.txt"
    assert main(["split", "--data", str(kitti_real_root), "--drives", str(missing),
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("yolo3d split: error:") and str(missing) in err
    assert err.count("\n") == 1 and not (tmp_path / "out").exists()
