"""The synthetic world: determinism, the written KITTI layout, labels, occlusion, DontCare."""
import numpy as np
import pytest

from yolo3d import cli
from yolo3d.model import geometry, kitti, lidar_sim, synthetic

SEED = 7


@pytest.fixture(scope="module")
def frames():
    return [synthetic.generate_frame(SEED, i) for i in range(3)]


def test_frame_is_deterministic_and_frames_differ(frames):
    again = synthetic.generate_frame(SEED, 1)
    assert np.array_equal(again.points, frames[1].points)
    assert kitti.format_labels(again.labels) == kitti.format_labels(frames[1].labels)
    assert np.array_equal(again.calib.Tr_velo_to_cam, frames[1].calib.Tr_velo_to_cam)
    assert len(frames[0].points) != len(frames[1].points) or not np.array_equal(
        frames[0].points, frames[1].points)
    other_seed = synthetic.generate_frame(SEED + 1, 1)
    assert not np.array_equal(other_seed.points[:500], frames[1].points[:500])


def test_points_like_a_kitti_frame(frames):
    for f in frames:
        p = f.points
        assert p.dtype == np.float32 and p.ndim == 2 and p.shape[1] == 4
        assert 100_000 <= len(p) <= 135_000
        assert np.all((p[:, 3] >= 0) & (p[:, 3] <= 1))
        assert np.linalg.norm(p[:, :3], axis=1).max() <= lidar_sim.Sensor().max_range + 0.5
        # The ground lies near z = -1.73 and 64 rings are there, in the stored order.
        near = np.hypot(p[:, 0], p[:, 1]) < 15
        on_ground = np.abs(p[near, 2] - f.ground.height(p[near, 0], p[near, 1])) < 0.1
        assert on_ground.mean() > 0.25  # the rest: kerbs, walls, vehicles, trees
        assert f.ground.height(0.0, 0.0) == pytest.approx(-1.73, abs=0.2)
        assert len(np.unique(f.ring)) == 64
        # Stored ring by ring, azimuth increasing within a ring, as KITTI stores its scans.
        az = np.arctan2(p[:, 1], p[:, 0]) % (2 * np.pi)
        assert np.all(np.diff(f.ring) >= 0)
        same = np.diff(f.ring) == 0
        assert np.all(np.diff(az)[same] > -1e-4)
        assert np.mean(lidar_sim.infer_rings(p) == f.ring) > 0.5


def test_labels_consistent_with_geometry(frames):
    size = kitti.DEFAULT_IMAGE_SIZE
    n_labelled = 0
    for f in frames:
        lab = f.labels
        keep = lab.type != "DontCare"
        n_labelled += keep.sum()
        assert set(lab.type[keep]) <= {"Car", "Van", "Truck", "Pedestrian", "Cyclist", "Misc"}
        # Labelled first, DontCare after, as KITTI's files do.
        assert not np.any(np.diff(keep.astype(int)) > 0)
        boxes = f.label_boxes
        back = geometry.camera_to_lidar_boxes(lab.location[keep], lab.dimensions[keep],
                                              lab.rotation_y[keep], f.calib)
        assert np.allclose(back[:, :6], boxes[:, :6], atol=1e-6)
        assert np.allclose(geometry.wrap_angle(back[:, 6] - boxes[:, 6]), 0, atol=1e-6)
        # Each labelled box holds points.
        inside = geometry.points_in_boxes(f.points, boxes).sum(axis=0)
        assert np.all(inside >= synthetic.LABEL_MIN_POINTS)
        corners = geometry.camera_box_corners(lab.location[keep], lab.dimensions[keep],
                                              lab.rotation_y[keep])
        bbox, trunc, vis = geometry.project_boxes_to_image(corners, f.calib, size)
        assert vis.all()
        assert np.allclose(bbox, lab.bbox[keep]) and np.allclose(trunc, lab.truncated[keep])
        assert np.all(lab.bbox[keep, 3] - lab.bbox[keep, 1] >= synthetic.LABEL_MIN_HEIGHT_PX)
        assert np.allclose(lab.alpha[keep],
                           geometry.alpha_from_rotation_y(lab.rotation_y[keep], lab.location[keep]))
        assert set(lab.occluded[keep]) <= {0, 1, 2, 3}
        # Objects sit on the ground in front of the camera, within the labelling range.
        assert np.all(lab.location[keep, 2] > 0)
        assert np.all(np.hypot(boxes[:, 0], boxes[:, 1]) <= synthetic.LABEL_MAX_DISTANCE)
        bottom = boxes[:, 2] - boxes[:, 5] / 2
        assert np.allclose(bottom, f.ground.height(boxes[:, 0], boxes[:, 1]), atol=1e-6)
        assert np.all(np.abs(bottom + 1.73) < 2.0)
    assert n_labelled >= 30  # tens of objects over three frames


