"""Writing a synthetic data set: the KITTI layout, worker independence, folders, `yolo3d synth`."""
import numpy as np
import pytest

from yolo3d import cli
from yolo3d.model import kitti
from yolo3d.model.synth.dataset import MARKER, generate_dataset
from yolo3d.model.synth.frame import generate_frame

SEED = 7


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_dataset_layout_and_worker_independence(tmp_path):
    one = generate_dataset(tmp_path / "a", frames=3, seed=SEED, workers=1, progress=False)
    two = generate_dataset(tmp_path / "b", frames=3, seed=SEED, workers=2, progress=False)
    fa, fb = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert fa.keys() == fb.keys()
    assert all(fa[k] == fb[k] for k in fa if k.name != MARKER)
    root = tmp_path / "a"
    assert kitti.frame_ids(root) == ["000000", "000001", "000002"]
    for fid in kitti.frame_ids(root):
        fp = kitti.FramePaths(root, fid)
        pts = kitti.read_velodyne(fp.velodyne)
        assert 100_000 <= len(pts) <= 135_000
        kitti.read_labels(fp.label)
        kitti.read_calib(fp.calib)
        assert fp.image_size() == kitti.DEFAULT_IMAGE_SIZE
    # Frame 1 on disk is generate_frame(seed, 1).
    fr = generate_frame(SEED, 1)
    assert np.array_equal(kitti.read_velodyne(kitti.FramePaths(root, "000001").velodyne), fr.points)
    train = kitti.read_image_set(root / "ImageSets" / "train.txt")
    val = kitti.read_image_set(root / "ImageSets" / "val.txt")
    assert len(val) == 2 and not set(train) & set(val)
    assert sorted(train + val) == kitti.read_image_set(root / "ImageSets" / "trainval.txt")
    assert one.frames == 3 and one.points_per_frame[1] >= 100_000 and two.workers == 2
    text = one.describe()
    assert "3 frames" in text and "frames/s" in text and "Car" in text


def test_dataset_arguments_and_folders(tmp_path):
    with pytest.raises(ValueError, match="frames"):
        generate_dataset(tmp_path / "x", frames=0, seed=0)
    with pytest.raises(ValueError, match="val_fraction"):
        generate_dataset(tmp_path / "x", frames=1, seed=0, val_fraction=1.5)
    with pytest.raises(ValueError, match="workers"):
        generate_dataset(tmp_path / "x", frames=1, seed=0, workers=0)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty"):
        generate_dataset(foreign, frames=1, seed=0, workers=1, progress=False)
    assert (foreign / "notes.txt").read_text() == "mine"
    # Rerunning into an earlier synth output replaces it, leaving no stale frames.
    out = tmp_path / "synth"
    generate_dataset(out, frames=2, seed=0, workers=1, progress=False, val_fraction=0.0)
    generate_dataset(out, frames=1, seed=0, workers=1, progress=False, val_fraction=1.0)
    assert kitti.frame_ids(out) == ["000000"]
    assert kitti.read_image_set(out / "ImageSets" / "val.txt") == ["000000"]
    assert (out / "ImageSets" / "train.txt").read_text() == ""


def test_cli_synth(tmp_path, capsys):
    assert cli.main(["synth", "--out", str(tmp_path / "d"), "--frames", "1", "--seed", "3",
                     "--workers", "1"]) == 0
    assert "frames/s" in capsys.readouterr().out
    assert kitti.frame_ids(tmp_path / "d") == ["000000"]
    assert cli.main(["synth", "--out", str(tmp_path / "d"), "--frames", "0"]) == 2


def test_dataset_with_street_furniture(tmp_path):
    """`yolo3d synth --furniture` writes generate_frame(seed, i, furniture=True), says so in its
    marker, and keeps every labelled object of the plain data set."""
    rc = cli.main(["synth", "--out", str(tmp_path / "f"), "--frames", "2", "--seed", str(SEED),
                   "--workers", "1", "--furniture"])
    assert rc == 0
    root = tmp_path / "f"
    assert "furniture" in (root / MARKER).read_text()
    fr = generate_frame(SEED, 1, furniture=True)
    assert np.array_equal(kitti.read_velodyne(kitti.FramePaths(root, "000001").velodyne), fr.points)
    plain = generate_frame(SEED, 1)
    assert np.array_equal(fr.boxes, plain.boxes) and not np.array_equal(fr.points, plain.points)
