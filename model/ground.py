"""The road under the sensor: a plane fitted to a cloud, and heights measured from it (NumPy).

The network reads absolute heights: a box's z is learnt as "1.0 m below the sensor". A road
that climbs 0.5 m over 40 m, or a sensor mounted 10 cm higher than KITTI's, moves every box in
z. With `config.level_ground`, the pipeline first fits the ground plane z = a x + b y + c to the
cloud, then re-measures every height from that plane, as if the sensor sat `sensor_height`
above a flat road: z' = z - (a x + b y + c) - sensor_height. The network sees levelled points
(in training, levelled labels too), and its boxes are put back on the real road afterwards.
Training, `yolo3d predict` and the server call the same two functions, so they cannot differ.

The fit: the lowest point of each `ground_cell` x `ground_cell` BEV cell is a ground candidate
(a cell under a car or a wall still has road at its foot, and the few that do not are outliers);
a least-squares plane through them is refitted on the candidates near it, a few times, in a
band that narrows to `ground_inlier`, starting from the flat road. Slopes are capped at
`ground_max_slope`; with fewer than `ground_min_cells` candidates the flat road is kept.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from yolo3d.model.config import Config
from yolo3d.model.voxelize import items_as_points, points_as_items, rows_in_range

# The band around the last plane that a candidate must lie in to refit it, in units of
# ground_inlier: wide at first, so that a slope the flat start misses by a metre at 50 m is
# still caught, then narrow, so that the feet of walls and cars drop out.
_BANDS = (3.0, 1.5, 1.0, 1.0)


@dataclass(frozen=True)
class Plane:
    """z = a x + b y + c in the LiDAR frame (metres)."""

    a: float
    b: float
    c: float

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The road's z under each (x, y): arrays of one shape -> that shape."""
        return self.a * x + self.b * y + self.c


def flat_ground(config: Config) -> Plane:
    """The road the model was trained for: flat, sensor_height below the sensor."""
    return Plane(0.0, 0.0, -config.sensor_height)


def fit_ground(points: np.ndarray, config: Config) -> Plane:
    """points (N, >=3) -> the ground Plane (the flat road where too little of it is seen).

    Only points inside the config's x / y range count, at any height under 1 km; a row with a
    NaN or an infinity in x, y, z or reflectance never does (nor does the voxelizer keep it)."""
    flat = flat_ground(config)
    if len(points) == 0:
        return flat
    # Whole rows as one 16-byte item each (as the voxelizer moves them): one range test over
    # (N, 4), one gather of the rows kept. x and y in range, |z| < 1 km (which also drops the
    # infinities); NaN in any column fails, as the voxelizer drops such a row too.
    pts = np.asarray(points)
    if pts.shape[1] < 4:  # x, y, z alone: a reflectance column to make whole rows
        pts = np.column_stack([pts, np.zeros(len(pts))])
    pts = np.ascontiguousarray(pts[:, :4], dtype=np.float32)
    (x0, x1), (y0, y1), cell = config.x_range, config.y_range, config.ground_cell
    lo = np.array([x0, y0, np.nextafter(np.float32(-1e3), np.float32(0)), -np.inf], np.float32)
    hi = np.array([x1, y1, 1e3, np.inf], dtype=np.float32)
    kept = items_as_points(points_as_items(pts)[rows_in_range(pts, lo, hi)])
    x, y, z = kept[:, 0], kept[:, 1], kept[:, 2]
    cols = int(np.ceil((x1 - x0) / cell))
    rows = int(np.ceil((y1 - y0) / cell))
    # float32 arithmetic as NumPy does it for a float32 array and a Python float; int32 holds
    # any cell number (rows * cols is a few hundred).
    index = _cell_of(y, y0, cell, rows) * cols + _cell_of(x, x0, cell, cols)
    lowest = np.full(rows * cols, np.inf, dtype=np.float32)
    np.minimum.at(lowest, index, z)
    # The lowest point's own x, y (the cell centre would tilt the plane at the cloud's edge);
    # where several share the lowest z, their mean, so that the input's order never matters
    # (float32 values summed in float64 are exact here).
    tied = np.flatnonzero(z == lowest[index])
    cells, count = np.unique(index[tied], return_counts=True)
    sums = np.zeros((len(cells), 2))
    np.add.at(sums, np.searchsorted(cells, index[tied]), np.column_stack([x[tied], y[tied]]))
    cand = np.column_stack([sums / count[:, None], lowest[cells]]).astype(np.float64)
    if len(cand) < config.ground_min_cells:
        return flat
    design = np.column_stack([cand[:, 0], cand[:, 1], np.ones(len(cand))])
    # From the flat road: on the 92 real frames a start at the candidates' median or their
    # commonest height let walls and kerbs win more often (cars' bottoms 9 and 6 cm off the
    # plane at the median, 34 and 26 at the 90th percentile, against 5 and 19 from flat).
    coef = np.array([flat.a, flat.b, flat.c])
    for band in _BANDS:
        inlier = np.abs(design @ coef - cand[:, 2]) < band * config.ground_inlier
        if inlier.sum() < config.ground_min_cells:
            return flat
        coef = np.linalg.lstsq(design[inlier], cand[inlier, 2], rcond=None)[0]
    a, b = np.clip(coef[:2], -config.ground_max_slope, config.ground_max_slope)
    if (a, b) != tuple(coef[:2]):  # capped: the offset refitted under the capped slopes
        offset = cand[:, 2] - a * cand[:, 0] - b * cand[:, 1]
        inlier = np.abs(offset - coef[2]) < config.ground_inlier
        if inlier.any():
            coef[2] = offset[inlier].mean()
    return Plane(float(a), float(b), float(coef[2]))


def _cell_of(v: np.ndarray, v0: float, cell: float, n: int) -> np.ndarray:
    """(M,) float32 coordinates at or above v0 -> (M,) int32 cell numbers 0..n-1."""
    buf = np.subtract(v, np.float32(v0), dtype=np.float32)
    np.multiply(buf, np.float32(1 / cell), out=buf)
    out = buf.astype(np.int32)
    return np.minimum(out, n - 1, out=out)


def level_points(points: np.ndarray, config: Config) -> tuple[np.ndarray, Plane]:
    """points (N, >=3) -> (a levelled copy (N, >=3) float32, the Plane it was levelled by).

    Without `config.level_ground` the points come back as they are (no copy) with the flat
    road, so the caller never branches."""
    if not config.level_ground:
        return points, flat_ground(config)
    plane = fit_ground(points, config)
    out = np.array(points, dtype=np.float32)
    out[:, 2] -= (plane.height(out[:, 0], out[:, 1]) + config.sensor_height).astype(np.float32)
    return out, plane


def level_boxes(boxes: np.ndarray, plane: Plane, config: Config) -> np.ndarray:
    """LiDAR boxes (M, 7) on the real road -> copies measured from the levelled road (the
    boxes themselves without `config.level_ground`)."""
    if not config.level_ground:
        return boxes
    out = np.array(boxes, dtype=np.float32).reshape(-1, 7)
    out[:, 2] -= plane.height(out[:, 0], out[:, 1]) + config.sensor_height
    return out


def restore_boxes(boxes: np.ndarray, plane: Plane, config: Config) -> np.ndarray:
    """The inverse of level_boxes: levelled LiDAR boxes (M, 7) -> boxes on the real road, in
    their own float type."""
    if not config.level_ground:
        return boxes
    out = np.array(boxes, dtype=np.result_type(boxes, np.float32)).reshape(-1, 7)
    out[:, 2] += plane.height(out[:, 0], out[:, 1]) + config.sensor_height
    return out
