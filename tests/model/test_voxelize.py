"""The voxelizer: hand-made clouds with known voxels, its policies, and the real KITTI frames."""
from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import SAMPLE_IDS
from yolo3d.model import voxelize as vz
from yolo3d.model.config import Config, get_config
from yolo3d.model.kitti import FramePaths, read_velodyne
from yolo3d.model.voxelize import Voxels, point_features, voxelize


def small(**changes) -> Config:
    """A 4 x 4 x 2 grid of 1 m voxels: x in [0, 4), y in [-2, 2), z in [-1, 1); T = 4."""
    base = dict(preset="test", x_range=(0.0, 4.0), y_range=(-2.0, 2.0), z_range=(-1.0, 1.0),
                voxel_size=(1.0, 1.0, 1.0), max_points_per_voxel=4, max_voxels=100)
    base.update(changes)
    return Config(**base)


def cloud(rows) -> np.ndarray:
    return np.array(rows, dtype=np.float32).reshape(-1, 4)


def assert_same(a: Voxels, b: Voxels) -> None:
    assert np.array_equal(a.coords, b.coords)
    assert np.array_equal(a.num_points, b.num_points)
    assert np.array_equal(a.point_features, b.point_features)  # bit-identical, slot order included
    assert a.counts() == b.counts()


def slot_rows(v: Voxels, i: int) -> np.ndarray:
    """The kept rows of voxel i, sorted by x then y (to compare sets of points)."""
    rows = v.point_features[i, : v.num_points[i]]
    return rows[np.lexsort((rows[:, 1], rows[:, 0]))]


def reference(points: np.ndarray, cfg: Config) -> dict[tuple[int, int, int], np.ndarray]:
    """A loop over points, straight from the documented policy: (z, y, x) -> kept rows (n, 4) in
    slot order (the T smallest seeded hashes, ascending)."""
    pts = np.asarray(points, dtype=np.float32)[:, :4]
    lows = (cfg.x_range[0], cfg.y_range[0], cfg.z_range[0])
    highs = (cfg.x_range[1], cfg.y_range[1], cfg.z_range[1])
    keys = vz._point_hash(np.ascontiguousarray(pts).reshape(-1).view(np.complex128), cfg.seed)
    groups: dict[tuple[int, int, int], list] = {}
    for p, k in zip(pts, keys):
        if not np.isfinite(p).all():
            continue
        # Exact [min, max): compare the float32 value with the real border in float64.
        if not all(lo <= float(c) < hi for c, lo, hi in zip(p[:3], lows, highs)):
            continue
        idx = []
        for c, lo, size, n in zip(p[:3], lows, cfg.voxel_size, cfg.grid_size):
            f = (np.float32(c) - np.float32(lo)) * np.float32(1.0 / size)
            idx.append(min(int(f), n - 1))
        groups.setdefault((idx[2], idx[1], idx[0]), []).append((int(k), p))
    t = cfg.max_points_per_voxel
    return {c: np.array([p for _, p in sorted(g, key=lambda e: e[0])[:t]])
            for c, g in sorted(groups.items())}


# ---- hand-made clouds ------------------------------------------------------------------------

