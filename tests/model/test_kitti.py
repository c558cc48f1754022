"""KITTI file I/O on the real sample frames and on files made to be wrong."""
from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import SAMPLE_IDS
from yolo3d.model import kitti


def test_read_velodyne_real_frames(kitti_root):
    for fid in SAMPLE_IDS:
        pts = kitti.read_velodyne(kitti.FramePaths(kitti_root, fid).velodyne)
        assert pts.dtype == np.float32 and pts.shape[1] == 4
        assert 110_000 < len(pts) < 130_000
        assert np.isfinite(pts).all()
        assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 1  # reflectance 0..1


def test_velodyne_round_trip_and_truncated_file(tmp_path, kitti_root):
    pts = kitti.read_velodyne(kitti.FramePaths(kitti_root, "000001").velodyne)
    out = tmp_path / "a.bin"
    kitti.write_velodyne(out, pts)
    assert np.array_equal(kitti.read_velodyne(out), pts)
    bad = tmp_path / "bad.bin"
    bad.write_bytes(out.read_bytes()[:-6])
    with pytest.raises(kitti.KittiFormatError, match=r"bad\.bin.*not a whole number of 16-byte"):
        kitti.read_velodyne(bad)
    with pytest.raises(ValueError):
        kitti.write_velodyne(out, pts[:, :3])


def test_read_labels_all_fields(kitti_root):
    lab = kitti.read_labels(kitti.FramePaths(kitti_root, "000001").label)
    assert list(lab.type) == ["Truck", "Car", "Cyclist"] + ["DontCare"] * 4
    car = lab[1]
    assert car.truncated[0] == 0.0 and car.occluded[0] == 0
    assert car.alpha[0] == pytest.approx(1.85)
    assert np.allclose(car.bbox[0], [387.63, 181.54, 423.81, 203.12])
    assert np.allclose(car.dimensions[0], [1.67, 1.87, 3.69])  # h w l
    assert np.allclose(car.location[0], [-16.53, 2.39, 58.49])
    assert car.rotation_y[0] == pytest.approx(1.57)
    assert lab[2].occluded[0] == 3
    dc = lab[lab.type == "DontCare"]
    assert (dc.occluded == -1).all() and (dc.location == -1000).all() and (dc.rotation_y == -10).all()
    assert not lab.has_score and np.isnan(lab.score).all()


def test_labels_round_trip_with_score(tmp_path, kitti_root):
    lab = kitti.read_labels(kitti.FramePaths(kitti_root, "000001").label)
    out = tmp_path / "gt.txt"
    kitti.write_labels(out, lab)
    back = kitti.read_labels(out)
    for name in ("truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y"):
        assert np.allclose(getattr(back, name), getattr(lab, name)), name
    # A result file: the 16th column is the score and is kept.
    lab.score = np.linspace(0.9, 0.3, len(lab))
    kitti.write_labels(out, lab)
    assert all(len(line.split()) == 16 for line in out.read_text().splitlines())
    assert np.allclose(kitti.read_labels(out).score, lab.score, atol=1e-4)


def test_empty_and_malformed_label_files(tmp_path):
    empty = tmp_path / "e.txt"
    empty.write_text("")
    assert len(kitti.read_labels(empty)) == 0
    bad = tmp_path / "b.txt"
    bad.write_text("Car 0 0 0 1 2 3\n")
    with pytest.raises(kitti.KittiFormatError, match=r"b\.txt:1: 7 fields"):
        kitti.read_labels(bad)
    bad.write_text("Car 0.00 0 -1.67 657.39 190.13 700.07 223.39 1.41 1.58 4.36 3.18 2.27 x -1.58\n")
    with pytest.raises(kitti.KittiFormatError, match=r"b\.txt:1"):
        kitti.read_labels(bad)


def test_calib_read_write_round_trip(tmp_path, kitti_root):
    cal = kitti.read_calib(kitti.FramePaths(kitti_root, "000001").calib)
    assert cal.P2.shape == (3, 4) and cal.R0_rect.shape == (3, 3)
    assert cal.Tr_velo_to_cam.shape == (3, 4) and cal.Tr_imu_to_velo.shape == (3, 4)
    assert cal.P2[0, 0] == pytest.approx(721.5377)
    out = tmp_path / "c.txt"
    kitti.write_calib(out, cal)
    back = kitti.read_calib(out)
    for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        assert np.allclose(getattr(back, key), getattr(cal, key), rtol=1e-12, atol=0), key
    # The calibs of different drives really differ (frame 000000 comes from another drive).
    other = kitti.read_calib(kitti.FramePaths(kitti_root, "000000").calib)
    assert not np.allclose(other.P2, cal.P2)


