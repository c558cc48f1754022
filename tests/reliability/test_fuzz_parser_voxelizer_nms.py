"""Property-based fuzzing (hypothesis) of what stands between a client's bytes and the boxes: the
body parser of the service, the voxelizer, the rotated NMS and detection selection, and the
whole in-process pipeline on the shipped bundle.

The inputs are arbitrary arrays, with the awkward cases named in the reliability issue pinned as
explicit `@example`s: NaN, +-Inf, huge values (+-1e30, float32 max), duplicates, every point in
one voxel, every point out of range, one point, no point; a million points are separate plain
tests. Each property is checked against NumPy written here (a reference count of the half-open
range test, the documented voxel index) or, for the NMS, against `model.iou`'s BEV IoU (checked
against shapely in tests/model/test_iou.py), not against the output of the code under test
itself; nothing is timed. Example counts are bounded so the module stays fast on two
busy cores; `database=None`: no example database, a failure prints its example to rerun.
"""
from __future__ import annotations

import collections
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from yolo3d.model.config import Config, get_config
from yolo3d.model.iou import bev_iou_lidar
from yolo3d.model.nms import rotated_nms, select_detections
from yolo3d.model.voxelize import voxelize
from yolo3d.server.pipeline import Pipeline
from yolo3d.server.request import parse_points
from yolo3d.server.service import ClientError

F32_MAX = float(np.finfo(np.float32).max)
NAN, INF = float("nan"), float("inf")

# Both presets, and the paper preset with a tiny voxel cap and T so that hypothesis-sized clouds
# exercise the T cut and the max_voxels cap (a real cloud needs 20000+ voxels for that).
CONFIGS = {
    "paper": get_config("paper"),
    "fast": get_config("fast"),
    "paper-tiny-caps": get_config("paper", max_voxels=3, max_points_per_voxel=2),
}


def fuzz(max_examples: int):
    return settings(max_examples=max_examples, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ---- values ---------------------------------------------------------------------------------

def _borders() -> list[float]:
    """The range borders of the presets, and the float32 neighbours on each side of them."""
    out = []
    for cfg in CONFIGS.values():
        for lo, hi in (cfg.x_range, cfg.y_range, cfg.z_range):
            for v in (lo, hi):
                f = np.float32(v)
                out += [float(f), float(np.nextafter(f, np.float32(-INF))),
                        float(np.nextafter(f, np.float32(INF)))]
    return sorted(set(out))




def as_float32(values) -> list[float]:
    """The float32 nearest each value, as a Python float: an array strategy of dtype float32 may
    only be given values that float32 holds exactly (1e30 is not; hypothesis refuses it, and
    takes an inexact subnormal such as 1e-45 for a sign of a flush-to-zero NumPy)."""
    return [float(np.float32(v)) for v in values]


# 1e-45 becomes float32's smallest subnormal (1.4e-45): meant, and exact.
SPECIAL = as_float32([NAN, INF, -INF, 1e30, -1e30, F32_MAX, -F32_MAX, 0.0, -0.0, 1e-45, -1e-45,
                      1.0, -1.0])
# A coordinate: mostly where the presets' ranges start (x in [0, 70.4), y in [-40, 40), z in
# [-3, 1)), so that clouds land partly in range and in a few voxels; or on a border; or special;
# or any float32 at all.
COORD = st.one_of(
    st.floats(-4.0, 4.0, width=32),
    st.floats(-4.0, 4.0, width=32),
    st.sampled_from(_borders()),
    st.sampled_from(SPECIAL),
    st.floats(width=32),
)


@st.composite
def clouds(draw, max_n: int = 200) -> np.ndarray:
    """(N, 4..6) float32 clouds: arbitrary values, then maybe reshaped into one of the named
    cases (crowded into a few voxels, duplicated rows, every point in one voxel, every point out
    of range)."""
    cols = draw(st.integers(4, 6))
    n = draw(st.integers(0, max_n))
    pts = draw(arrays(np.float32, (n, cols), elements=COORD))
    mode = draw(st.sampled_from(["plain", "crowded", "duplicates", "one_voxel", "out_of_range"]))
    if mode == "crowded" and n:
        # x, y, z in a 0.4 x 0.4 x 0.8 m box at the grid's edge: 64 paper voxels, 8 fast ones,
        # so voxels fill past T and clouds fill past a small voxel cap; r stays arbitrary.
        for axis, (lo, hi) in enumerate([(0.0, 0.4), (-0.2, 0.2), (-1.0, -0.2)]):
            window = st.floats(float(np.float32(lo)), float(np.float32(hi)), width=32)
            pts[:, axis] = draw(arrays(np.float32, n, elements=window))
    elif mode == "duplicates" and n:
        idx = draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=3 * max_n))
        pts = np.concatenate([pts, pts[idx]])
    elif mode == "one_voxel" and n:
        # Inside one voxel of the paper grid (0.1 x 0.1 x 0.2 m, which nests in one of the fast
        # grid's), 10 % of a voxel away from its faces.
        cell = np.array(draw(st.tuples(st.integers(0, 703), st.integers(0, 799),
                                       st.integers(0, 19))), dtype=np.float64)
        size = np.array([0.1, 0.1, 0.2])
        frac = draw(arrays(np.float64, (n, 3), elements=st.floats(0.1, 0.9)))
        pts[:, :3] = np.array([0.0, -40.0, -3.0]) + (cell + frac) * size
        pts[:, 3] = draw(arrays(np.float32, n, elements=st.floats(-1.0, 2.0, width=32)))
    elif mode == "out_of_range" and n:
        # Finite everywhere, but x below 0 or at/after 70.4: out of both presets' range.
        far = draw(arrays(np.float32, n, elements=st.sampled_from(as_float32(
            [-1e30, -1.0, -1e-3, 70.4, 1e4, F32_MAX, -F32_MAX]))))
        pts[:, 0] = far
        pts[~np.isfinite(pts)] = 0.0
    return pts