def test_hand_made_cloud_known_voxels_and_features():
    pts = cloud([
        [0.5, -1.5, -0.5, 0.1],   # voxel x0 y0 z0
        [3.2, 1.9, 0.5, 0.9],     # voxel x3 y3 z1
        [0.7, -1.2, -0.1, 0.3],   # voxel x0 y0 z0
        [1.5, 0.5, 0.2, 0.5],     # voxel x1 y2 z1
    ])
    v = voxelize(pts, small())
    assert v.point_features.shape == (3, 4, 7) and v.point_features.dtype == np.float32
    assert v.num_points.dtype == np.int32 and v.coords.dtype == np.int32
    # Sorted by (z, y, x).
    assert v.coords.tolist() == [[0, 0, 0], [1, 2, 1], [1, 3, 3]]
    assert v.num_points.tolist() == [2, 1, 1]
    # Voxel 0: the two points and their offsets from their centroid (0.6, -1.35, -0.3).
    expected = np.array([[0.5, -1.5, -0.5, 0.1, -0.1, -0.15, -0.2],
                         [0.7, -1.2, -0.1, 0.3, 0.1, 0.15, 0.2]], dtype=np.float32)
    np.testing.assert_allclose(slot_rows(v, 0), expected, atol=1e-6)
    # A lone point is its own centroid.
    np.testing.assert_allclose(v.point_features[1, 0], [1.5, 0.5, 0.2, 0.5, 0, 0, 0], atol=1e-7)
    np.testing.assert_allclose(v.point_features[2, 0], [3.2, 1.9, 0.5, 0.9, 0, 0, 0], atol=1e-7)
    # Padded slots are zero.
    assert not v.point_features[0, 2:].any() and not v.point_features[1:, 1:].any()
    assert v.counts() == {"points_received": 4, "points_nonfinite": 0, "points_out_of_range": 0,
                          "points_kept": 4, "points_in_voxels": 4, "voxels_before_cap": 3,
                          "voxels": 3}


def test_matches_a_loop_over_points_from_the_documented_policy():
    rng = np.random.default_rng(3)
    # About 60 points per voxel, some outside the range, so most voxels are sampled down to T.
    pts = np.column_stack([rng.uniform(-0.5, 4.5, 2000), rng.uniform(-2.5, 2.5, 2000),
                           rng.uniform(-1.2, 1.2, 2000), rng.uniform(0, 1, 2000)])
    pts = pts.astype(np.float32)
    for cfg in (small(), small(max_points_per_voxel=7, seed=11)):
        v = voxelize(pts, cfg)
        ref = reference(pts, cfg)
        assert [tuple(c) for c in v.coords.tolist()] == list(ref)
        for i, rows in enumerate(ref.values()):
            n = len(rows)
            assert v.num_points[i] == n
            assert np.array_equal(v.point_features[i, :n, :4], rows)
            centroid = rows[:, :3].astype(np.float64).mean(axis=0)
            np.testing.assert_allclose(v.point_features[i, :n, 4:], rows[:, :3] - centroid,
                                       atol=2e-6)
            assert not v.point_features[i, n:].any()


@pytest.mark.parametrize("frame", SAMPLE_IDS)
def test_the_points_are_the_padded_slots_row_by_row(kitti_root, frame):
    """What the VFE graph reads (points, voxel_of) and what the torch model trains on
    (point_features) are the same points in the same order."""
    cfg = get_config("fast")
    v = voxelize(read_velodyne(FramePaths(kitti_root, frame).velodyne), cfg)
    filled = np.arange(cfg.max_points_per_voxel)[None, :] < v.num_points[:, None]
    assert v.points.dtype == np.float32 and v.points.flags.c_contiguous
    assert v.voxel_of.dtype == np.int64 and len(v.points) == v.points_in_voxels
    assert np.array_equal(v.points, v.point_features[filled])
    assert np.array_equal(v.voxel_of, np.nonzero(filled)[0])
    assert not v.point_features[~filled].any()


def test_order_of_input_points_does_not_matter():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0, 4, 500), rng.uniform(-2, 2, 500),
                           rng.uniform(-1, 1, 500), rng.uniform(0, 1, 500)]).astype(np.float32)
    pts = np.concatenate([pts, pts[:40]])  # duplicates too
    cfg = small()
    a = voxelize(pts, cfg)
    assert (a.num_points == cfg.max_points_per_voxel).all()  # every voxel was sampled
    for seed in range(3):
        assert_same(a, voxelize(pts[np.random.default_rng(seed).permutation(len(pts))], cfg))
    assert_same(a, voxelize(pts, cfg))  # and simply deterministic


