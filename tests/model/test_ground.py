"""model/ground.py: the ground plane of real frames, and heights measured from it."""
from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from tests.conftest import REPO, SAMPLE_IDS
from yolo3d.model import kitti
from yolo3d.model.config import Config
from yolo3d.model.ground import (Plane, fit_ground, flat_ground, level_boxes, level_points,
                                 restore_boxes)
from yolo3d.model.train.augment import shift_z, tilt
from yolo3d.model.train.frames import load_frame

LEVEL = dataclasses.replace(Config(preset="fast"), level_ground=True)


def car_bottoms_off(plane: Plane, frame) -> np.ndarray:
    """|bottom of each labelled car - the plane under its centre| (M,) in metres."""
    cars = frame.boxes[frame.classes == 0]
    return np.abs(cars[:, 2] - cars[:, 5] / 2 - plane.height(cars[:, 0], cars[:, 1]))


def real_frames(root, count=12):
    ids = kitti.read_image_set(root / "ImageSets" / "trainval.txt")
    return [load_frame(root, i, LEVEL) for i in ids[:: len(ids) // count][:count]]


def test_the_plane_carries_the_labelled_cars_of_real_frames(kitti_real_root):
    """Over real frames the labelled cars stand on the fitted plane much more closely than on
    the flat road at -1.73 m (their bottoms lie a median 6 cm from it against 17 cm)."""
    fitted, flat = [], []
    for frame in real_frames(kitti_real_root):
        fitted.append(car_bottoms_off(fit_ground(frame.points, LEVEL), frame))
        flat.append(car_bottoms_off(flat_ground(LEVEL), frame))
    fitted, flat = np.concatenate(fitted), np.concatenate(flat)
    assert len(fitted) > 30
    assert np.median(fitted) < 0.12
    assert np.median(fitted) < 0.6 * np.median(flat)


# A road rising 0.5 m over 40 m; a sensor 10 cm lower on a road banked 1 %; both at once.
@pytest.mark.parametrize("pitch, roll, dz", [(0.0125, 0.0, 0.0), (0.0, -0.01, 0.1),
                                              (-0.01, 0.01, -0.15), (0.02, 0.0, 0.0)])
def test_a_tilted_or_raised_cloud_levels_back_to_its_own_road(kitti_root, pitch, roll, dz):
    """A real frame turned by about a degree and raised (another road, another mounting): after
    levelling, its cars stand where they stood after levelling the frame as recorded."""
    frame = load_frame(kitti_root, SAMPLE_IDS[1], LEVEL)
    cars = frame.boxes[frame.classes == 0]
    points, boxes = shift_z(*tilt(frame.points, cars, pitch, roll), dz)
    before = level_boxes(cars, fit_ground(frame.points, LEVEL), LEVEL)
    after = level_boxes(boxes, fit_ground(points, LEVEL), LEVEL)
    # Unlevelled, the car (58.8 m ahead, 16.6 m to the left) moved by 6 to 73 cm in z.
    assert np.abs(boxes[:, 2] - cars[:, 2]).min() > 0.06
    np.testing.assert_allclose(after[:, 2], before[:, 2], atol=0.03)


def test_level_and_restore_are_inverse_and_off_is_a_no_op(kitti_root):
    points = kitti.read_velodyne(kitti.FramePaths(kitti_root, SAMPLE_IDS[0]).velodyne)
    levelled, plane = level_points(points, LEVEL)
    assert levelled is not points and levelled.dtype == np.float32
    np.testing.assert_array_equal(levelled[:, [0, 1, 3]], points[:, [0, 1, 3]])
    np.testing.assert_allclose(levelled[:, 2],
                               points[:, 2] - plane.height(points[:, 0], points[:, 1]) - 1.73,
                               atol=1e-5)
    boxes = np.array([[10.0, 2.0, -0.9, 4.0, 1.7, 1.5, 0.3], [30.0, -5.0, -1.2, 3.5, 1.6, 1.4, 2.0]],
                     dtype=np.float32)
    np.testing.assert_allclose(restore_boxes(level_boxes(boxes, plane, LEVEL), plane, LEVEL),
                               boxes, atol=1e-6)
    off = Config(preset="fast")
    same, flat = level_points(points, off)
    assert same is points and flat == flat_ground(off)
    assert level_boxes(boxes, plane, off) is boxes and restore_boxes(boxes, plane, off) is boxes


@pytest.mark.parametrize("kind", ["empty", "few", "nan", "out of range"])
def test_too_little_ground_keeps_the_flat_road(kind):
    rng = np.random.default_rng(0)
    points = {"empty": np.zeros((0, 4)),
              "few": np.array([[5.0, 0.0, -1.5, 0.1], [6.0, 1.0, -1.6, 0.2]]),
              "nan": np.full((500, 4), np.nan),
              "out of range": np.c_[rng.uniform(-50, -10, (500, 2)), rng.uniform(-2, 0, (500, 2))],
              }[kind].astype(np.float32)
    assert fit_ground(points, LEVEL) == flat_ground(LEVEL)


def test_the_plane_is_the_same_for_any_order_of_the_points(kitti_root):
    points = kitti.read_velodyne(kitti.FramePaths(kitti_root, SAMPLE_IDS[1]).velodyne)
    # Ties for a cell's lowest point are common (millimetre coordinates): all of them count.
    order = np.random.default_rng(0).permutation(len(points))
    assert fit_ground(points[order], LEVEL) == fit_ground(points, LEVEL)
    np.testing.assert_array_equal(level_points(points[order], LEVEL)[0],
                                  level_points(points, LEVEL)[0][order])


def test_non_finite_points_do_not_move_the_plane(kitti_root):
    points = kitti.read_velodyne(kitti.FramePaths(kitti_root, SAMPLE_IDS[0]).velodyne)
    spoilt = points.copy()
    spoilt[::97, 2] = np.nan
    spoilt[1::97, 2] = -np.inf
    spoilt[2::97, 3] = np.nan  # a point the voxelizer drops for its reflectance: not ground either
    spoilt[3::97, 0] = np.inf
    clean = np.delete(points, np.r_[0:len(points):97, 1:len(points):97, 2:len(points):97,
                                    3:len(points):97], axis=0)
    assert fit_ground(spoilt, LEVEL) == fit_ground(clean, LEVEL)
    assert fit_ground(clean, LEVEL) != fit_ground(points, LEVEL)  # those rows did count there
    # x, y, z alone (no reflectance column) give the plane of the same rows with one.
    assert fit_ground(clean[:, :3], LEVEL) == fit_ground(clean, LEVEL)


def test_a_steep_plane_is_capped_at_the_max_slope():
    rng = np.random.default_rng(1)
    xy = rng.uniform([0, -30], [60, 30], (20000, 2))
    road = np.c_[xy, -1.73 + 0.3 * xy[:, 0], np.zeros(len(xy))].astype(np.float32)
    plane = fit_ground(road, dataclasses.replace(LEVEL, ground_inlier=100.0))
    assert plane.a == pytest.approx(LEVEL.ground_max_slope)


def shipped_bundle(folder, level_ground: bool):
    """A copy of the shipped bundle whose config levels the ground or does not (the weights
    are the same; the graphs' metadata and hashes follow the new config)."""
    import onnx

    from yolo3d.model.manifest import sha256

    shutil.copytree(REPO / "server" / "bundles" / "default", folder)
    manifest = json.loads((folder / "model.json").read_text())
    manifest["config"]["level_ground"] = level_ground
    for graph in manifest["graphs"]["fp32"].values():  # each graph carries the config too
        model = onnx.load(str(folder / graph["file"]))
        for prop in model.metadata_props:
            if prop.key == "yolo3d.config":
                prop.value = json.dumps(manifest["config"])
        onnx.save(model, str(folder / graph["file"]))
        graph["sha256"] = sha256(folder / graph["file"])
    (folder / "model.json").write_text(json.dumps(manifest))
    return folder


@pytest.mark.parametrize("dz", [0.1, 0.15, -0.1])
def test_the_served_pipeline_follows_a_raised_sensor(tmp_path, kitti_root, dz):
    """A bundle that levels the ground: the same cloud raised by dz (a sensor mounted that
    much lower) gives the same boxes raised by dz, as the network sees the same levelled
    points; without levelling the boxes do not follow."""
    from yolo3d.server.pipeline import Pipeline

    points = kitti.read_velodyne(kitti.FramePaths(kitti_root, SAMPLE_IDS[1]).velodyne)
    raised = points.copy()
    raised[:, 2] += dz
    levelling = Pipeline(shipped_bundle(tmp_path / "level", True), provider="cpu",
                         precision="fp32")
    plain = Pipeline(shipped_bundle(tmp_path / "plain", False), provider="cpu", precision="fp32")
    assert levelling.config.level_ground and not plain.config.level_ground
    # Not bit for bit: the plane moves by a millimetre or two where dz changes which ground
    # candidates fit it, and then every levelled z changes its last bits, and with them which
    # points a full voxel samples; the boxes move by a centimetre, and one near the picture's
    # threshold by up to 4.3 cm and 0.08 of score (the 912-step model's car at 0.31 in 000001,
    # dz -0.1). Without levelling they move by 5-10 cm in z or are not found at all.
    assert follows(levelling, points, raised, dz)
    assert not follows(plain, points, raised, dz)


def follows(pipeline, points: np.ndarray, raised: np.ndarray, dz: float) -> bool:
    """Each box found in `points` at score > 0.3 is found in `raised` (threshold 0.2) at the
    same place and score, dz higher, and with the same size and heading: the nearest box of
    its class (NMS is per class, so a pedestrian and a cyclist box can stand a few cm apart
    on one object). A pedestrian's footprint is near square, so its heading and its length
    and width are left out: the stride-4 model turns one by 1.2 rad and 7 cm when a
    millimetre's change of the plane resamples a voxel, with its place and score unmoved."""
    a = pipeline.detect(points, score_threshold=0.2).detections
    b = pipeline.detect(raised, score_threshold=0.2).detections
    pedestrian = pipeline.config.classes.index("Pedestrian")
    assert (a.scores > 0.3).sum() >= 2
    for box, score, cls in zip(a.boxes[a.scores > 0.3], a.scores[a.scores > 0.3],
                               a.classes[a.scores > 0.3]):
        same = np.flatnonzero(b.classes == cls)
        if not len(same):
            return False
        near = same[np.argmin(np.hypot(*(b.boxes[same, :2] - box[:2]).T))]
        moved = b.boxes[near] - box
        shape = [5] if cls == pedestrian else [3, 4, 5, 6]  # (l, w,) h (, yaw)
        if not (np.abs(moved[[0, 1, *shape]]).max() < 0.05 and abs(moved[2] - dz) < 0.05
                and abs(b.scores[near] - score) < 0.1):
            return False
    return True
