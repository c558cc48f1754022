"""Point cloud -> voxels: the one voxelizer that training and serving share (NumPy only).

`voxelize(points, config)` crops a LiDAR cloud to the config's range, groups the points by voxel,
keeps at most T = `config.max_points_per_voxel` of them per voxel, caps the number of voxels at
`config.max_voxels` and computes the 7 point features of docs/design.md §2. There is no Python loop
over points or voxels: everything is whole-array NumPy on one thread.

Policies (docs/voxelizer.md gives the reasons):

- Columns. Only the first 4 columns (x, y, z, reflectance) are read; extra columns (a ring index,
  a timestamp) are ignored, even if they hold NaN. Input is converted to float32 first.
- Non-finite points. A point with NaN or +-Inf in any of its 4 columns is dropped before anything
  else and counted in `points_nonfinite`; it never reaches a voxel, a count or a centroid.
- Range. Each axis is the half-open interval [min, max), compared exactly between the float32
  coordinate and the real border: a point at x = 0 is inside, a point at x = 70.4 is outside
  (float32(70.4) is slightly above 70.4, and anything at or above the border is out). The voxel
  index is floor((coord - min) / size) evaluated in float32 and clamped to the grid, so a point
  just below max lands in the last voxel. A point within float32 rounding of an *inner* border
  lands on one side of it, always the same side for the same value; for KITTI's millimetre
  coordinates that sit on a decimal border this is the voxel above, 99.6 % of the time.
- Sampling beyond T. Every point gets a pseudo-random key: a seeded hash (`config.seed`) of the
  bit pattern of its 4 values. A voxel keeps its T points with the smallest keys, stored in slots
  in key order. The key depends on the point, not on its place in the array, so permuting the
  input gives bit-identical voxels, features and slot order; a different seed draws a different,
  equally uniform sample. Bit-identical duplicates share a key and so sit side by side.
- Voxel cap. When a cloud fills more than `config.max_voxels` voxels, the voxels with the most
  points are kept (counted before the T cut: a dense voxel is a surface, a one-point voxel is
  mostly spray, dust or far background); ties, which are common among sparse voxels, are broken
  by a seeded hash of the voxel index, so the voxels dropped are spread evenly over the scene
  instead of always being the top layers or one side of the grid.
- Output order. Voxels are sorted by their linear index (z, y, x): deterministic and the same for
  any order of the input points.
- Features. Per kept point: x, y, z, r and x - vx, y - vy, z - vz, the offsets from the centroid
  of the points kept in that voxel (after sampling), one row per kept point (`Voxels.points`);
  in the padded form (`Voxels.point_features`) slots past `num_points` are all zero.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from yolo3d.model.config import Config

# Points per row of the range test: the comparison runs over rows of this many points so that
# NumPy's inner loop is long and vectorised instead of 4 values long.
_BLOCK = 4096
# A sort key packs voxel index | hash | point index into 64 bits; below this many hash bits the
# ties between distinct points would be frequent enough that the exact (slower) order is used.
_MIN_HASH_BITS = 16
_U64 = (1 << 64) - 1
# One output row, x, y, z, r, x - vx, y - vy, z - vz, as a single item.
_ROW = np.dtype((np.void, 7 * 4))


@dataclass(frozen=True, eq=False)
class Voxels:
    """The voxels of one cloud, and what happened to its points.

    points (P, 7) float32: the features of every point that got a slot, x, y, z, r, x - vx,
    y - vy, z - vz, grouped by voxel in slot order (voxel 0's num_points[0] points, then voxel
    1's, ...); voxel_of (P,) int64, the voxel of each row (non-decreasing); num_points (V,)
    int32 in 1..T, summing to P; coords (V, 3) int32 voxel indices (z, y, x), sorted by linear
    index z * H * W + y * W + x. The VFE graph reads points, voxel_of and num_points as they
    are; `point_features` is the padded (V, T, 7) form the torch model trains on.

    Of the points: `points_kept` are the finite ones inside the range (the service's
    `points.kept`); `points_in_voxels` are those of them that got a slot, after the T cut and
    the voxel cap.
    """

    points: np.ndarray
    voxel_of: np.ndarray
    num_points: np.ndarray
    coords: np.ndarray
    slots_per_voxel: int  # T
    points_received: int  # rows of the input
    points_nonfinite: int  # dropped: NaN or Inf in x, y, z or r
    points_kept: int  # finite and inside the range
    voxels_before_cap: int  # non-empty voxels before max_voxels applied

    @property
    def point_features(self) -> np.ndarray:
        """(V, T, 7) float32: `points` in their voxels' slots, zero past num_points. Built anew
        on each access (the service never asks for it; a training batch asks once)."""
        return _padded(self.points, self.num_points, self.slots_per_voxel)

    @property
    def num_voxels(self) -> int:
        return len(self.num_points)

    @property
    def points_out_of_range(self) -> int:
        return self.points_received - self.points_nonfinite - self.points_kept

    @property
    def points_in_voxels(self) -> int:
        """Points that made it into a slot (after the T cut and the voxel cap)."""
        return int(self.num_points.sum())

    def counts(self) -> dict[str, int]:
        """The numbers a caller reports (a server log line, a training statistic), each under
        its attribute's name."""
        return {
            "points_received": self.points_received,
            "points_nonfinite": self.points_nonfinite,
            "points_out_of_range": self.points_out_of_range,
            "points_kept": self.points_kept,
            "points_in_voxels": self.points_in_voxels,
            "voxels_before_cap": self.voxels_before_cap,
            "voxels": self.num_voxels,
        }


def voxelize(points: np.ndarray, config: Config) -> Voxels:
    """points (N, >=4) x, y, z, r (LiDAR frame; extra columns ignored) -> Voxels.

    Output shapes: points (P, 7) float32 and voxel_of (P,) int64, num_points (V,) int32,
    coords (V, 3) int32 (z, y, x) with V <= config.max_voxels and P <= V * T, T =
    config.max_points_per_voxel (Voxels says how they relate). The same cloud, in any row
    order, gives bit-identical output. Raises ValueError for anything but a 2-D numeric array
    with at least 4 columns.
    """
    pts = _as_points(points)
    t = config.max_points_per_voxel
    n = len(pts)
    nonfinite = _count_nonfinite(pts)

    lo, hi = _range_bounds(config)
    # A 16-byte complex item is one whole point: gathers and compactions move points as units.
    inside = points_as_items(pts)[rows_in_range(pts, lo, hi)]
    m = len(inside)
    if m == 0:
        return _empty(t, n, nonfinite)

    key = _voxel_key(inside, config)
    order, key_sorted = _canonical_order(inside, key, config)
    first = np.empty(m, dtype=bool)
    first[0] = True
    np.not_equal(key_sorted[1:], key_sorted[:-1], out=first[1:])
    starts = np.flatnonzero(first)
    del first
    counts = np.empty_like(starts)
    np.subtract(starts[1:], starts[:-1], out=counts[:-1])
    counts[-1] = m - starts[-1]
    nv_all = len(starts)

    # A point is among the first T of its voxel iff the point T places before it (in the sorted
    # order) belongs to another voxel.
    keep = np.ones(m, dtype=bool)
    keep[t:] = key_sorted[t:] != key_sorted[:-t]
    key_voxel = key_sorted[starts]
    if nv_all > config.max_voxels:
        chosen = _cap(counts, key_voxel, config)
        chosen_mask = np.zeros(nv_all, dtype=bool)
        chosen_mask[chosen] = True
        keep &= np.repeat(chosen_mask, counts)
        counts = counts[chosen]
        key_voxel = key_voxel[chosen]
    kept = inside[order[keep]]
    num = np.minimum(counts, t)
    coords = _coords(key_voxel, config)
    # Freed before the features allocate the output: a smaller peak lets the allocator reuse
    # the same pages frame after frame instead of returning them and faulting them back in.
    del inside, key, order, key_sorted, keep, starts
    rows, voxel_of = _features(kept, num)
    return Voxels(
        points=rows,
        voxel_of=voxel_of,
        num_points=num.astype(np.int32),
        coords=coords,
        slots_per_voxel=t,
        points_received=n,
        points_nonfinite=nonfinite,
        points_kept=m,
        voxels_before_cap=nv_all,
    )


def point_rows(voxels4: np.ndarray, num_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Padded points (V, T, 4) x, y, z, r + num_points (V,) -> (rows (P, 7) float32, the 7
    features of each point in a slot, grouped by voxel; voxel_of (P,) int64): the form of
    Voxels.points and Voxels.voxel_of.

    Slots at and past num_points[v] are ignored (they may hold anything). This is the feature
    step of `voxelize`, exposed for voxels grouped elsewhere (the benchmark applies it to
    spconv's and a compiled voxelizer's output to compare like with like).
    """
    voxels4 = np.ascontiguousarray(voxels4, dtype=np.float32)
    if voxels4.ndim != 3 or voxels4.shape[2] != 4:
        raise ValueError(f"voxels4 must be (V, T, 4), got {voxels4.shape}")
    v, t, _ = voxels4.shape
    num = np.asarray(num_points).astype(np.int64)
    if num.shape != (v,) or (v and (num.min() < 1 or num.max() > t)):
        raise ValueError(f"num_points must be ({v},) with values in 1..{t}")
    kept = voxels4.reshape(-1).view(np.complex128)[_slot_mask(num, t)]
    return _features(kept, num)


def point_features(voxels4: np.ndarray, num_points: np.ndarray) -> np.ndarray:
    """Padded points (V, T, 4) x, y, z, r + num_points (V,) -> the 7 features (V, T, 7) float32,
    as point_rows computes them, in their slots; zero past num_points."""
    rows, _ = point_rows(voxels4, num_points)
    return _padded(rows, num_points, voxels4.shape[1])


# ---- stages ------------------------------------------------------------------------------

def _as_points(points: np.ndarray) -> np.ndarray:
    """Any (N, >=4) numeric array -> (N, 4) float32, C-contiguous (a view when already so)."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 4:
        raise ValueError(
            f"points must be a 2-D array (N, >=4) of x, y, z, reflectance[, extra columns], "
            f"got shape {arr.shape}"
        )
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"points must be numeric, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr[:, :4], dtype=np.float32)


def _count_nonfinite(pts: np.ndarray) -> int:
    """Rows of (N, 4) float32 with a NaN or Inf. min and max propagate NaN and reach +-Inf, so two
    fast reductions clear the usual all-finite cloud; only a bad cloud pays for the row count."""
    if not len(pts):
        return 0
    flat = pts.reshape(-1)
    if np.isfinite(flat.min()) and np.isfinite(flat.max()):
        return 0
    return len(pts) - int(np.count_nonzero(np.isfinite(pts).all(axis=1)))


def points_as_items(pts: np.ndarray) -> np.ndarray:
    """(N, 4) float32 C-contiguous -> (N,) complex128 view, one item per point (no copy): a
    gather or a compaction then moves whole points (also the ground fit's)."""
    return pts.reshape(-1).view(np.complex128)


def items_as_points(items: np.ndarray) -> np.ndarray:
    """(M,) complex128 items -> (M, 4) float32 points (a view): points_as_items undone."""
    return items.view(np.float32).reshape(-1, 4)


def _f32_at_or_above(v: float) -> np.float32:
    """The smallest float32 >= v: a float32 x satisfies x >= v (or x < v) exactly when it
    satisfies it against this value, whatever rounding float32(v) does."""
    f = np.float32(v)
    if float(f) < v:
        f = np.nextafter(f, np.float32(np.inf))
    return f


def _range_bounds(config: Config) -> tuple[np.ndarray, np.ndarray]:
    """Per-column float32 bounds (4,): a point is kept iff lo <= p < hi in every column. The
    reflectance column gets (-max float, +inf), which only NaN and +-Inf fail."""
    lo = [_f32_at_or_above(r[0]) for r in (config.x_range, config.y_range, config.z_range)]
    hi = [_f32_at_or_above(r[1]) for r in (config.x_range, config.y_range, config.z_range)]
    big = np.finfo(np.float32).max
    return (np.array(lo + [-big], dtype=np.float32), np.array(hi + [np.inf], dtype=np.float32))


def _columnwise(ufunc, a: np.ndarray, col: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out = ufunc(a, col) for a (n, 4) array and a per-column (4,) vector. It runs over rows of
    _BLOCK points against the vector tiled _BLOCK times, so NumPy's inner loop is long and
    vectorised instead of 4 values long; the last n % _BLOCK points use the start of the same
    tiled vector."""
    n = len(a)
    n_main = n - n % _BLOCK
    tiled = np.tile(col, _BLOCK)
    if n_main:
        ufunc(a[:n_main].reshape(-1, 4 * _BLOCK), tiled, out=out[:n_main].reshape(-1, 4 * _BLOCK))
    if n_main < n:
        ufunc(a[n_main:].reshape(-1), tiled[: 4 * (n - n_main)], out=out[n_main:].reshape(-1))
    return out


def rows_in_range(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """pts (N, 4) float32 C-contiguous, lo, hi (4,) float32 -> (N,) bool: lo <= p < hi in
    every column (NaN fails every test). Also the ground fit's (model/ground.py)."""
    ok = _columnwise(np.greater_equal, pts, lo, np.empty(pts.shape, dtype=bool))
    ok &= _columnwise(np.less, pts, hi, np.empty(pts.shape, dtype=bool))
    # Four True bytes side by side read as one uint32 0x01010101: one compare per point.
    return ok.reshape(-1).view(np.uint32) == 0x01010101


def _axis_bits(config: Config) -> tuple[int, int, int]:
    """Bits of the x, y, z voxel indices in a voxel key."""
    return tuple(max(1, (n - 1).bit_length()) for n in config.grid_size)


def _voxel_key(items: np.ndarray, config: Config) -> np.ndarray:
    """(M,) in-range points -> (M,) voxel keys z << (bx + by) | y << bx | x (int32 or int64).

    Bit fields instead of z * H * W + y * W + x: the same (z, y, x) order, and coordinates come
    back with shifts and masks instead of divisions."""
    bits = _axis_bits(config)
    dtype = np.int32 if sum(bits) <= 31 else np.int64
    p = items_as_points(items)
    key = None
    shift = 0
    for axis, (rng, size, n) in enumerate(
        zip((config.x_range, config.y_range, config.z_range), config.voxel_size, config.grid_size)
    ):
        inv = np.float32(1.0 / size)
        if rng[0]:
            f = p[:, axis] - np.float32(rng[0])
            f *= inv
        else:
            f = p[:, axis] * inv  # x - 0 is x: one pass less, the same numbers
        # Just below max, (coord - min) / size can round up to n; rare enough to test first.
        if f.max() >= n:
            np.minimum(f, n - 1, out=f)
        i = f.astype(dtype)
        if key is None:
            key = i
        else:
            i <<= shift
            key |= i
        shift += bits[axis]
    return key


def _coords(key: np.ndarray, config: Config) -> np.ndarray:
    """(V,) voxel keys -> (V, 3) int32 voxel indices (z, y, x)."""
    bx, by, _ = _axis_bits(config)
    coords = np.empty((len(key), 3), dtype=np.int32)
    if sum(_axis_bits(config)) <= 31:
        key = key.astype(np.int32)  # narrower shifts, and no casts on the way out
    np.right_shift(key, bx + by, out=coords[:, 0], casting="unsafe")
    np.right_shift(key, bx, out=coords[:, 1], casting="unsafe")
    coords[:, 1] &= (1 << by) - 1
    np.bitwise_and(key, (1 << bx) - 1, out=coords[:, 2], casting="unsafe")
    return coords


def _seed_word(seed: int, salt: int) -> int:
    """A 64-bit word from the config seed (splitmix64), different per use (salt)."""
    z = (seed * 0x9E3779B97F4A7C15 + salt) & _U64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _U64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _U64
    return z ^ (z >> 31)


def _point_hash(items: np.ndarray, seed: int) -> np.ndarray:
    """(M,) points -> (M,) uint64, a seeded multiply-xor-multiply hash of each point's 16 bytes.
    Only its high bits are used: a product's high bits depend on every bit of its operands."""
    words = items.view(np.uint64).reshape(-1, 2)
    h = words[:, 0] ^ np.uint64(_seed_word(seed, 1))
    h *= np.uint64(0x9E3779B97F4A7C15)
    h ^= words[:, 1]
    h *= np.uint64(_seed_word(seed, 2) | 1)
    return h


def _canonical_order(items: np.ndarray, voxel: np.ndarray, config: Config):
    """Sort the points by (voxel key, hash). -> order (M,) intp, voxel[order] (M,) int64.

    The fast path sorts one uint64 per point: voxel key in the high bits, the hash's high bits
    in the middle, the point's position in the low bits (the payload that gives the order). Two
    distinct points of one voxel whose truncated hashes tie would then be ordered by position;
    such ties are found and only those points are ordered again as the exact path orders them
    (by the full hash, then by the point's bits), so the order never depends on the input
    order. The exact path (a lexsort of every point) remains for keys too wide to leave
    _MIN_HASH_BITS of hash.
    """
    m = len(voxel)
    key_bits = sum(_axis_bits(config))
    idx_bits = max(1, (m - 1).bit_length())
    hash_bits = 64 - key_bits - idx_bits
    h = _point_hash(items, config.seed)
    if hash_bits >= _MIN_HASH_BITS:
        key = np.arange(m, dtype=np.uint64)
        h >>= np.uint64(key_bits + idx_bits)
        h <<= np.uint64(idx_bits)
        key |= h
        del h
        high = voxel.astype(np.uint64)
        high <<= np.uint64(64 - key_bits)
        key |= high
        del high
        key.sort()
        order = (key & np.uint64((1 << idx_bits) - 1)).view(np.int64)
        key >>= np.uint64(idx_bits)
        tie = np.flatnonzero(key[1:] == key[:-1])
        if len(tie) and not _same_points(items, order[tie], order[tie + 1]):
            _break_ties(items, order, key, tie, config.seed)
        key >>= np.uint64(hash_bits)
        return order, key.view(np.int64)
    words = items.view(np.uint64).reshape(-1, 2)
    order = np.lexsort((words[:, 1], words[:, 0], h, voxel))
    return order, voxel[order].astype(np.int64)


def _break_ties(items: np.ndarray, order: np.ndarray, key: np.ndarray, tie: np.ndarray,
                seed: int) -> None:
    """Reorder, in place, the runs of `order` (M,) whose sort `key` (M,) (voxel | truncated
    hash) ties at positions tie, tie + 1 by what the exact path sorts by after them: the full
    hash, then the point's bits. Only the tied points are touched (a few, even in a 2M-point
    cloud, where sorting all of them again took most of a second)."""
    in_run = np.zeros(len(key), dtype=bool)
    in_run[tie] = True
    in_run[tie + 1] = True
    pos = np.flatnonzero(in_run)
    tied = order[pos]
    words = items[tied].view(np.uint64).reshape(-1, 2)
    # key[pos] is ascending and equal within a run: the runs keep their places.
    perm = np.lexsort((words[:, 1], words[:, 0], _point_hash(items[tied], seed), key[pos]))
    order[pos] = tied[perm]


def _same_points(items: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether points a and b are bit-identical, pairwise (then their order cannot matter)."""
    wa = items[a].view(np.uint64)
    wb = items[b].view(np.uint64)
    return bool(np.array_equal(wa, wb))


def _cap(counts: np.ndarray, key_voxel: np.ndarray, config: Config) -> np.ndarray:
    """Which voxels survive max_voxels: (nv,) point counts and voxel keys (sorted) -> the indices
    of the max_voxels voxels with the most points, ties broken by a seeded hash of the voxel key
    (then by position), ascending so the output stays sorted."""
    nv = len(counts)
    h = key_voxel.astype(np.uint64) ^ np.uint64(_seed_word(config.seed, 3))
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(31)
    h *= np.uint64(0x94D049BB133111EB)
    count_bits = max(1, int(counts.max()).bit_length())
    pos_bits = max(1, (nv - 1).bit_length())
    hash_bits = 64 - count_bits - pos_bits
    if hash_bits >= _MIN_HASH_BITS:
        # One uint64 per voxel, unique thanks to the position in the low bits.
        score = counts.astype(np.uint64) << np.uint64(64 - count_bits)
        score |= (h >> np.uint64(count_bits + pos_bits)) << np.uint64(pos_bits)
        score |= np.arange(nv, dtype=np.uint64)
        best = np.argpartition(score, nv - config.max_voxels)[nv - config.max_voxels:]
    else:
        best = np.lexsort((np.arange(nv), h, counts))[nv - config.max_voxels:]
    best.sort()
    return best


def _slot_mask(num: np.ndarray, t: int) -> np.ndarray:
    """num (V,) in 0..T -> (V * T,) bool: slot s of voxel v holds a point iff s < num[v]."""
    table = np.arange(t)[None, :] < np.arange(t + 1)[:, None]  # row n marks the first n slots
    return np.take(table, num, axis=0).reshape(-1)


def _features(kept: np.ndarray, num: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kept points (K,) as items, grouped by voxel in slot order, num (V,) with sum K ->
    (rows (K, 7) float32, the 7 features of each point; voxel_of (K,) int64).

    Few and small temporaries: fresh pages cost more here than arithmetic.
    """
    v = len(num)
    k = len(kept)
    # The output first, below the temporaries: freeing those at the end then leaves a free
    # block the allocator keeps for the next frame rather than returning it to the system.
    rows = np.empty(k * 7 + 1, dtype=np.float32)
    pts = items_as_points(kept)
    voxel_of = np.repeat(np.arange(v, dtype=np.int64), num)
    # bincount sums in float64, each voxel's points in slot order.
    centroid = np.zeros((v, 4), dtype=np.float32)
    for axis in range(3):
        centroid[:, axis] = np.bincount(voxel_of, pts[:, axis], v) / num
    offsets = np.take(centroid.reshape(-1).view(np.complex128), voxel_of)
    off = offsets.view(np.float32)
    np.subtract(pts.reshape(-1), off, out=off)

    # Each 7-float row is written as two 16-byte items: floats 4..7 from [x - vx, y - vy,
    # z - vz, *], whose last float spills into the next row (or the spare float at the end),
    # then floats 0..3 from [x, y, z, r], which overwrite the spill.
    np.ndarray((k,), np.complex128, rows, offset=16, strides=(28,))[...] = offsets
    del offsets, off
    np.ndarray((k,), np.complex128, rows, offset=0, strides=(28,))[...] = kept
    return rows[:-1].reshape(k, 7), voxel_of


def _padded(rows: np.ndarray, num: np.ndarray, t: int) -> np.ndarray:
    """rows (K, 7) float32 grouped by voxel in slot order, num (V,) with sum K -> (V, T, 7)
    float32, zero past num."""
    out = np.empty((len(num), t, 7), dtype=np.float32)
    valid = _slot_mask(np.asarray(num, dtype=np.int64), t)
    # A 28-byte void item is one whole row: the assignment copies the points of a voxel as one
    # run, into zeros (a memset is cheaper than gathering a zero row into every pad slot).
    out.reshape(-1).view(np.uint8).fill(0)  # a byte fill is a memset; a float32 fill is not
    rows = np.ascontiguousarray(rows, dtype=np.float32)
    out.reshape(-1).view(_ROW)[valid] = rows.view(_ROW).reshape(-1)
    return out


def _empty(t: int, received: int, nonfinite: int) -> Voxels:
    return Voxels(
        points=np.zeros((0, 7), dtype=np.float32),
        voxel_of=np.zeros(0, dtype=np.int64),
        num_points=np.zeros(0, dtype=np.int32),
        coords=np.zeros((0, 3), dtype=np.int32),
        slots_per_voxel=t,
        points_received=received,
        points_nonfinite=nonfinite,
        points_kept=0,
        voxels_before_cap=0,
    )