def test_range_borders_min_in_max_out():
    cfg = small()
    below = np.nextafter(np.float32(4.0), np.float32(0))  # the largest float32 < 4
    pts = cloud([
        [0.0, 0.5, 0.5, 0.1],       # x = min: in, x index 0
        [1.5, -2.0, 0.5, 0.2],      # y = min: in, y index 0
        [1.5, 0.5, -1.0, 0.3],      # z = min: in, z index 0
        [-0.0, 1.5, 0.5, 0.4],      # -0.0 == 0: in
        [below, 1.5, 0.5, 0.5],     # just below max: in, last voxel
        [4.0, 0.5, 0.5, 0.6],       # x = max: out
        [1.5, 2.0, 0.5, 0.7],       # y = max: out
        [1.5, 0.5, 1.0, 0.8],       # z = max: out
        [np.nextafter(np.float32(0), np.float32(-1)), 0.5, 0.5, 0.9],  # just below min: out
    ])
    v = voxelize(pts, cfg)
    assert v.points_kept == 5 and v.points_out_of_range == 4
    assert v.coords.tolist() == [[0, 2, 1], [1, 0, 1], [1, 2, 0], [1, 3, 0], [1, 3, 3]]
    assert v.coords[:, 2].max() == 3  # the point just below max is in the last voxel


def test_range_borders_are_exact_against_the_real_number():
    # 0.3 and 0.9 are not float32 numbers: float32(0.3) > 0.3 is inside, the float32 below it is
    # outside; float32(0.9) < 0.9 is inside.
    cfg = small(x_range=(0.3, 0.9), voxel_size=(0.3, 1.0, 1.0))
    f03 = np.float32(0.3)
    pts = cloud([[f03, 0.5, 0.5, 0.1], [np.nextafter(f03, np.float32(0)), 0.5, 0.5, 0.2],
                 [np.float32(0.9), 0.5, 0.5, 0.3]])
    v = voxelize(pts, cfg)
    assert v.points_kept == 2
    assert sorted(v.point_features[:, 0, 3].tolist()) == pytest.approx([0.1, 0.3])
    assert sorted(v.coords[:, 2].tolist()) == [0, 1]
    # float32(0.7) is below 0.7, so inside, but (0.7f - 0) * 10 rounds to 7.0 in float32: it must
    # land in the last voxel (6), not past the grid.
    v = voxelize(cloud([[np.float32(0.7), 0.5, 0.5, 0.1]]), small(x_range=(0.0, 0.7),
                                                                 voxel_size=(0.1, 1.0, 1.0)))
    assert v.coords.tolist() == [[1, 2, 6]]


def test_paper_range_borders():
    cfg = get_config("paper")
    x_max = np.float32(70.4)  # slightly above 70.4: out
    pts = cloud([
        [0.0, -40.0, -3.0, 0.5],                                    # every min: in
        [np.nextafter(x_max, np.float32(0)), 39.99, 0.99, 0.5],       # just below x max: in
        [x_max, 0.0, 0.0, 0.5],                                     # x = 70.4: out
        [10.0, 40.0, 0.0, 0.5],                                     # y = 40: out
        [10.0, 0.0, 1.0, 0.5],                                      # z = 1: out
    ])
    v = voxelize(pts, cfg)
    w, h, d = cfg.grid_size
    assert v.points_kept == 2
    assert v.coords.tolist() == [[0, 0, 0], [d - 1, h - 1, w - 1]]


