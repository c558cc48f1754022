"""Ray-primitive intersections: the ground hit on a hill is the first crossing of the height field."""
import numpy as np

from yolo3d.model.synth.intersect import hit_ground
from yolo3d.model.synth.scene import Ground


def test_ground_hit_on_a_hill_is_the_first_crossing():
    # A rise of 5 % grade change and a dip, each starting ahead of the sensor, on a tilted road.
    rng = np.random.default_rng(0)
    az = rng.uniform(-np.pi, np.pi, 4000)
    el = rng.uniform(np.radians(-25), np.radians(3), 4000)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    for grade in (0.05, -0.04):
        ground = Ground(h0=1.73, slope=(0.004, -0.006), curvature=1e-5,
                           hill_along=(np.cos(0.05), np.sin(0.05)), hill_start=12.0,
                           hill_length=25.0, hill_grade=grade)
        keep, t, _ = hit_ground(d, ground, 120.0)
        assert keep.sum() > 2000
        p = t[keep, None] * d[keep]
        np.testing.assert_allclose(p[:, 2], ground.height(p[:, 0], p[:, 1]), atol=1e-9)
        # Nothing crossed earlier: every sample before the hit is above the ground.
        for frac in np.linspace(0.02, 0.98, 25):
            q = frac * p
            assert np.all(q[:, 2] > ground.height(q[:, 0], q[:, 1]) - 1e-9)
        far = np.hypot(p[:, 0], p[:, 1]) > 45
        ahead = far & (p[:, 0] > 0)
        # Beyond the curve the road is higher (lower) by grade * (s - start - length / 2).
        assert np.sign(np.median(p[ahead, 2] + 1.73)) == np.sign(grade)
        # The gradient is the height's derivative.
        x, y = p[:50, 0], p[:50, 1]
        gx, gy = ground.gradient(x, y)
        h = 1e-5
        np.testing.assert_allclose(gx, (ground.height(x + h, y) - ground.height(x - h, y)) / (2 * h), atol=1e-6)
        np.testing.assert_allclose(gy, (ground.height(x, y + h) - ground.height(x, y - h)) / (2 * h), atol=1e-6)
    # Rays that rise never meet a level ground.
    keep, _, _ = hit_ground(np.array([[1.0, 0.0, 0.05]]) / np.hypot(1, 0.05), Ground(h0=1.73), 120.0)
    assert not keep.any()
