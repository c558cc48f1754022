"""Ground-truth sampling on real KITTI frames: the database holds exactly each object's points,
pasting keeps every box clear of the others, on this scene's ground, with nothing of the scene
inside or behind a pasted object, and changes nothing while it is off."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from tests.conftest import SAMPLE_IDS
from yolo3d.model import geometry, kitti
from yolo3d.model.coding import make_anchors
from yolo3d.model.config import Config, get_config
from yolo3d.model.iou import lidar_to_bev, rect_intersection_area
from yolo3d.model.train import gt_database as gd
from yolo3d.model.train.augment import augment
from yolo3d.model.train.dataset import KittiDataset
from yolo3d.model.train.frames import load_frame
from yolo3d.model.train.targets import assign_targets
from yolo3d.model.voxelize import voxelize

CONFIG = get_config("fast")
PASTING = CONFIG.replace(train=dataclasses.replace(CONFIG.train, gt_paste=(10, 8, 8)))
# Frames the database is built from: every real frame with a pedestrian or a cyclist among the
# first 30, and two frames whose objects the difficulty test checks by hand.
DB_FRAMES = ("000000", "000001", "000005", "000007", "000010", "000011", "000015", "000021",
             "000023", "000025", "000028", "000152")
# Scenes to paste into: not in the database, from crowded and from open streets.
SCENES = ("000002", "000003", "000004", "000008", "000016", "000027")


@pytest.fixture(scope="module")
def database(kitti_real_root):
    return gd.build_database(kitti_real_root, list(DB_FRAMES), CONFIG, progress=False)


@pytest.fixture(scope="module")
def scenes(kitti_real_root):
    return [load_frame(kitti_real_root, fid, CONFIG) for fid in SCENES]


def _row(db, root, fid, location):
    """The database row of the object of frame `fid` whose label has this bottom centre."""
    calib = kitti.read_calib(kitti.FramePaths(root, fid).calib)
    xy = calib.rect_to_lidar(np.array([location], dtype=np.float64))[0, :2]
    rows = np.flatnonzero(db.frame_ids == fid)
    near = rows[np.hypot(*(db.boxes[rows, :2] - xy).T) < 1e-6]
    assert len(near) == 1, (fid, location)
    return near[0]


# ---- the database ----------------------------------------------------------------------


def test_database_holds_exactly_each_objects_points(database, kitti_real_root):
    assert set(database.frame_ids) <= set(DB_FRAMES)  # only the frames given enter
    for fid in DB_FRAMES:
        frame = load_frame(kitti_real_root, fid, CONFIG)
        rows = np.flatnonzero(database.frame_ids == fid)
        assert len(rows) == len(frame.boxes)  # every learnt object, nothing else
        inside = geometry.points_in_boxes(frame.points, frame.boxes)
        for m, row in enumerate(rows):
            assert np.array_equal(database.boxes[row], frame.boxes[m])
            assert database.cls[row] == frame.classes[m]
            assert database.num_points[row] == inside[:, m].sum() > 0
            assert np.array_equal(database.object_points(row), frame.points[inside[:, m]])
    assert database.points.dtype == np.float32
    assert set(database.cls) == {0, 1, 2}


def test_difficulty_by_hand(database, kitti_real_root, kitti_root):
    # (frame, label location) -> difficulty, worked out from the label lines against the
    # evaluation's rules (height > 40 / 25 / 25 px, occlusion <= 0 / 1 / 2, truncation <= 0.15
    # / 0.3 / 0.5).
    cases = {
        ("000000", (1.84, 1.47, 8.41)): 0,    # Pedestrian, 165 px, visible, whole: easy
        ("000005", (-8.50, 2.07, 23.02)): 0,  # Pedestrian, 60 px: easy
        ("000010", (7.88, 1.75, 28.53)): 1,   # Car, 42 px but partly occluded: moderate
        ("000010", (6.87, 1.62, 22.05)): 2,   # Car, largely occluded: hard
        ("000152", (2.41, 1.74, 6.35)): 1,    # Car, truncated 0.26: moderate
        ("000001", (-16.53, 2.39, 58.49)): -1,  # Car, 21.6 px: too small for any
        ("000001", (4.59, 1.32, 45.84)): -1,  # Cyclist, occlusion 3 (unknown): none
    }
    for (fid, loc), want in cases.items():
        assert database.difficulty[_row(database, kitti_real_root, fid, loc)] == want, (fid, loc)
    samples = gd.build_database(kitti_root, list(SAMPLE_IDS), CONFIG, progress=False)
    assert samples.difficulty[_row(samples, kitti_root, "000000", (1.84, 1.47, 8.41))] == 0


def test_difficulty_thresholds_are_strict_where_the_devkit_is():
    labels = kitti.Labels(type=np.array(["Car"] * 4, dtype=object),
                          truncated=np.array([0.15, 0.0, 0.0, 0.51]),
                          occluded=np.array([0, 0, 1, 0]),
                          bbox=np.array([[0, 0, 10, 40.0], [0, 0, 10, 40.01], [0, 0, 10, 25.0],
                                         [0, 0, 10, 100.0]]))
    assert gd.kitti_difficulty(labels).tolist() == [1, 0, -1, -1]


def test_save_load_round_trip(database, tmp_path):
    path = tmp_path / "db.npz"
    database.save(path)
    back = gd.load_database(path)
    assert back.classes == database.classes == CONFIG.classes
    for name in ("points", "offsets", "boxes", "cls", "difficulty", "frame_ids"):
        a, b = getattr(database, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    with np.load(path, allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
    np.savez(tmp_path / "old.npz", format=np.int64(gd.DATABASE_FORMAT + 1))
    with pytest.raises(ValueError, match="rebuild"):
        gd.load_database(tmp_path / "old.npz")


def test_describe_counts_each_class(database):
    lines = database.describe(5).splitlines()
    assert len(lines) == 1 + len(CONFIG.classes)
    for line, (k, name) in zip(lines[1:], enumerate(CONFIG.classes)):
        assert line.split()[:2] == [name, str(int(np.sum(database.cls == k)))]


def test_ground_estimate_finds_the_labelled_bottom(database, kitti_real_root):
    """The defaults' measurement: each object's ground, estimated in its own frame without its
    own points, against the bottom of its label."""
    errors = []
    for fid in DB_FRAMES:
        frame = load_frame(kitti_real_root, fid, CONFIG)
        boxes = np.concatenate([frame.boxes, frame.ignore])
        labelled = geometry.points_in_boxes(frame.points, boxes).any(axis=1)
        for box in frame.boxes:
            ground = gd.ground_height(frame.points, box, CONFIG, exclude=labelled)
            if not np.isnan(ground):
                errors.append(ground - (box[2] - box[5] / 2))
    assert len(errors) > 0.8 * len(database)
    assert np.median(np.abs(errors)) < 0.1


# ---- pasting ---------------------------------------------------------------------------


def test_hidden_by_a_solid_box():
    box = np.array([[10.0, 0.0, -1.0, 4.0, 2.0, 2.0, 0.3], [-10.0, 0.0, -1.0, 4.0, 2.0, 2.0, 0.0]])
    pts = np.array([[20, 0, -2], [5, 0, -1], [20, 0, 5], [11, 0, -1], [20, 8, -1], [-20, 0, -2],
                    [30, 0.2, -3.0], [12.5, 0.1, -1.0]], dtype=np.float32)
    want = [[True, False], [False, False], [False, False], [False, False], [False, False],
            [False, True], [True, False], [True, False]]
    assert gd.hidden_by(pts, box).tolist() == want
    assert gd.hidden_by(pts, np.zeros((0, 7))).shape == (len(pts), 0)


def _check_paste(scene, p, db, config):
    boxes = np.concatenate([scene.boxes, scene.ignore])
    n_old, pasted = len(scene.boxes), p.boxes[len(scene.boxes):]
    assert len(pasted) == len(p.sources) == len(p.ground)
    assert np.array_equal(p.boxes[:n_old], scene.boxes)
    assert np.array_equal(p.classes[:n_old], scene.classes)
    assert np.array_equal(p.classes[n_old:], db.cls[p.sources])
    assert p.points.dtype == np.float32 and p.points.shape[1] == 4
    # No pasted footprint meets any other box.
    bev = lidar_to_bev(np.concatenate([p.boxes, scene.ignore]))
    area = rect_intersection_area(lidar_to_bev(pasted), bev)
    area[np.arange(len(pasted)), n_old + np.arange(len(pasted))] = 0  # itself
    assert not (area > 0).any()
    # On this scene's ground, as estimated without the scene's objects; else at its own height.
    labelled = geometry.points_in_boxes(scene.points, boxes).any(axis=1)
    for box, row, ground in zip(pasted, p.sources, p.ground):
        want = gd.ground_height(scene.points, box, config, exclude=labelled)
        bottom = box[2] - box[5] / 2
        if np.isnan(want):
            assert np.isnan(ground) and np.isclose(box[2], db.boxes[row, 2])
        else:
            assert abs(bottom - want) < 1e-6 and ground == want
            assert abs(box[2] - db.boxes[row, 2]) <= config.train.gt_max_ground_shift
        assert np.array_equal(box[[0, 1, 3, 4, 5, 6]], db.boxes[row, [0, 1, 3, 4, 5, 6]])
    # Inside a pasted box: only its own points, shifted with it, at least gt_min_points.
    inside = geometry.points_in_boxes(p.points, pasted)
    for m, row in enumerate(p.sources):
        own = db.object_points(row).astype(np.float64)
        got = p.points[inside[:, m]].astype(np.float64)
        assert len(got) >= config.train.gt_min_points
        dz = pasted[m, 2] - db.boxes[row, 2]
        shifted: dict[tuple, list] = {}  # x, y, r are untouched (some points share them)
        for q in own:
            shifted.setdefault((q[0], q[1], q[3]), []).append(q[2] + dz)
        for q in got:
            assert np.abs(np.array(shifted[(q[0], q[1], q[3])]) - q[2]).min() < 1e-5
    # The scene's objects keep exactly their points: nothing hid or took one of them.
    before = geometry.points_in_boxes(scene.points, boxes).sum(axis=0)
    assert np.array_equal(geometry.points_in_boxes(p.points, boxes).sum(axis=0), before)
    if config.train.gt_occlusion:
        # Nothing remains that a pasted object hides from the sensor, and no pasted point is
        # hidden behind any object.
        assert not gd.hidden_by(p.points, pasted).any()
        assert not gd.hidden_by(p.points[inside.any(axis=1)], boxes).any()


@pytest.mark.parametrize("occlusion", [True, False])
def test_paste_over_many_seeds(database, scenes, occlusion):
    config = PASTING.replace(train=dataclasses.replace(PASTING.train, gt_occlusion=occlusion))
    pasted = np.zeros(len(CONFIG.classes), dtype=int)
    for scene in scenes:
        for seed in range(6):
            p = gd.paste_objects(scene.points, scene.boxes, scene.classes, scene.ignore,
                                 database, np.random.default_rng(seed), config)
            _check_paste(scene, p, database, config)
            pasted += np.bincount(database.cls[p.sources], minlength=len(pasted))
    assert (pasted > 0).all()  # every class gets pasted somewhere


def test_paste_is_deterministic_and_off_means_untouched(database, scenes):
    s = scenes[0]
    a = gd.paste(s.points, s.boxes, s.classes, s.ignore, database, np.random.default_rng(7),
                 PASTING)
    b = gd.paste(s.points, s.boxes, s.classes, s.ignore, database, np.random.default_rng(7),
                 PASTING)
    c = gd.paste(s.points, s.boxes, s.classes, s.ignore, database, np.random.default_rng(8),
                 PASTING)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[1], c[1])
    for counts in ((), (0, 0, 0)):
        config = CONFIG.replace(train=dataclasses.replace(CONFIG.train, gt_paste=counts))
        rng = np.random.default_rng(7)
        state = rng.bit_generator.state
        out = gd.paste(s.points, s.boxes, s.classes, s.ignore, database, rng, config)
        assert rng.bit_generator.state == state  # nothing drawn
        assert all(np.array_equal(x, y) for x, y in zip(out, (s.points, s.boxes, s.classes)))
    with pytest.raises(ValueError, match="classes"):
        other = PASTING.replace(classes=("Car",), train=dataclasses.replace(PASTING.train,
                                                                           gt_paste=(3,)))
        gd.paste(s.points, s.boxes, s.classes, s.ignore, database, rng, other)


def _items_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        a[k] == b[k] if isinstance(a[k], str) else np.array_equal(a[k], b[k]) for k in a)


def test_dataset_items_unchanged_while_pasting_is_off(database, kitti_root):
    ids = list(SAMPLE_IDS)
    plain = KittiDataset(kitti_root, ids, CONFIG, train=True)
    off = KittiDataset(kitti_root, ids, CONFIG, train=True, database=database)
    on = KittiDataset(kitti_root, ids, PASTING, train=True, database=database)
    for ds in (plain, off, on):
        ds.set_epoch(3)
    # What an item was before ground-truth sampling existed, step by step.
    frame = load_frame(kitti_root, ids[1], CONFIG)
    pts, bx = augment(frame.points, np.concatenate([frame.boxes, frame.ignore]),
                      np.random.default_rng([CONFIG.seed, 3, 1]), CONFIG.train)
    vox = voxelize(pts, CONFIG)
    t = assign_targets(bx[: len(frame.boxes)], frame.classes, make_anchors(CONFIG), CONFIG)
    item = off[1]
    for key, value in (("voxels", vox.point_features), ("coords", vox.coords), ("obj", t.obj),
                       ("box", t.box), ("gt_boxes", bx[: len(frame.boxes)]),
                       ("gt_classes", frame.classes), ("ignore_boxes", bx[len(frame.boxes):])):
        assert np.array_equal(item[key], value), key
    grew = 0
    for i in range(len(ids)):
        want = plain[i]
        assert _items_equal(off[i], want)
        assert _items_equal(plain[i], want)  # and the same on a second read
        got = on[i]
        assert _items_equal(got, on[i])  # pasting is deterministic per (seed, epoch, index)
        assert len(got["gt_classes"]) == len(got["gt_boxes"]) >= len(want["gt_boxes"])
        grew += len(got["gt_boxes"]) - len(want["gt_boxes"])
    assert grew > 0
    val = KittiDataset(kitti_root, ids, PASTING, train=False, database=database)
    assert _items_equal(val[0], KittiDataset(kitti_root, ids, PASTING, train=False)[0])


# ---- config and command line -------------------------------------------------------------


def test_config_fields(tmp_path):
    old = CONFIG.to_dict()
    for name in ("gt_paste", "gt_min_points", "gt_ground_margin", "gt_ground_percentile",
                 "gt_ground_min_points", "gt_max_ground_shift", "gt_occlusion"):
        del old["train"][name]  # a checkpoint's config from before these fields
    assert Config.from_dict(old) == CONFIG and not any(CONFIG.train.gt_paste)
    back = Config.from_dict(json.loads(json.dumps(PASTING.to_dict())))
    assert back == PASTING and back.train.gt_paste == (10, 8, 8)
    for bad in ((1, 2), (1, -1, 0)):
        with pytest.raises(ValueError, match="gt_paste"):
            CONFIG.replace(train=dataclasses.replace(CONFIG.train, gt_paste=bad))
    with pytest.raises(ValueError, match="gt_ground_percentile"):
        CONFIG.replace(train=dataclasses.replace(CONFIG.train, gt_ground_percentile=101.0))


def test_command_writes_the_database(kitti_root, tmp_path, capsys):
    from yolo3d.cli import main

    split = tmp_path / "train.txt"
    kitti.write_image_set(split, SAMPLE_IDS[:2])
    out = tmp_path / "db.npz"
    assert main(["gt-database", "--data", str(kitti_root), "--split", str(split),
                 "--out", str(out)]) == 0
    db = gd.load_database(out)
    assert set(db.frame_ids) <= set(SAMPLE_IDS[:2]) and len(db)
    text = capsys.readouterr().out
    assert "Pedestrian" in text and f"{len(db)} objects from 2 frames" in text