@pytest.mark.parametrize("n", [1, vz._BLOCK - 1, vz._BLOCK, vz._BLOCK + 1, 3 * vz._BLOCK + 17])
def test_range_test_is_the_same_in_the_blocks_and_the_remainder(n):
    """The range test runs over rows of _BLOCK points and then the remainder: on either side of
    a block, every point gets the verdict of a plain per-point comparison with the borders."""
    cfg = small()
    rng = np.random.default_rng(n)
    pts = np.column_stack([rng.uniform(-1, 5, n), rng.uniform(-3, 3, n),
                           rng.uniform(-1.5, 1.5, n), rng.uniform(0, 1, n)]).astype(np.float32)
    # Points exactly on the borders, and non-finite values, anywhere in the blocks.
    pts[rng.random(n) < 0.1, 0] = 4.0
    pts[rng.random(n) < 0.1, 1] = -2.0
    pts[rng.random(n) < 0.05, 3] = np.nan
    pts[rng.random(n) < 0.05, 2] = -np.inf
    lows = np.array([cfg.x_range[0], cfg.y_range[0], cfg.z_range[0]])
    highs = np.array([cfg.x_range[1], cfg.y_range[1], cfg.z_range[1]])
    xyz = pts[:, :3].astype(np.float64)
    expected = ((xyz >= lows) & (xyz < highs)).all(axis=1) & np.isfinite(pts[:, 3])
    got = vz.rows_in_range(pts, *vz._range_bounds(cfg))
    assert got.shape == (n,) and np.array_equal(got, expected)
    v = voxelize(pts, cfg)
    assert v.points_kept == expected.sum()
    assert v.points_nonfinite == (~np.isfinite(pts)).any(axis=1).sum()


def test_nonfinite_points_are_dropped_and_counted():
    good = cloud([[0.5, 0.5, 0.5, 0.1], [0.6, 0.4, 0.5, 0.2], [2.5, -1.5, -0.5, 0.3]])
    bad = cloud([
        [np.nan, 0.5, 0.5, 0.1], [0.5, np.inf, 0.5, 0.1], [0.5, 0.5, -np.inf, 0.1],
        [0.5, 0.5, 0.5, np.nan],   # in range but for its reflectance
        [0.5, 0.5, 0.5, np.inf],
        [-9.0, np.nan, 0.0, 0.0],  # out of range as well: counted as non-finite
    ])
    pts = np.concatenate([bad[:2], good[:1], bad[2:], good[1:]])
    v = voxelize(pts, small())
    assert v.points_nonfinite == 6 and v.points_kept == 3 and v.points_out_of_range == 0
    assert np.isfinite(v.point_features).all()
    ref = voxelize(good, small())
    assert np.array_equal(v.point_features, ref.point_features)
    assert np.array_equal(v.coords, ref.coords)
    # Only the first 4 columns count: NaN in an extra column drops nothing.
    extra = np.column_stack([good, np.full(len(good), np.nan, dtype=np.float32)])
    assert voxelize(extra, small()).points_nonfinite == 0


def test_more_than_t_points_are_sampled_deterministically():
    rng = np.random.default_rng(5)
    inside = np.column_stack([rng.uniform(1, 2, 20), rng.uniform(0, 1, 20),
                              rng.uniform(0, 1, 20), rng.uniform(0, 1, 20)]).astype(np.float32)
    other = cloud([[3.5, -1.5, -0.5, 0.5]])
    pts = np.concatenate([inside, other])
    cfg = small()
    v = voxelize(pts, cfg)
    i = int(np.flatnonzero((v.coords == [1, 2, 1]).all(axis=1))[0])
    assert v.num_points[i] == 4 and v.points_in_voxels == 5
    kept = v.point_features[i, :4, :4]
    # A subset of the voxel's points, no point twice.
    matches = (kept[:, None, :] == inside[None, :, :]).all(axis=2)
    assert (matches.sum(axis=1) == 1).all() and len(set(matches.argmax(axis=1))) == 4
    # Offsets from the centroid of the kept points, not of all 20.
    np.testing.assert_allclose(v.point_features[i, :4, 4:], kept[:, :3] - kept[:, :3].mean(axis=0),
                               atol=1e-6)
    assert_same(v, voxelize(pts[::-1].copy(), cfg))
    # Another seed draws another sample (20 choose 4 = 4845 of them).
    others = [frozenset(map(tuple, voxelize(pts, small(seed=s)).point_features[i, :4, :4].tolist()))
              for s in range(1, 6)]
    assert any(o != frozenset(map(tuple, kept.tolist())) for o in others)