def test_class_mix_over_frames(frames):
    types = np.concatenate([f.labels.type for f in frames])
    counts = {t: int(np.sum(types == t)) for t in ("Car", "Pedestrian", "Cyclist")}
    assert counts["Car"] >= 15
    assert counts["Car"] > counts["Pedestrian"] and counts["Car"] > counts["Cyclist"]
    assert counts["Pedestrian"] + counts["Cyclist"] >= 3
    # Sizes near KITTI's means.
    for f in frames:
        cars = f.classes == "Car"
        assert np.all((f.boxes[cars, 3] > 2.9) & (f.boxes[cars, 3] < 5.3))
        assert np.all((f.boxes[cars, 5] > 1.2) & (f.boxes[cars, 5] < 2.0))


def test_object_parts_stay_inside_their_box(frames):
    f = frames[0]
    for j in range(len(f.boxes)):
        own = f.point_object == j
        if own.sum() >= 20:
            inside = geometry.points_in_boxes(f.points[own], f.boxes[j:j + 1])[:, 0]
            assert inside.mean() > 0.9, f"object {j} ({f.classes[j]})"


def _car_scene(blocker: bool):
    sb = lidar_sim.SceneBuilder(ground=lidar_sim.Ground(h0=1.73))
    pl = synthetic._Placer(sb, sb.ground)
    rng = np.random.default_rng(0)
    l, w, h = 4.0, 1.7, 1.5
    pl.object("Car", 15.0, 0.0, 0.3, (l, w, h), synthetic.car_parts(l, w, h, rng))
    if blocker:
        pl.object("Van", 8.0, 0.6, 0.0, (5.0, 1.9, 2.1), synthetic.van_parts(5.0, 1.9, 2.1, rng))
    scan = lidar_sim.cast(sb.build(), lidar_sim.Sensor(), np.random.default_rng(1))
    return scan.rays_visible[0] / scan.rays_total[0]


def test_occluded_object_gets_higher_occlusion_level():
    free, blocked = _car_scene(False), _car_scene(True)
    assert free > 0.95 and blocked < free
    lvl = synthetic.occlusion_level(np.array([free, blocked, np.nan]))
    assert lvl[0] == 0 and lvl[1] > lvl[0] and lvl[2] == 3


def test_dontcare_for_far_and_small_objects():
    calib = synthetic.make_calib(np.random.default_rng(0))
    boxes = np.array([
        [20.0, 1.0, -0.97, 4.0, 1.6, 1.5, 0.0],   # near car with points -> Car
        [75.0, 2.0, -0.97, 4.0, 1.6, 1.5, 0.0],   # far, < 15 px tall -> DontCare
        [25.0, -2.0, -0.97, 4.0, 1.6, 1.5, 0.0],  # no points -> no line at all
        [-20.0, 0.0, -0.97, 4.0, 1.6, 1.5, 0.0],  # behind the camera -> no line
        [30.0, 0.0, -0.9, 0.8, 0.6, 1.7, 0.0],    # pedestrian with 2 points -> DontCare
    ])
    classes = np.array(["Car", "Car", "Car", "Car", "Pedestrian"], dtype=object)
    pts = np.array([200, 8, 0, 300, 2])
    share = np.array([1.0, 1.0, np.nan, 1.0, 0.5])
    labels, obj = synthetic.make_labels(boxes, classes, pts, share, calib)
    assert list(labels.type) == ["Car", "DontCare", "DontCare"]
    assert list(obj) == [0, 4, 1]  # DontCare sorted by depth
    dc = labels[labels.type == "DontCare"]
    assert np.all(dc.truncated == -1) and np.all(dc.occluded == -1) and np.all(dc.alpha == -10)
    assert np.all(dc.dimensions == -1) and np.all(dc.location == -1000) and np.all(dc.rotation_y == -10)
    assert np.all(dc.bbox[:, 2] > dc.bbox[:, 0])
    # The written line parses back with the KITTI reader.
    back = kitti.parse_labels(kitti.format_labels(labels))
    assert list(back.type) == list(labels.type) and np.allclose(back.bbox, labels.bbox, atol=0.01)


