"""A compiled, SECOND-style voxelizer in numba: a yardstick for benchmarks/bench_voxelize.py only.

`make_numba_voxelizer(config)` returns `fn(points (N, 4) float32) -> (voxels4 (V, T, 4) float32,
coords (V, 3) int32 (z, y, x), num_points (V,) int32)`, the classic single pass of the SECOND
family of detectors, written here from that description: for each point in input order, compute
its voxel, look the voxel up in a dense D * H * W grid that maps voxel -> slot (-1 = none), open
a slot if the voxel has none and fewer than `config.max_voxels` are open (else drop the point),
and append the point if its voxel holds fewer than T = `config.max_points_per_voxel`. One
compiled loop, O(N) per call: the output buffers and the grid are allocated once, when the
voxelizer is made, and only the grid cells a call touched are reset after it. Feed its output to
`yolo3d.model.voxelize.point_rows(voxels4, num_points)` to get the same (P, 7) point features
as `yolo3d.model.voxelize.voxelize`.

It finds the same voxels as the project's voxelizer (`yolo3d.model.voxelize.voxelize`), with the
same range test ([min, max) per axis, compared exactly; non-finite points dropped) and the same
float32 index formula (floor((coord - min) * float32(1 / size)), clamped to the grid), but it
differs in three policies:

- Sampling beyond T: it keeps the first T points of a voxel in input order; the project keeps
  the T with the smallest seeded hash, which does not depend on the input order.
- Voxel cap: the first `max_voxels` voxels to appear are kept (later points in new voxels are
  dropped); the project keeps the densest voxels, ties broken by a seeded hash.
- Output order: voxels come in order of first appearance in the input; the project sorts them
  by linear index z * H * W + y * W + x.

So with no cap in play and no voxel over T points the two give the same voxels holding the same
points, in another order. It exists only to put a compiled baseline beside the NumPy one in the
benchmark: numba is never a dependency of the project, and nothing outside benchmarks/ imports
this module (importing it imports numba).
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=False, nogil=True)
def _voxelize_into(points, lo, hi, vmin, inv, dims, t, max_voxels, grid, voxels, coords, num,
                   touched):
    """The single pass. Returns V, the number of voxels written.

    points (N, 4) float32 C-contiguous; lo, hi (3,) float64, the [min, max) range per axis;
    vmin, inv (3,) float32, float32(min) and float32(1 / size) per axis; dims (3,) int64
    (W, H, D); grid (D * H * W,) int32, all -1 on entry and on return; voxels (max_voxels, T, 4)
    float32, coords (max_voxels, 3) int32, num (max_voxels,) int32 and touched (max_voxels,)
    int64 (the grid cell of each slot) are written in their first V rows.
    """
    w = dims[0]
    h = dims[1]
    d = dims[2]
    nv = 0
    for i in range(points.shape[0]):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        r = points[i, 3]
        # float32 against float64 compares exactly; NaN fails every test, +-Inf fails one.
        if not (lo[0] <= x < hi[0] and lo[1] <= y < hi[1] and lo[2] <= z < hi[2]):
            continue
        if not np.isfinite(r):
            continue
        # float32 arithmetic, as the project's voxelizer; coord >= min so the product is >= 0
        # and the cast is a floor. Just below max it can round up to the grid size: clamp.
        ix = int((x - vmin[0]) * inv[0])
        iy = int((y - vmin[1]) * inv[1])
        iz = int((z - vmin[2]) * inv[2])
        if ix >= w:
            ix = w - 1
        if iy >= h:
            iy = h - 1
        if iz >= d:
            iz = d - 1
        cell = (iz * h + iy) * w + ix
        slot = grid[cell]
        if slot < 0:
            if nv >= max_voxels:
                continue  # the cap: no new voxel, the point is dropped
            slot = nv
            grid[cell] = slot
            touched[slot] = cell
            coords[slot, 0] = iz
            coords[slot, 1] = iy
            coords[slot, 2] = ix
            num[slot] = 0
            nv += 1
        k = num[slot]
        if k < t:
            voxels[slot, k, 0] = x
            voxels[slot, k, 1] = y
            voxels[slot, k, 2] = z
            voxels[slot, k, 3] = r
            num[slot] = k + 1
    for j in range(nv):  # only the cells this call set: O(V), not O(grid)
        grid[touched[j]] = -1
    return nv


def make_numba_voxelizer(config):
    """A voxelizer for `config` (a yolo3d Config): fn(points) -> (voxels4, coords, num_points).

    points (N, 4) float32 x, y, z, r (any (N, >=4) numeric array is converted; extra columns are
    ignored). Returns voxels4 (V, T, 4) float32 (slots at and past num_points[v] hold leftovers
    of earlier calls, which `point_rows` ignores), coords (V, 3) int32 (z, y, x) and
    num_points (V,) int32 in 1..T, with V <= config.max_voxels, voxels in order of first
    appearance. The outputs are views of buffers that the next call overwrites: copy them to
    keep them. Not thread-safe (one call at a time per voxelizer). The first call compiles
    (about a second); call it once before timing.
    """
    t = int(config.max_points_per_voxel)
    max_voxels = int(config.max_voxels)
    w, h, d = config.grid_size
    ranges = (config.x_range, config.y_range, config.z_range)
    lo = np.array([r[0] for r in ranges], dtype=np.float64)
    hi = np.array([r[1] for r in ranges], dtype=np.float64)
    vmin = lo.astype(np.float32)
    inv = np.array([np.float32(1.0 / s) for s in config.voxel_size], dtype=np.float32)
    dims = np.array([w, h, d], dtype=np.int64)
    grid = np.full(w * h * d, -1, dtype=np.int32)
    voxels = np.zeros((max_voxels, t, 4), dtype=np.float32)
    coords = np.zeros((max_voxels, 3), dtype=np.int32)
    num = np.zeros(max_voxels, dtype=np.int32)
    touched = np.zeros(max_voxels, dtype=np.int64)

    def fn(points):
        """points (N, 4) float32 -> voxels4 (V, T, 4) float32, coords (V, 3) int32 (z, y, x),
        num_points (V,) int32; views, valid until the next call."""
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 4:
            raise ValueError(f"points must be (N, >=4), got shape {pts.shape}")
        pts = np.ascontiguousarray(pts[:, :4], dtype=np.float32)  # a view when already so
        nv = _voxelize_into(pts, lo, hi, vmin, inv, dims, t, max_voxels, grid, voxels, coords,
                            num, touched)
        return voxels[:nv], coords[:nv], num[:nv]

    return fn