def test_sampling_is_uniform_over_seeds():
    rng = np.random.default_rng(9)
    n, t, seeds = 16, 4, 400
    pts = np.column_stack([rng.uniform(0, 1, n), rng.uniform(0, 1, n), rng.uniform(0, 1, n),
                           rng.uniform(0, 1, n)]).astype(np.float32)
    chosen = np.zeros(n, dtype=int)
    for s in range(seeds):
        kept = voxelize(pts, small(max_points_per_voxel=t, seed=s)).point_features[0, :, 0]
        chosen += np.isin(pts[:, 0], kept)
    # Each point kept with probability t / n = 1/4: 100 of 400, sd 8.7; 40 is 4.6 sd.
    assert np.abs(chosen - seeds * t / n).max() < 40, chosen


def test_voxel_cap_keeps_the_densest_voxels():
    def block(x, y, n):
        return [[x + 0.1 + 0.05 * i, y + 0.5, 0.5, 0.1 * i] for i in range(n)]
    rows = block(0, 0, 5) + block(1, 0, 1) + block(2, 0, 3) + block(3, 0, 1) + block(0, 1, 2)
    pts = cloud(rows)
    v = voxelize(pts, small(max_voxels=3))
    assert v.voxels_before_cap == 5 and v.num_voxels == 3
    # The 5-, 3- and 2-point voxels, in (z, y, x) order; T = 4 cuts the 5 to 4.
    assert v.coords.tolist() == [[1, 2, 0], [1, 2, 2], [1, 3, 0]]
    assert v.num_points.tolist() == [4, 3, 2]
    assert v.points_in_voxels == 9 and v.points_kept == 12
    assert_same(v, voxelize(pts[::-1].copy(), small(max_voxels=3)))


def test_voxel_cap_ties_are_broken_by_a_seeded_hash():
    # One 3-point voxel and 8 single-point voxels; room for 1 + 2.
    rows = [[0.2, 0.5, 0.5, 0.1], [0.3, 0.5, 0.5, 0.1], [0.4, 0.5, 0.5, 0.1]]
    rows += [[x + 0.5, y + 0.5, 0.5, 0.2] for x in range(4) for y in (-2, -1)]
    pts = cloud(rows)
    picks = set()
    for seed in range(12):
        cfg = small(max_voxels=3, seed=seed)
        v = voxelize(pts, cfg)
        assert v.num_voxels == 3 and 3 in v.num_points.tolist()
        keys = v.coords[:, 0] * 1000 + v.coords[:, 1] * 10 + v.coords[:, 2]
        assert (np.diff(keys) > 0).all()  # still sorted
        assert_same(v, voxelize(pts[np.random.default_rng(seed).permutation(len(pts))], cfg))
        picks.add(frozenset(map(tuple, v.coords.tolist())))
    assert len(picks) > 3  # the seed, not the grid position, decides which singles stay


def test_empty_cloud_and_cloud_out_of_range():
    cfg = get_config("fast")
    t = cfg.max_points_per_voxel
    for pts in (np.zeros((0, 4), np.float32), np.zeros((0, 5), np.float32),
                cloud([[-1.0, 0.0, 0.0, 0.5], [80.0, 0.0, 0.0, 0.5], [10.0, 0.0, 5.0, 0.5]])):
        v = voxelize(pts, cfg)
        assert v.point_features.shape == (0, t, 7) and v.point_features.dtype == np.float32
        assert v.points.shape == (0, 7) and v.voxel_of.shape == (0,)
        assert v.num_points.shape == (0,) and v.num_points.dtype == np.int32
        assert v.coords.shape == (0, 3) and v.coords.dtype == np.int32
        assert v.points_received == len(pts) and v.points_out_of_range == len(pts)
        assert v.points_in_voxels == 0 and v.voxels_before_cap == 0


