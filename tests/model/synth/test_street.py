"""The street: roads rise and dip ahead of the sensor, within the z range."""
import numpy as np

from yolo3d.model.synth import street
from yolo3d.model.synth.scene import FURNITURE


def test_roads_rise_and_dip_ahead_within_the_z_range():
    rises, near = [], []
    for i in range(200):
        rng = np.random.default_rng(i)
        ground = street._sample_ground(street._sample_road("residential", rng), rng)
        rises.append(ground._hill(np.float64(street.HILL_RISE_AT), np.float64(0.0))[0])
        near.append(ground._hill(np.float64(-20.0), np.float64(0.0))[0])
    rises = np.array(rises)
    assert np.all(np.abs(rises) <= street.HILL_RISE_MAX + 1e-9)
    assert (rises > 0.3).sum() > 20 and (rises < -0.3).sum() > 20  # both ways, often enough
    assert 0.15 < np.mean(rises == 0) < 0.45  # and some roads stay a plane
    assert np.all(np.array(near) == 0)  # behind the sensor the road is as it was


# ---- street furniture --------------------------------------------------------------------

def test_no_furniture_point_lies_in_a_labelled_box():
    from yolo3d.model import geometry
    from yolo3d.model.synth.frame import generate_frame

    counts = []
    for i in range(6):
        plain, furnished = generate_frame(5, i), generate_frame(5, i, furniture=True)
        assert not np.any(plain.point_object == FURNITURE)
        mine = furnished.point_object == FURNITURE
        counts.append(int(mine.sum()))
        # Range noise and all, a piece 0.3 m clear of every box leaves no point inside one
        # (which would teach the model that part of an object is clutter).
        inside = geometry.points_in_boxes(furnished.points[mine], furnished.boxes)
        assert not inside.any()
    assert sum(c > 100 for c in counts) >= 4  # most frames have some


def _scenes(i: int):
    """Frame i's street without and with furniture: (scene, boxes, classes, kind) each."""
    from yolo3d.model.synth.frame import frame_rng, furniture_rng

    return (street.build_scene(frame_rng(3, i)),
            street.build_scene(frame_rng(3, i), furniture=furniture_rng(3, i)))


def _footprints(scene, first_box: int, first_cyl: int) -> np.ndarray:
    """BEV rectangles (K, 5) x, y, l, w, yaw of the scene's boxes from first_box on and its
    cylinders from first_cyl on."""
    c, h, r = scene.box_centre[first_box:], scene.box_half[first_box:], scene.box_rot[first_box:]
    boxes = np.c_[c[:, 0], c[:, 1], 2 * h[:, 0], 2 * h[:, 1], np.arctan2(r[:, 1, 0], r[:, 0, 0])]
    cc, rad = scene.cyl_centre[first_cyl:], scene.cyl_radius[first_cyl:]
    cyls = np.c_[cc[:, 0], cc[:, 1], 2 * rad, 2 * rad, np.zeros(len(rad))]
    return np.concatenate([boxes, cyls])


def test_furniture_is_unlabelled_clutter_on_the_same_street():
    from yolo3d.model import iou

    added = {"city": [], "residential": [], "road": []}
    for i in range(12):
        (plain, boxes, classes, kind), (furnished, boxes_f, classes_f, kind_f) = _scenes(i)
        # The same street and the same labelled objects, in the same places: nothing labelled.
        assert kind_f == kind and np.array_equal(boxes_f, boxes)
        assert list(classes_f) == list(classes)
        assert furnished.n_objects == plain.n_objects
        # The furniture comes after everything else; none of it stands in a labelled box.
        nb, nc = len(plain.box_centre), len(plain.cyl_centre)
        assert np.array_equal(furnished.box_centre[:nb], plain.box_centre)
        assert np.array_equal(furnished.cyl_centre[:nc], plain.cyl_centre)
        assert np.all(furnished.box_obj[nb:] == FURNITURE) and np.all(furnished.cyl_obj[nc:] == FURNITURE)
        extra = _footprints(furnished, nb, nc)
        if len(boxes) and len(extra):
            assert iou.rect_intersection_area(extra, iou.lidar_to_bev(boxes)).max() == 0.0
        added[kind].append(len(extra))
    assert min(added["city"]) > 20 and min(added["residential"]) > 5  # racks, bins, walls...
    assert np.mean(added["city"]) > np.mean(added["road"])
