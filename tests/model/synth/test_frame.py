"""One synthetic frame: determinism, points like a KITTI scan, labels, occlusion, DontCare, calib."""
import numpy as np
import pytest

from yolo3d.model import geometry, kitti
from yolo3d.model.synth.frame import (LABEL_MAX_DISTANCE, LABEL_MIN_HEIGHT_PX, LABEL_MIN_POINTS,
                                      generate_frame, make_calib, make_labels, occlusion_level)
from yolo3d.model.synth.parts import Placer, car_parts, van_parts
from yolo3d.model.synth.scene import Ground, SceneBuilder
from yolo3d.model.synth.sensor import Sensor, cast, infer_rings

SEED = 7


@pytest.fixture(scope="module")
def frames():
    return [generate_frame(SEED, i) for i in range(3)]


def test_frame_is_deterministic_and_frames_differ(frames):
    again = generate_frame(SEED, 1)
    assert np.array_equal(again.points, frames[1].points)
    assert kitti.format_labels(again.labels) == kitti.format_labels(frames[1].labels)
    assert np.array_equal(again.calib.Tr_velo_to_cam, frames[1].calib.Tr_velo_to_cam)
    assert len(frames[0].points) != len(frames[1].points) or not np.array_equal(
        frames[0].points, frames[1].points)
    other_seed = generate_frame(SEED + 1, 1)
    assert not np.array_equal(other_seed.points[:500], frames[1].points[:500])


def test_points_like_a_kitti_frame(frames):
    for f in frames:
        p = f.points
        assert p.dtype == np.float32 and p.ndim == 2 and p.shape[1] == 4
        assert 100_000 <= len(p) <= 135_000
        assert np.all((p[:, 3] >= 0) & (p[:, 3] <= 1))
        assert np.linalg.norm(p[:, :3], axis=1).max() <= Sensor().max_range + 0.5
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
        assert np.mean(infer_rings(p) == f.ring) > 0.5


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
        assert np.all(inside >= LABEL_MIN_POINTS)
        corners = geometry.camera_box_corners(lab.location[keep], lab.dimensions[keep],
                                              lab.rotation_y[keep])
        bbox, trunc, vis = geometry.project_boxes_to_image(corners, f.calib, size)
        assert vis.all()
        assert np.allclose(bbox, lab.bbox[keep]) and np.allclose(trunc, lab.truncated[keep])
        assert np.all(lab.bbox[keep, 3] - lab.bbox[keep, 1] >= LABEL_MIN_HEIGHT_PX)
        assert np.allclose(lab.alpha[keep],
                           geometry.alpha_from_rotation_y(lab.rotation_y[keep], lab.location[keep]))
        assert set(lab.occluded[keep]) <= {0, 1, 2, 3}
        # Objects sit on the ground in front of the camera, within the labelling range.
        assert np.all(lab.location[keep, 2] > 0)
        assert np.all(np.hypot(boxes[:, 0], boxes[:, 1]) <= LABEL_MAX_DISTANCE)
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
    sb = SceneBuilder(ground=Ground(h0=1.73))
    pl = Placer(sb, sb.ground)
    rng = np.random.default_rng(0)
    l, w, h = 4.0, 1.7, 1.5
    pl.object("Car", 15.0, 0.0, 0.3, (l, w, h), car_parts(l, w, h, rng))
    if blocker:
        pl.object("Van", 8.0, 0.6, 0.0, (5.0, 1.9, 2.1), van_parts(5.0, 1.9, 2.1, rng))
    scan = cast(sb.build(), Sensor(), np.random.default_rng(1))
    return scan.rays_visible[0] / scan.rays_total[0]


def test_occluded_object_gets_higher_occlusion_level():
    free, blocked = _car_scene(False), _car_scene(True)
    assert free > 0.95 and blocked < free
    lvl = occlusion_level(np.array([free, blocked, np.nan]))
    assert lvl[0] == 0 and lvl[1] > lvl[0] and lvl[2] == 3


def test_dontcare_for_far_and_small_objects():
    calib = make_calib(np.random.default_rng(0))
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
    labels, obj = make_labels(boxes, classes, pts, share, calib)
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
    c = make_calib(np.random.default_rng(3))
    # LiDAR x forward is camera z forward; LiDAR y left is camera -x.
    assert np.allclose(c.Tr_velo_to_cam[:, :3] @ [1, 0, 0], [0, 0, 1], atol=0.02)
    assert np.allclose(c.Tr_velo_to_cam[:, :3] @ [0, 1, 0], [-1, 0, 0], atol=0.02)
    assert np.allclose(c.R0_rect @ c.R0_rect.T, np.eye(3), atol=1e-9)
    assert 700 < c.P2[0, 0] < 730 and c.P2[0, 3] > 0 and c.P3[0, 3] < 0
    assert c.Tr_imu_to_velo.shape == (3, 4)