def test_extra_columns_and_other_dtypes():
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(0, 4, 300), rng.uniform(-2, 2, 300),
                           rng.uniform(-1, 1, 300), rng.uniform(0, 1, 300)]).astype(np.float32)
    ring = rng.integers(0, 64, (300, 1)).astype(np.float32)
    ref = voxelize(pts, small())
    assert_same(ref, voxelize(np.hstack([pts, ring]), small()))
    assert_same(ref, voxelize(pts.astype(np.float64), small()))  # cast to float32 first
    assert_same(ref, voxelize(np.asfortranarray(pts), small()))


@pytest.mark.parametrize("bad", [np.zeros((10, 3), np.float32), np.zeros(40, np.float32),
                                 np.zeros((2, 10, 4), np.float32),
                                 np.array([["a", "b", "c", "d"]]),
                                 np.zeros((3, 4), dtype=bool)])
def test_wrong_input_raises_a_clear_error(bad):
    with pytest.raises(ValueError, match="points must be"):
        voxelize(bad, small())


def test_grids_too_large_for_the_packed_sort_key_take_the_exact_path():
    # 2**22 x 2**22 x 2**14 voxels: 58 key bits leave too few for the hash, and keys are int64.
    size = 1.0 / 1024
    cfg = small(x_range=(0.0, 4096.0), y_range=(-2048.0, 2048.0), z_range=(-8.0, 8.0),
                voxel_size=(size, size, size), max_points_per_voxel=3)
    rng = np.random.default_rng(2)
    base = rng.uniform(0, 1, (50, 4)).astype(np.float32)
    # 10 points in each of 5 voxels of a few cubic millimetres.
    pts = np.repeat(base[::10], 10, axis=0)
    pts[:, :3] += rng.uniform(0, size / 2, (50, 3)).astype(np.float32)
    v = voxelize(pts, cfg)
    ref = reference(pts, cfg)
    assert [tuple(c) for c in v.coords.tolist()] == list(ref)
    for i, rows in enumerate(ref.values()):
        assert np.array_equal(v.point_features[i, : len(rows), :4], rows)
    assert_same(v, voxelize(pts[::-1].copy(), cfg))


def test_hash_ties_between_distinct_points_do_not_leak_the_input_order(monkeypatch):
    # A hash with 2 values: ties everywhere, which the sort's payload (the position) would break
    # by input order; the tied points are ordered again as the exact path orders them.
    real = vz._point_hash

    def poor(items, seed):
        return real(items, seed) & np.uint64(1 << 63)

    monkeypatch.setattr(vz, "_point_hash", poor)
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.uniform(0, 4, 400), rng.uniform(-2, 2, 400),
                           rng.uniform(-1, 1, 400), rng.uniform(0, 1, 400)]).astype(np.float32)
    a = voxelize(pts, small())
    assert_same(a, voxelize(pts[rng.permutation(400)], small()))
    monkeypatch.setattr(vz, "_MIN_HASH_BITS", 65)  # every cloud on the exact path
    assert_same(a, voxelize(pts, small()))


def test_point_features_is_the_feature_step_of_voxelize():
    rng = np.random.default_rng(6)
    pts = np.column_stack([rng.uniform(0, 4, 400), rng.uniform(-2, 2, 400),
                           rng.uniform(-1, 1, 400), rng.uniform(0, 1, 400)]).astype(np.float32)
    v = voxelize(pts[:60], small())
    raw = v.point_features[..., :4].copy()
    assert np.array_equal(point_features(raw, v.num_points), v.point_features)
    # Whatever the pad slots hold is ignored.
    pad = np.arange(4)[None, :] >= v.num_points[:, None]
    raw[pad] = 999.0
    assert np.array_equal(point_features(raw, v.num_points), v.point_features)
    with pytest.raises(ValueError):
        point_features(raw[..., :3], v.num_points)
    with pytest.raises(ValueError):
        point_features(raw, np.zeros(len(raw), np.int32))  # a voxel cannot be empty