def test_calib_errors(tmp_path, kitti_root):
    text = kitti.FramePaths(kitti_root, "000001").calib.read_text()
    p = tmp_path / "c.txt"
    p.write_text("\n".join(l for l in text.splitlines() if not l.startswith("R0_rect")))
    with pytest.raises(kitti.KittiFormatError, match="missing R0_rect"):
        kitti.read_calib(p)
    p.write_text(text.replace("P2: 7.215377000000e+02 ", "P2: "))
    with pytest.raises(kitti.KittiFormatError, match="P2 has 11 values"):
        kitti.read_calib(p)


def test_lidar_rect_transforms_invert(kitti_root):
    cal = kitti.read_calib(kitti.FramePaths(kitti_root, "000002").calib)
    pts = kitti.read_velodyne(kitti.FramePaths(kitti_root, "000002").velodyne)[:1000, :3]
    rect = cal.lidar_to_rect(pts)
    assert np.allclose(cal.rect_to_lidar(rect), pts, atol=1e-9)
    # LiDAR forward (x) is camera depth (z); LiDAR left (y) is camera -x; up (z) is camera -y.
    ahead = cal.lidar_to_rect(np.array([[10.0, 0, 0], [10.0, 1.0, 0], [10.0, 0, 1.0]]))
    assert ahead[0, 2] == pytest.approx(10, abs=0.5)
    assert ahead[1, 0] < ahead[0, 0] and ahead[2, 1] < ahead[0, 1]


def test_image_sets_and_png_size(tmp_path, kitti_root):
    p = tmp_path / "val.txt"
    kitti.write_image_set(p, ["000002", "000000"])
    assert kitti.read_image_set(p) == ["000002", "000000"]
    p.write_text("000001\nfoo\n")
    with pytest.raises(kitti.KittiFormatError, match="not frame ids"):
        kitti.read_image_set(p)
    assert kitti.FramePaths(kitti_root, "000000").image_size() == (1224, 370)
    assert kitti.FramePaths(kitti_root, "000001").image_size() == (1242, 375)
    assert kitti.frame_ids(kitti_root) == list(SAMPLE_IDS)
    with pytest.raises(kitti.KittiFormatError, match="not a PNG"):
        kitti.png_size(kitti.FramePaths(kitti_root, "000000").label)


def test_the_real_set_reads_and_its_labelled_boxes_hold_their_points(kitti_real_root):
    """All 92 real frames (velodyne, labels, calib) read, and every labelled object within 40 m,
    brought into the LiDAR frame through its own frame's calibration, holds LiDAR points: a
    wrong transform or box convention puts boxes beside the objects. (The few empty boxes of
    the set are all beyond 45 m and partly occluded.)"""
    from yolo3d.model import geometry

    ids = kitti.read_image_set(kitti_real_root / "ImageSets" / "trainval.txt")
    assert len(ids) == 92 and kitti.frame_ids(kitti_real_root) == sorted(ids)
    types, near_counts, fit, turned = [], [], 0, 0
    for fid in ids:
        paths = kitti.FramePaths(kitti_real_root, fid)
        pts = kitti.read_velodyne(paths.velodyne)
        assert pts.dtype == np.float32 and len(pts) > 50_000 and np.isfinite(pts).all()
        labels = kitti.read_labels(paths.label)
        labels = labels[labels.type != "DontCare"]
        calib = kitti.read_calib(paths.calib)
        boxes = geometry.camera_to_lidar_boxes(labels.location, labels.dimensions,
                                               labels.rotation_y, calib)
        inside = geometry.points_in_boxes(pts, boxes).sum(axis=0)
        near = np.hypot(boxes[:, 0], boxes[:, 1]) < 40.0
        near_counts += inside[near].tolist()
        types += labels.type.tolist()
        # Unoccluded cars within 25 m: the box as labelled holds more of the car than the same
        # box turned a quarter about its centre (a car is longer than it is wide).
        cars = (labels.type == "Car") & (labels.occluded == 0) & (np.hypot(*boxes[:, :2].T) < 25)
        if cars.any():
            quarter = boxes[cars].copy()
            quarter[:, 6] += np.pi / 2
            fit += int(inside[cars].sum())
            turned += int(geometry.points_in_boxes(pts, quarter).sum())
    assert types.count("Car") == 435
    assert len(near_counts) > 400 and min(near_counts) >= 1
    assert fit > 2 * turned  # 146 479 against 45 782 points
