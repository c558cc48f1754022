"""The simulated LiDAR: its beam table, ray casting against hand-made scenes, occlusion."""
import numpy as np
import pytest

from yolo3d.model.synth.intersect import hit_boxes
from yolo3d.model.synth.scene import Ground, SceneBuilder
from yolo3d.model.synth.sensor import Sensor, cast, infer_rings

FLAT = Ground(h0=1.73)


def _cast(sb: SceneBuilder, seed=0, sensor=None, **kw):
    return cast(sb.build(), sensor or Sensor(**kw), np.random.default_rng(seed))


def test_elevation_table_is_hdl64_like():
    s = Sensor()
    el = np.asarray(s.elevation_deg)
    assert s.n_beams == 64
    assert el[0] == pytest.approx(2.0) and el[-1] == pytest.approx(-24.9)
    assert np.all(np.diff(el) < 0)
    # Upper block 1/3 deg, lower block about 1/2 deg apart.
    assert np.allclose(np.diff(el[:32]), -1 / 3, atol=0.01)
    assert np.allclose(np.diff(el[32:]), -0.52, atol=0.02)
    assert 0.08 <= s.azimuth_step_deg <= 0.18
    assert s.n_columns == round(360 / s.azimuth_step_deg)


def test_flat_ground_rings_and_elevations():
    sb = SceneBuilder(ground=FLAT)
    scan = _cast(sb)
    s = Sensor()
    p = scan.points
    assert p.dtype == np.float32 and p.shape[1] == 4
    # Every beam below the horizon reaching the ground within range shows up as one ring.
    reach = np.asarray(s.elevation_deg) < -np.degrees(np.arctan(1.73 / s.max_range)) - 0.05
    assert set(np.unique(scan.ring)) == set(np.flatnonzero(reach))
    el = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    assert np.abs(el - np.asarray(s.elevation_deg)[scan.ring]).max() < 1e-3
    near = np.hypot(p[:, 0], p[:, 1]) < 30
    assert np.abs(p[near, 2] + 1.73).max() < 0.05
    # Stored ring by ring with the azimuth increasing, like KITTI: rings can be re-inferred.
    assert np.array_equal(infer_rings(p), np.searchsorted(np.unique(scan.ring), scan.ring))
    assert np.all((p[:, 3] >= 0) & (p[:, 3] <= 1))
    # No point inside the sensor's own car.
    (x0, x1), (y0, y1), _ = s.ego_box
    assert not np.any((p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1))


def test_box_returns_points_at_its_distance():
    sb = SceneBuilder(ground=FLAT)
    obj = sb.new_object()
    sb.box((20.0, 0.0, -0.8), (4.0, 2.0, 1.8), albedo=0.5, obj=obj)
    scan = _cast(sb, dropout=0.0)
    m = scan.obj == obj
    assert m.sum() > 50
    front = scan.points[m]
    # The near face is the plane x = 18 m (range noise of about a centimetre).
    assert np.abs(front[:, 0] - 18.0).max() < 0.08
    assert np.abs(front[:, 1]).max() <= 1.0 + 1e-3
    assert scan.rays_visible[obj] == scan.rays_total[obj] > 0


def test_object_behind_another_is_hidden():
    def scene(with_blocker: bool):
        sb = SceneBuilder(ground=FLAT)
        target = sb.new_object()
        sb.box((25.0, 0.0, -0.9), (4.0, 1.8, 1.6), obj=target)
        if with_blocker:
            sb.box((10.0, 0.0, -0.7), (1.0, 3.0, 2.5), obj=sb.new_object())
        return _cast(sb), target

    alone, t = scene(False)
    hidden, _ = scene(True)
    assert alone.rays_visible[t] == alone.rays_total[t]
    assert hidden.rays_total[t] == alone.rays_total[t]  # the geometry it subtends is the same
    assert hidden.rays_visible[t] == 0
    assert not np.any(hidden.obj == t)


def test_cylinder_and_ellipsoid_ranges():
    sb = SceneBuilder(ground=FLAT)
    pole = sb.new_object()
    sb.cylinder(0.0, 12.0, -1.73, 3.0, 0.3, obj=pole)
    ball = sb.new_object()
    sb.ellipsoid((-15.0, 0.0, 0.0), (1.0, 1.0, 1.0), obj=ball)
    scan = _cast(sb, dropout=0.0)
    p = scan.points
    r = np.linalg.norm(p[:, :3], axis=1)
    # Nearest surface points (range noise is about 1.5 cm, 1 sigma).
    assert np.hypot(p[scan.obj == pole, 0], p[scan.obj == pole, 1]).min() == pytest.approx(11.7, abs=0.08)
    assert r[scan.obj == ball].min() == pytest.approx(14.0, abs=0.08)
    # Points lie on the surfaces.
    pp = p[scan.obj == pole]
    assert np.median(np.abs(np.hypot(pp[:, 0], pp[:, 1] - 12.0) - 0.3)) < 0.02
    bp = p[scan.obj == ball]
    assert np.median(np.abs(np.linalg.norm(bp[:, :3] - [-15.0, 0, 0], axis=1) - 1.0)) < 0.02