def test_calib_is_kitti_like():
    c = synthetic.make_calib(np.random.default_rng(3))
    # LiDAR x forward is camera z forward; LiDAR y left is camera -x.
    assert np.allclose(c.Tr_velo_to_cam[:, :3] @ [1, 0, 0], [0, 0, 1], atol=0.02)
    assert np.allclose(c.Tr_velo_to_cam[:, :3] @ [0, 1, 0], [-1, 0, 0], atol=0.02)
    assert np.allclose(c.R0_rect @ c.R0_rect.T, np.eye(3), atol=1e-9)
    assert 700 < c.P2[0, 0] < 730 and c.P2[0, 3] > 0 and c.P3[0, 3] < 0
    assert c.Tr_imu_to_velo.shape == (3, 4)


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_dataset_layout_and_worker_independence(tmp_path):
    one = synthetic.generate_dataset(tmp_path / "a", frames=3, seed=SEED, workers=1, progress=False)
    two = synthetic.generate_dataset(tmp_path / "b", frames=3, seed=SEED, workers=2, progress=False)
    fa, fb = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert fa.keys() == fb.keys()
    assert all(fa[k] == fb[k] for k in fa if k.name != synthetic.MARKER)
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
    fr = synthetic.generate_frame(SEED, 1)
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
        synthetic.generate_dataset(tmp_path / "x", frames=0, seed=0)
    with pytest.raises(ValueError, match="val_fraction"):
        synthetic.generate_dataset(tmp_path / "x", frames=1, seed=0, val_fraction=1.5)
    with pytest.raises(ValueError, match="workers"):
        synthetic.generate_dataset(tmp_path / "x", frames=1, seed=0, workers=0)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty"):
        synthetic.generate_dataset(foreign, frames=1, seed=0, workers=1, progress=False)
    assert (foreign / "notes.txt").read_text() == "mine"
    # Rerunning into an earlier synth output replaces it, leaving no stale frames.
    out = tmp_path / "synth"
    synthetic.generate_dataset(out, frames=2, seed=0, workers=1, progress=False, val_fraction=0.0)
    synthetic.generate_dataset(out, frames=1, seed=0, workers=1, progress=False, val_fraction=1.0)
    assert kitti.frame_ids(out) == ["000000"]
    assert kitti.read_image_set(out / "ImageSets" / "val.txt") == ["000000"]
    assert (out / "ImageSets" / "train.txt").read_text() == ""


def test_cli_synth(tmp_path, capsys):
    assert cli.main(["synth", "--out", str(tmp_path / "d"), "--frames", "1", "--seed", "3",
                     "--workers", "1"]) == 0
    assert "frames/s" in capsys.readouterr().out
    assert kitti.frame_ids(tmp_path / "d") == ["000000"]
    assert cli.main(["synth", "--out", str(tmp_path / "d"), "--frames", "0"]) == 2


def test_roads_rise_and_dip_ahead_within_the_z_range():
    rises, near = [], []
    for i in range(200):
        rng = np.random.default_rng(i)
        ground = synthetic._sample_ground(synthetic._sample_road("residential", rng), rng)
        rises.append(ground._hill(np.float64(synthetic.HILL_RISE_AT), np.float64(0.0))[0])
        near.append(ground._hill(np.float64(-20.0), np.float64(0.0))[0])
    rises = np.array(rises)
    assert np.all(np.abs(rises) <= synthetic.HILL_RISE_MAX + 1e-9)
    assert (rises > 0.3).sum() > 20 and (rises < -0.3).sum() > 20  # both ways, often enough
    assert 0.15 < np.mean(rises == 0) < 0.45  # and some roads stay a plane
    assert np.all(np.array(near) == 0)  # behind the sensor the road is as it was