# ---- the real KITTI frames -------------------------------------------------------------------

@pytest.fixture(scope="module")
def kitti_points(kitti_root):
    return [read_velodyne(FramePaths(kitti_root, fid).velodyne) for fid in SAMPLE_IDS]


@pytest.mark.parametrize("preset", ["paper", "fast"])
def test_real_kitti_frames(kitti_points, preset):
    cfg = get_config(preset)
    w, h, d = cfg.grid_size
    t = cfg.max_points_per_voxel
    lows = np.array([cfg.x_range[0], cfg.y_range[0], cfg.z_range[0]], dtype=np.float32)
    for pts in kitti_points:
        v = voxelize(pts, cfg)
        assert 5000 < v.num_voxels <= cfg.max_voxels
        assert v.voxels_before_cap == v.num_voxels  # KITTI fits under both caps
        assert v.points_nonfinite == 0
        assert 40_000 < v.points_kept < len(pts)
        z, y, x = v.coords.T
        assert (z >= 0).all() and (z < d).all() and (y >= 0).all() and (y < h).all()
        assert (x >= 0).all() and (x < w).all()
        lin = (z.astype(np.int64) * h + y) * w + x
        assert (np.diff(lin) > 0).all()  # sorted, no voxel twice
        assert v.num_points.min() >= 1 and v.num_points.max() == t
        assert v.points_in_voxels == v.num_points.sum() < v.points_kept
        # Padded slots zero, used slots hold real points (a point at exactly 0,0,0,0 is unlikely).
        used = np.arange(t)[None, :] < v.num_points[:, None]
        assert not v.point_features[~used].any() and v.point_features[used][:, :3].any(axis=1).all()
        # Every kept point lies in its voxel, and so does the centroid: offsets < a voxel.
        vox = v.point_features[used]
        cell = np.repeat(v.coords[:, ::-1], v.num_points, axis=0)
        size = np.array(cfg.voxel_size, dtype=np.float32)
        inner = (vox[:, :3] - lows) / size - cell
        assert (inner > -1e-3).all() and (inner < 1 + 1e-3).all()
        assert (np.abs(vox[:, 4:]) < size).all()
        # KITTI coordinates are whole millimetres: those on a voxel border (as decimals) belong
        # to the voxel above, [min, max) per voxel; float32 gets it right for nearly all.
        at = (np.round(vox[:, :3].astype(np.float64), 3) - lows) / np.array(cfg.voxel_size)
        on = np.abs(at - np.round(at)) < 1e-6
        assert on.sum() > 300
        assert (cell[on] == np.round(at[on])).mean() > 0.98  # 98.6 to 99.9 % on these frames
        # The voxel set agrees with an independent np.unique over the cropped points.
        keep = ((pts[:, :3] >= lows) & (pts[:, :3] < np.array(
            [cfg.x_range[1], cfg.y_range[1], cfg.z_range[1]], dtype=np.float32))).all(axis=1)
        idx = ((pts[keep, :3] - lows) * (1 / size).astype(np.float32)).astype(np.int64)
        idx = np.minimum(idx, np.array([w - 1, h - 1, d - 1]))
        ref = np.unique((idx[:, 2] * h + idx[:, 1]) * w + idx[:, 0])
        assert np.array_equal(lin, ref)


def test_real_kitti_frame_order_invariance(kitti_points):
    pts = kitti_points[1]
    perm = np.random.default_rng(7).permutation(len(pts))
    for preset in ("paper", "fast"):
        cfg = get_config(preset)
        assert_same(voxelize(pts, cfg), voxelize(pts[perm], cfg))