@pytest.mark.parametrize("yaw", [0.0, 0.7, 2.0])
def test_windows_match_brute_force(yaw):
    """Restricting each primitive to the columns and beams it subtends loses no hit: also for
    boxes straddling the azimuth wrap (behind and at column 0) and one around the sensor."""
    sb = SceneBuilder(ground=FLAT)
    placements = [(-12.0, 0.0), (8.0, 0.05), (3.0, -6.0), (-2.0, 30.0)]
    for x, y in placements:
        sb.box((x, y, -0.5), (3.0, 1.6, 2.4), yaw=yaw, pitch=0.1, albedo=0.4, obj=sb.new_object())
    sb.box((0.0, 0.0, 3.0), (30.0, 30.0, 0.5), albedo=0.4)  # a roof over the sensor
    scene = sb.build()
    s = Sensor(dropout=0.0, detect_scale=1e-12, max_range=200)
    scan = cast(scene, s, np.random.default_rng(1))
    dirs = s.ray_directions(scan.phase).reshape(-1, 3)
    for k in range(len(placements)):
        hit, _, _ = hit_boxes(dirs, np.repeat(scene.box_centre[k:k + 1], len(dirs), 0),
                                  np.repeat(scene.box_half[k:k + 1], len(dirs), 0),
                                  np.repeat(scene.box_rot[k:k + 1], len(dirs), 0))
        assert scan.rays_total[k] == hit.sum() > 0


def test_porosity_lets_rays_through():
    sb = SceneBuilder(ground=FLAT)
    hedge = sb.new_object()
    sb.box((8.0, 0.0, -1.0), (0.5, 6.0, 1.5), porosity=0.4, obj=hedge)
    scan = _cast(sb, dropout=0.0)
    on_hedge = np.sum(scan.obj == hedge) / scan.rays_total[hedge]
    assert 0.5 < on_hedge < 0.7
    # Rays through the hedge reach the ground behind it; nothing opaque hides the hedge.
    p = scan.points
    behind = (p[:, 0] > 8.3) & (np.abs(p[:, 1]) < 2.5) & (np.abs(np.arctan2(p[:, 1], p[:, 0])) < 0.3)
    assert behind.sum() > 100
    # (only the sensor's own bonnet hides a few of its lowest rays)
    assert scan.rays_visible[hedge] >= 0.97 * scan.rays_total[hedge]


def test_deterministic_for_rng_and_drops_dark_far_returns():
    def run(seed):
        sb = SceneBuilder(ground=Ground(h0=1.7, slope=(0.01, -0.005), curvature=1e-5,
                                             waves=((0.03, 0.3, 0.1, 1.0),)))
        # Far walls: at 100 m a dark surface is near the detection limit, a bright one is not.
        sb.box((100.0, 10.0, 0.0), (1.0, 10.0, 4.0), albedo=0.01, obj=sb.new_object())
        sb.box((100.0, -10.0, 0.0), (1.0, 10.0, 4.0), albedo=0.6, obj=sb.new_object())
        sb.box((-15.0, 3.0, -0.8), (1.0, 3.0, 1.6), albedo=0.1, obj=sb.new_object())
        sb.box((-15.0, -3.0, -0.8), (1.0, 3.0, 1.6), albedo=0.6, obj=sb.new_object())
        return _cast(sb, seed=seed)

    a, b, c = run(3), run(3), run(4)
    assert np.array_equal(a.points, b.points)
    assert not np.array_equal(a.points[:1000], c.points[:1000])
    dark, bright = np.sum(a.obj == 0), np.sum(a.obj == 1)
    assert a.rays_total.min() > 100 and abs(a.rays_total[0] - a.rays_total[1]) < 0.1 * a.rays_total[1]
    assert dark < 0.8 * bright  # same geometry, weaker returns from the dark one
    # Reflectance follows the albedo near by, and fades towards 0 far away as in KITTI.
    assert np.median(a.points[a.obj == 2, 3]) + 0.2 < np.median(a.points[a.obj == 3, 3])
    assert np.median(a.points[a.obj == 1, 3]) < 0.1
