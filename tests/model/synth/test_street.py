"""The street: roads rise and dip ahead of the sensor, within the z range."""
import numpy as np

from yolo3d.model.synth import street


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