def f32(rows) -> np.ndarray:
    return np.array(rows, dtype=np.float32).reshape(len(rows), -1)


def one_voxel_cloud(n: int, seed: int = 0) -> np.ndarray:
    """n points inside the paper voxel (x 10.0..10.1, y 0.0..0.1, z -1.0..-0.8), distinct."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([10.01, 0.01, -0.98], [10.09, 0.09, -0.82], (n, 3))
    return np.c_[xyz, rng.uniform(0, 1, n)].astype(np.float32)


# The named cases of the issue, as explicit examples (each is also run on every config).
NAMED_CLOUDS = [
    np.zeros((0, 4), np.float32),                                   # empty
    f32([[10.0, 1.0, -1.0, 0.5]]),                                  # one point
    f32([[NAN] * 4] * 7),                                           # all NaN
    f32([[INF, -INF, INF, 0.0], [1.0, 2.0, -1.0, -INF], [1.0, NAN, -1.0, 0.2]]),
    f32([[1e30, -1e30, 1e30, 1e30], [F32_MAX, -F32_MAX, F32_MAX, -F32_MAX]] * 3),   # huge
    f32([[5.0, 5.0, -1.0, 0.3]] * 40),                              # duplicates, > T of them
    one_voxel_cloud(100),                                           # all in one voxel
    f32([[-0.5, 0, 0, 0], [70.4, 0, 0, 0], [0, 40.0, 0, 0], [0, 0, 1.0, 0], [0, 0, -3.5, 0]]),
    f32([[0.0, -40.0, -3.0, 0.0], [F32_MAX, 0, 0, 0]]),             # the lowest corner, kept
    f32([[1.0, 1.0, -1.0, 0.5, NAN, INF]] * 3),                     # NaN only in extra columns
]


# ---- the body parser ------------------------------------------------------------------------

@fuzz(300)
@given(body=st.one_of(st.binary(max_size=1200),
                      arrays(np.float32, st.integers(0, 64), elements=COORD).map(
                          lambda a: a.astype("<f4").tobytes())),
       point_dims=st.integers(4, 16),
       reflectance_scale=st.one_of(st.floats(min_value=0.0, exclude_min=True),
                                   st.sampled_from([1.0, 255.0, 1e-30, 1e-45, F32_MAX, 1e300])),
       max_points=st.integers(1, 100))
@example(body=b"", point_dims=4, reflectance_scale=1.0, max_points=1)
@example(body=b"\x00" * 15, point_dims=4, reflectance_scale=1.0, max_points=10)
@example(body=np.full(40, np.nan, "<f4").tobytes(), point_dims=4, reflectance_scale=255.0,
         max_points=10)
@example(body=np.ones(20, "<f4").tobytes(), point_dims=5, reflectance_scale=1.0, max_points=4)
@example(body=np.ones(20, "<f4").tobytes(), point_dims=5, reflectance_scale=1.0, max_points=3)
def test_parser_refuses_with_a_4xx_or_returns_n_by_4_float32(body, point_dims, reflectance_scale,
                                                              max_points):
    row = 4 * point_dims
    try:
        with np.errstate(all="ignore"):  # a scale below float32's range divides by zero
            pts = parse_points(body, point_dims, reflectance_scale, max_points)
    except ClientError as e:
        assert e.status in (400, 413)
        assert isinstance(e.detail, str) and len(e.detail.split()) >= 4  # a sentence
        if len(body) % row:
            assert e.status == 400 and str(len(body)) in e.detail
        else:
            assert e.status == 413 and len(body) // row > max_points
        return
    assert len(body) % row == 0 and len(body) // row <= max_points
    n = len(body) // row
    assert pts.shape == (n, 4) and pts.dtype == np.float32
    raw = np.frombuffer(body, "<f4").reshape(n, point_dims)[:, :4]
    assert np.array_equal(pts[:, :3], raw[:, :3], equal_nan=True)
    with np.errstate(all="ignore"):
        want_r = raw[:, 3] / np.float32(reflectance_scale)
    assert np.array_equal(pts[:, 3], want_r, equal_nan=True)


def test_parser_a_million_points_of_five_columns():
    rng = np.random.default_rng(7)
    rows = rng.uniform(-50, 50, (1_000_000, 5)).astype("<f4")
    pts = parse_points(rows.tobytes(), 5, 255.0, 2_000_000)
    assert pts.shape == (1_000_000, 4) and pts.dtype == np.float32
    assert np.array_equal(pts[:, :3], rows[:, :3])
    assert np.array_equal(pts[:, 3], rows[:, 3] / np.float32(255.0))
    with pytest.raises(ClientError) as e:
        parse_points(rows.tobytes(), 5, 1.0, 999_999)
    assert e.value.status == 413


# ---- the voxelizer --------------------------------------------------------------------------

def reference_in_range(pts4: np.ndarray, cfg: Config) -> np.ndarray:
    """Rows inside [min, max) on x, y, z (the float32 value against the real border, compared in
    float64) with all 4 values finite."""
    p = pts4.astype(np.float64)
    ok = np.isfinite(p).all(axis=1)
    for axis, (lo, hi) in enumerate((cfg.x_range, cfg.y_range, cfg.z_range)):
        ok &= (p[:, axis] >= lo) & (p[:, axis] < hi)
    return ok


def reference_voxel(pts4: np.ndarray, cfg: Config) -> np.ndarray:
    """(M, 4) in-range points -> (M, 3) voxel indices (z, y, x) as documented: floor((coord -
    min) / size) in float32, clamped to the grid."""
    idx = []
    for axis, ((lo, _), size, n) in enumerate(zip((cfg.x_range, cfg.y_range, cfg.z_range),
                                                 cfg.voxel_size, cfg.grid_size)):
        f = (pts4[:, axis] - np.float32(lo)) * np.float32(1.0 / size)
        idx.append(np.minimum(np.floor(f).astype(np.int64), n - 1))
    return np.stack(idx[::-1], axis=1)


def check_voxels(points: np.ndarray, cfg: Config):
    vox = voxelize(points, cfg)
    t = cfg.max_points_per_voxel
    pts4 = np.asarray(points, dtype=np.float32)[:, :4]
    v = len(vox.coords)

    # Shapes and dtypes as documented.
    assert vox.point_features.shape == (v, t, 7) and vox.point_features.dtype == np.float32
    assert vox.num_points.shape == (v,) and vox.num_points.dtype == np.int32
    assert vox.coords.shape == (v, 3) and vox.coords.dtype == np.int32
    assert v <= cfg.max_voxels
    assert vox.voxels_before_cap >= v and (vox.voxels_before_cap > cfg.max_voxels or
                                           vox.voxels_before_cap == v)
    # Counts against NumPy references.
    assert vox.points_received == len(points)
    assert vox.points_nonfinite == int((~np.isfinite(pts4).all(axis=1)).sum())
    inside = reference_in_range(pts4, cfg)
    assert vox.points_kept == int(inside.sum())
    assert vox.points_out_of_range >= 0
    # Voxels: in the grid, sorted by linear index without repeats, 1..T points each.
    w, h, d = cfg.grid_size
    assert ((vox.coords >= 0) & (vox.coords < [d, h, w])).all()
    linear = (vox.coords[:, 0].astype(np.int64) * h + vox.coords[:, 1]) * w + vox.coords[:, 2]
    assert (np.diff(linear) > 0).all()
    assert ((vox.num_points >= 1) & (vox.num_points <= t)).all()
    # Features finite, pad slots all zero.
    assert np.isfinite(vox.point_features).all()
    slot = np.arange(t)[None, :]
    pad = slot >= vox.num_points[:, None]
    assert not vox.point_features[pad].any()

    # Per voxel, against the documented assignment of the in-range points.
    kept_pts = pts4[inside]
    groups = collections.defaultdict(list)
    for row, c in zip(kept_pts, map(tuple, reference_voxel(kept_pts, cfg))):
        groups[c].append(row.tobytes())
    assert len(groups) == vox.voxels_before_cap
    got = {tuple(c) for c in vox.coords.tolist()}
    assert got <= set(groups)
    kept_counts = []
    for i, c in enumerate(map(tuple, vox.coords.tolist())):
        n = int(vox.num_points[i])
        assert n == min(t, len(groups[c]))
        kept_counts.append(len(groups[c]))
        rows = vox.point_features[i, :n]
        # The kept x, y, z, r are input points of that voxel (as a multiset) ...
        have = collections.Counter(groups[c])
        for r in rows[:, :4]:
            key = r.tobytes()
            assert have[key] > 0
            have[key] -= 1
        # ... and the offsets are from the centroid of the kept points.
        centroid = rows[:, :3].astype(np.float64).mean(axis=0)
        tol = 1e-5 * (1 + np.abs(centroid).max())
        assert np.allclose(rows[:, 4:7], rows[:, :3] - centroid, rtol=0, atol=tol)
    # The cap keeps the densest voxels: none dropped has more points than one kept.
    dropped = [len(g) for c, g in groups.items() if c not in got]
    if dropped:
        assert max(dropped) <= min(kept_counts)
    return vox


def assert_same_voxels(a, b) -> None:
    assert np.array_equal(a.coords, b.coords)
    assert np.array_equal(a.num_points, b.num_points)
    assert np.array_equal(a.point_features, b.point_features)
    assert a.counts() == b.counts()


def _voxelizer_examples(f):
    for cloud in NAMED_CLOUDS:
        f = example(points=cloud, seed=0)(f)
    return f


@pytest.mark.parametrize("preset", list(CONFIGS))
@fuzz(100)
@given(points=clouds(), seed=st.integers(0, 2**32 - 1))
@_voxelizer_examples
def test_voxelizer_invariants_and_permutation_invariance(preset, points, seed):
    cfg = CONFIGS[preset]
    vox = check_voxels(points, cfg)
    # What the examples covered (shown by pytest --hypothesis-show-statistics).
    event("in range: " + ("none" if not vox.points_kept else
                          "1-9" if vox.points_kept < 10 else "10+"))
    event("non-finite rows" if vox.points_nonfinite else "all finite")
    event("T cut" if (vox.num_points == cfg.max_points_per_voxel).any() else "no T cut")
    event("voxel cap" if vox.voxels_before_cap > cfg.max_voxels else "no voxel cap")
    shuffled = points[np.random.default_rng(seed).permutation(len(points))]
    assert_same_voxels(vox, voxelize(shuffled, cfg))


@pytest.mark.parametrize("preset", ["paper", "fast"])
def test_voxelizer_named_cases_have_the_expected_counts(preset):
    cfg = CONFIGS[preset]
    t = cfg.max_points_per_voxel
    empty = check_voxels(NAMED_CLOUDS[0], cfg)
    assert len(empty.coords) == 0 and empty.points_received == 0
    one = check_voxels(NAMED_CLOUDS[1], cfg)
    assert len(one.coords) == 1 and one.num_points.tolist() == [1]
    nan = check_voxels(NAMED_CLOUDS[2], cfg)
    assert nan.points_nonfinite == 7 and len(nan.coords) == 0
    huge = check_voxels(NAMED_CLOUDS[4], cfg)
    assert huge.points_nonfinite == 0 and huge.points_kept == 0 and len(huge.coords) == 0
    dup = check_voxels(NAMED_CLOUDS[5], cfg)
    assert len(dup.coords) == 1 and dup.num_points.tolist() == [t]
    assert (dup.point_features[0, :, :4] == NAMED_CLOUDS[5][0]).all()
    assert not dup.point_features[0, :, 4:].any()
    cluster = check_voxels(NAMED_CLOUDS[6], cfg)
    assert len(cluster.coords) == 1 and cluster.num_points.tolist() == [t]
    borders = check_voxels(NAMED_CLOUDS[7], cfg)
    assert borders.points_kept == 0 and borders.points_nonfinite == 0
    corner = check_voxels(NAMED_CLOUDS[8], cfg)
    assert corner.points_kept == 1 and corner.coords.tolist() == [[0, 0, 0]]
    extra = check_voxels(NAMED_CLOUDS[9], cfg)
    assert extra.points_nonfinite == 0 and extra.points_kept == 3


def test_voxelizer_float64_beyond_float32_is_nonfinite():
    """Input is converted to float32 first: 1e39 becomes inf and is dropped as non-finite."""
    pts = np.array([[1e39, 0, 0, 0], [1.0, 1.0, -1.0, 1e300], [1.0, 1.0, -1.0, 0.5]])
    with np.errstate(over="ignore"):
        vox = voxelize(pts, CONFIGS["paper"])
    assert vox.points_nonfinite == 2 and vox.points_kept == 1 and len(vox.coords) == 1


@pytest.mark.parametrize("preset", ["paper", "fast"])
def test_voxelizer_a_million_points_in_range(preset):
    cfg = CONFIGS[preset]
    rng = np.random.default_rng(11)
    lo = [cfg.x_range[0], cfg.y_range[0], cfg.z_range[0]]
    hi = [cfg.x_range[1], cfg.y_range[1], cfg.z_range[1]]
    pts = np.c_[rng.uniform(lo, hi, (1_000_000, 3)), rng.uniform(0, 1, 1_000_000)]
    pts = pts.astype(np.float32)
    vox = voxelize(pts, cfg)
    t = cfg.max_points_per_voxel
    assert vox.points_kept == int(reference_in_range(pts, cfg).sum()) > 999_000
    assert vox.points_nonfinite == 0
    # A million uniform points fill far more voxels than the cap: exactly max_voxels survive.
    assert vox.voxels_before_cap > cfg.max_voxels and len(vox.coords) == cfg.max_voxels
    assert vox.point_features.shape == (cfg.max_voxels, t, 7)
    assert np.isfinite(vox.point_features).all()
    assert ((vox.num_points >= 1) & (vox.num_points <= t)).all()
    w, h, d = cfg.grid_size
    assert ((vox.coords >= 0) & (vox.coords < [d, h, w])).all()
    assert not vox.point_features[np.arange(t)[None, :] >= vox.num_points[:, None]].any()
    # Every kept point lies in its voxel's box (float32 rounding aside).
    valid = np.arange(t)[None, :] < vox.num_points[:, None]
    cell = np.broadcast_to(vox.coords[:, None, ::-1], (len(vox.coords), t, 3))[valid]
    xyz = vox.point_features[valid][:, :3].astype(np.float64)
    low = np.array(lo) + cell * np.array(cfg.voxel_size)
    assert ((xyz >= low - 1e-4) & (xyz <= low + np.array(cfg.voxel_size) + 1e-4)).all()


@pytest.mark.parametrize("preset", ["paper", "fast"])
def test_voxelizer_a_million_points_in_one_voxel(preset):
    cfg = CONFIGS[preset]
    t = cfg.max_points_per_voxel
    pts = one_voxel_cloud(1_000_000, seed=3)
    vox = voxelize(pts, cfg)
    assert vox.points_kept == 1_000_000 and vox.voxels_before_cap == 1
    assert len(vox.coords) == 1 and vox.num_points.tolist() == [t]
    assert vox.coords.tolist() == reference_voxel(pts[:1], cfg).tolist()
    rows = vox.point_features[0]
    assert np.isfinite(rows).all()
    # T distinct input points, and the offsets are from their centroid.
    assert len({r.tobytes() for r in rows[:, :4]}) == t
    assert np.isin(rows[:, 0], pts[:, 0]).all()
    assert np.allclose(rows[:, 4:7], rows[:, :3] - rows[:, :3].astype(np.float64).mean(0),
                       atol=1e-4)


# ---- NMS and the selection of detections ----------------------------------------------------

SIZE = st.one_of(st.floats(0.1, 6.0), st.sampled_from([0.0, 1e-6, 1e-3, 1e3, 1e6, 1e30]))
YAW = st.one_of(st.floats(-4.0, 4.0),
                st.sampled_from([0.0, math.pi, -math.pi, math.pi / 2, 2 * math.pi, 1e6, -1e6,
                                 1e15, -1e300]))
CENTRE = st.one_of(st.floats(-6.0, 6.0), st.sampled_from([0.0, 1e6, -1e30]))
NONFINITE = st.sampled_from([NAN, INF, -INF])


@st.composite
def box_sets(draw, max_n: int = 30, nonfinite: bool = False) -> np.ndarray:
    """(N, 7) LiDAR boxes x, y, z, l, w, h, yaw, crowded into a small area so they overlap;
    with duplicates, and (if asked) NaN/Inf sprinkled in."""
    n = draw(st.integers(0, max_n))
    boxes = np.array([[draw(CENTRE), draw(CENTRE), draw(st.floats(-3, 1)), draw(SIZE), draw(SIZE),
                       draw(SIZE), draw(YAW)] for _ in range(n)], dtype=np.float64).reshape(n, 7)
    if n and draw(st.booleans()):
        boxes = np.concatenate([boxes, boxes[draw(st.lists(st.integers(0, n - 1), max_size=10))]])
    if nonfinite and len(boxes):
        hits = draw(st.lists(st.tuples(st.integers(0, len(boxes) - 1), st.integers(0, 6),
                                       NONFINITE), max_size=6))
        for i, j, v in hits:
            boxes[i, j] = v
    return boxes


def check_nms(boxes: np.ndarray, scores: np.ndarray, thr: float) -> np.ndarray:
    with np.errstate(all="ignore"):  # Inf sizes give NaN corners; they overlap nothing
        kept = rotated_nms(boxes, scores, thr)
        order = np.argsort(-scores, kind="stable")
        rank = np.empty(len(order), dtype=np.int64)
        rank[order] = np.arange(len(order))
        iou = bev_iou_lidar(boxes, boxes)
    assert kept.dtype.kind == "i" and kept.ndim == 1
    assert len(np.unique(kept)) == len(kept)
    assert ((kept >= 0) & (kept < len(boxes))).all()
    # By descending score; among equal scores, by input position (a stable order).
    assert (np.diff(rank[kept]) > 0).all()
    # No two kept boxes overlap above the threshold ...
    # (kept is in rank order; the IoU is taken as the NMS takes it, of the higher-ranked box
    # with the lower, so that a last-bit asymmetry of the clipping cannot matter.)
    assert (np.triu(iou[np.ix_(kept, kept)], 1) <= thr).all()
    # ... and every suppressed box overlaps a kept box that ranks above it (greedy NMS).
    kept_set = set(kept.tolist())
    for j in range(len(boxes)):
        if j not in kept_set:
            above = kept[rank[kept] < rank[j]]
            assert len(above) and (iou[above, j] > thr).any(), j
    return kept


@fuzz(150)
@given(boxes=box_sets(nonfinite=True), data=st.data(),
       thr=st.one_of(st.floats(0.01, 1.0), st.sampled_from([1e-9, 0.5, 1.0])))
def test_rotated_nms_invariants(boxes, data, thr):
    scores = data.draw(arrays(np.float64, len(boxes),
                              elements=st.one_of(st.floats(0, 1), st.sampled_from([0.5, 1.0]))))
    check_nms(boxes, scores, thr)


# Identical boxes have an IoU of 1 only as far as float64 can tell: model.iou's shoelace sums
# products of absolute coordinates, so a millimetre box a kilometre away, or an aspect ratio past
# about 1e9, loses the area to cancellation (IoU 0 for two identical 1 mm boxes at x = 1e6).
# The exact-one-survivor property is checked where LiDAR boxes live: centres within 100 m.
NEAR = st.one_of(st.floats(-100.0, 100.0), st.sampled_from([0.0, 70.4, -40.0]))
FINITE_SIZE = st.one_of(st.floats(1e-3, 1e3), st.sampled_from([1e-3, 1e6]))


@fuzz(80)
@given(box=st.tuples(NEAR, NEAR, st.floats(-3, 1), FINITE_SIZE, FINITE_SIZE, st.floats(0, 3), YAW),
       scores=st.lists(st.floats(0, 1), min_size=1, max_size=25), thr=st.floats(0.01, 0.95))
@example(box=(5.0, 1.0, -1.0, 4.0, 1.6, 1.5, 0.3), scores=[0.2, 0.9, 0.5, 0.9], thr=0.5)
@example(box=(70.4, -40.0, 0.0, 1e-3, 1e6, 1.0, 1e15), scores=[0.0, 0.0], thr=0.95)
@example(box=(0.0, 0.0, 0.0, 1e6, 1e6, 1.0, -math.pi), scores=[1.0] * 25, thr=0.01)
def test_rotated_nms_identical_boxes_keep_exactly_the_best(box, scores, thr):
    boxes = np.array([box] * len(scores), dtype=np.float64)
    scores = np.array(scores)
    kept = check_nms(boxes, scores, thr)
    assert kept.tolist() == [int(np.argmax(scores))]  # argmax: the first of the best


@fuzz(120)
@given(boxes=box_sets(max_n=40, nonfinite=True), data=st.data(),
       score_threshold=st.floats(0.0, 1.0), nms_iou=st.floats(0.01, 1.0),
       max_detections=st.one_of(st.none(), st.integers(1, 50)),
       classes=st.one_of(st.none(), st.lists(st.integers(0, 2), min_size=1, max_size=3,
                                             unique=True)))
def test_select_detections_invariants(boxes, data, score_threshold, nms_iou, max_detections,
                                      classes):
    n, k = len(boxes), 3
    prob = st.one_of(st.floats(0, 1), st.sampled_from([0.0, 1.0, NAN]))
    objectness = data.draw(arrays(np.float64, n, elements=prob))
    probs = data.draw(arrays(np.float64, (n, k), elements=prob))
    cls_arr = None if classes is None else np.array(classes)
    with np.errstate(all="ignore"):
        det = select_detections(boxes, objectness, probs, score_threshold, nms_iou,
                                max_detections=max_detections, classes=cls_arr)
    d = len(det)
    assert det.boxes.shape == (d, 7) and det.scores.shape == (d,) and det.classes.shape == (d,)
    assert np.isfinite(det.boxes).all() and np.isfinite(det.scores).all()
    assert (det.scores >= score_threshold).all() and (np.diff(det.scores) <= 0).all()
    assert ((det.classes >= 0) & (det.classes < k)).all()
    if cls_arr is not None:
        assert np.isin(det.classes, cls_arr).all()
    if max_detections is not None:
        assert d <= max_detections
    # Each detection is one candidate, of its class and score; no candidate twice.
    cls = probs.argmax(axis=1)
    score = objectness * probs[np.arange(n), cls]
    used = set()
    for b, s, c in zip(det.boxes, det.scores, det.classes):
        match = [i for i in np.flatnonzero((boxes == b).all(axis=1))
                 if cls[i] == c and score[i] == s and i not in used]
        assert match
        used.add(match[0])
    # No two detections of one class overlap above nms_iou.
    for c in np.unique(det.classes):
        same = det.boxes[det.classes == c]
        assert (np.triu(bev_iou_lidar(same, same), 1) <= nms_iou).all()
    if max_detections is None:
        # Greedy per class: every finite candidate above the threshold that is not a detection
        # overlaps a detection of its class (so none is lost for nothing).
        cand = np.flatnonzero((score >= score_threshold) & np.isfinite(boxes).all(axis=1)
                              & (np.isin(cls, cls_arr) if cls_arr is not None else True))
        assert len(used) <= len(cand)
        for i in set(cand.tolist()) - used:
            same = det.boxes[det.classes == cls[i]]
            assert len(same) and (bev_iou_lidar(same, boxes[i:i + 1]) > nms_iou).any()


@fuzz(40)
@given(box=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-3, 1),
                     st.floats(0.01, 100), st.floats(0.01, 100), st.floats(0.01, 10), YAW),
       labels=st.lists(st.integers(0, 2), min_size=1, max_size=30),
       nms_iou=st.floats(0.01, 0.95))
def test_select_detections_identical_boxes_one_per_class(box, labels, nms_iou):
    n = len(labels)
    boxes = np.array([box] * n)
    probs = np.eye(3)[labels]
    objectness = np.linspace(0.5, 1.0, n)
    det = select_detections(boxes, objectness, probs, 0.1, nms_iou)
    assert sorted(det.classes.tolist()) == sorted(set(labels))
    for c in set(labels):  # the best of each class survives
        best = max(objectness[i] for i in range(n) if labels[i] == c)
        assert det.scores[det.classes == c].tolist() == [best]


def test_select_detections_drops_every_nonfinite_box():
    rng = np.random.default_rng(5)
    boxes = np.c_[rng.uniform(0, 60, (200, 2)), rng.uniform(-2, 0, 200), rng.uniform(1, 4, 200),
                  rng.uniform(1, 2, 200), rng.uniform(1, 2, 200), rng.uniform(-3, 3, 200)]
    bad = rng.choice(200, 80, replace=False)
    boxes[bad, rng.integers(0, 7, 80)] = rng.choice([NAN, INF, -INF], 80)
    objectness = np.ones(200)
    probs = np.tile([1.0, 0.0, 0.0], (200, 1))
    with np.errstate(all="ignore"):
        det = select_detections(boxes, objectness, probs, 0.5, 1.0)
    # nms_iou 1.0: nothing is suppressed, so exactly the 120 finite boxes come out.
    assert len(det) == 120 and np.isfinite(det.boxes).all()


# ---- the whole pipeline, in-process ---------------------------------------------------------

@pytest.fixture(scope="module")
def pipeline() -> Pipeline:
    return Pipeline(provider="cpu")


@st.composite
def pipeline_clouds(draw) -> np.ndarray:
    """Clouds for the served model: fuzzed small ones, or a few thousand points spread over the
    range (so the graphs run on many voxels) with some of them broken."""
    if draw(st.booleans()):
        return draw(clouds(max_n=300))[:, :4]
    n = draw(st.integers(1, 4000))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform([0, -40, -3], [70.4, 40, 1], (n, 3)), rng.uniform(0, 1, n)]
    pts = pts.astype(np.float32)
    broken = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, 3),
                                     st.sampled_from(SPECIAL)), max_size=20))
    for i, j, v in broken:
        pts[i, j] = v
    return pts


@fuzz(15)
@given(points=pipeline_clouds(), score_threshold=st.floats(0.0, 1.0),
       nms_iou=st.floats(0.01, 1.0))
@example(points=NAMED_CLOUDS[0], score_threshold=0.0, nms_iou=0.5)
@example(points=NAMED_CLOUDS[2][:, :4], score_threshold=0.0, nms_iou=0.5)
@example(points=one_voxel_cloud(5000), score_threshold=0.0, nms_iou=0.5)
@example(points=NAMED_CLOUDS[4], score_threshold=0.0, nms_iou=1.0)
def test_pipeline_never_raises_and_answers_finite_boxes(pipeline, points, score_threshold,
                                                        nms_iou):
    with np.errstate(all="ignore"):
        result = pipeline.detect(points, score_threshold, nms_iou)
    det, vox = result.detections, result.voxels
    assert vox.points_received == len(points)
    assert vox.points_nonfinite == int((~np.isfinite(points[:, :4]).all(axis=1)).sum())
    assert det.boxes.shape == (len(det), 7)
    assert np.isfinite(det.boxes).all() and np.isfinite(det.scores).all()
    assert ((det.scores >= score_threshold) & (det.scores <= 1.0)).all()
    assert ((det.classes >= 0) & (det.classes < len(pipeline.config.classes))).all()
    if len(vox.coords) == 0:
        assert len(det) == 0
    assert all(math.isfinite(v) and v >= 0 for v in result.timings_ms.values())
