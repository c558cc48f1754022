"""The scene a scan can hit: the ground and the primitives standing on it (NumPy only).

All in the LiDAR frame (x forward, y left, z up; the sensor at the origin, so flat ground lies
near z = -height):
- one `Ground`: a gently sloped, slightly curved and undulating height field, with a vertical
  curve (a hill or dip) along one axis and albedo bands (asphalt, lane markings, verges) laid
  out across an axis,
- oriented boxes (any rotation), vertical cylinders with caps, oriented ellipsoids,
each carrying an albedo (diffuse reflectivity 0..1), a porosity (the chance that a ray passes
through it, for foliage and glass) and an object id (-1: background, >= 0: a labelled object).
`SceneBuilder` collects the primitives one by one; `Scene` is the frozen arrays a scan reads.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BACKGROUND = -1  # object id of primitives that are not labelled objects
FURNITURE = -4  # the same, for street furniture (never labelled; kept apart so it can be found)


@dataclass(frozen=True)
class Ground:
    """z(x, y) = -h0 + slope . (x, y) + curvature * (x^2 + y^2) + hill(s)
                 + sum_k amp_k sin(k_k . (x, y) + ph_k).

    hill is a road engineer's vertical curve along the unit vector `hill_along` (s = along .
    (x, y)): flat before `hill_start`, the grade changing linearly by `hill_grade` over
    `hill_length` metres (a parabola), then a constant grade. Real KITTI roads rise and dip by
    tens of centimetres within the range; a plane with a small curvature cannot do that.

    Albedo: bands across the unit vector `across` (offset from `origin`, metres): each band
    (lo, hi, albedo, dash_period, dash_duty) paints [lo, hi); dash_period 0 means solid;
    dashes run along the perpendicular axis. Outside all bands the albedo is `albedo`."""

    h0: float = 1.73
    slope: tuple[float, float] = (0.0, 0.0)
    curvature: float = 0.0
    hill_along: tuple[float, float] = (1.0, 0.0)
    hill_start: float = 0.0
    hill_length: float = 1.0
    hill_grade: float = 0.0  # change of dz/ds over the curve; 0: no hill
    waves: tuple[tuple[float, float, float, float], ...] = ()  # (amp, kx, ky, phase)
    albedo: float = 0.3
    origin: tuple[float, float] = (0.0, 0.0)
    across: tuple[float, float] = (0.0, 1.0)
    bands: tuple[tuple[float, float, float, float, float], ...] = ()

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """x, y (...) -> ground z (...)."""
        z = -self.h0 + self.slope[0] * x + self.slope[1] * y + self.curvature * (x * x + y * y)
        if self.hill_grade:
            z = z + self._hill(x, y)[0]
        for amp, kx, ky, ph in self.waves:
            z = z + amp * np.sin(kx * x + ky * y + ph)
        return z

    def _hill(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x, y (...) -> (hill height, its derivative along hill_along) each (...)."""
        s = self.hill_along[0] * x + self.hill_along[1] * y
        into = np.clip(s - self.hill_start, 0.0, self.hill_length)
        height = self.hill_grade * (into * into / (2 * self.hill_length)
                                    + np.maximum(s - self.hill_start - self.hill_length, 0.0))
        return height, self.hill_grade * into / self.hill_length

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x, y (...) -> (dz/dx, dz/dy) each (...)."""
        gx = self.slope[0] + 2 * self.curvature * x
        gy = self.slope[1] + 2 * self.curvature * y
        if self.hill_grade:
            ds = self._hill(x, y)[1]
            gx = gx + ds * self.hill_along[0]
            gy = gy + ds * self.hill_along[1]
        for amp, kx, ky, ph in self.waves:
            c = amp * np.cos(kx * x + ky * y + ph)
            gx = gx + c * kx
            gy = gy + c * ky
        return gx, gy

    def surface_albedo(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """x, y (N,) -> albedo (N,)."""
        ax, ay = self.across
        dx, dy = x - self.origin[0], y - self.origin[1]
        lat = dx * ax + dy * ay
        lon = -dx * ay + dy * ax
        out = np.full(np.shape(x), self.albedo, dtype=np.float64)
        for lo, hi, alb, period, duty in self.bands:
            m = (lat >= lo) & (lat < hi)
            if period > 0:
                m &= np.mod(lon, period) < duty * period
            out[m] = alb
        return out


@dataclass(frozen=True)
class Scene:
    """Everything a scan can hit. Per primitive type, K rows:

    boxes: centre (K, 3), half sizes (K, 3), rot (K, 3, 3) whose columns are the box axes;
    cylinders (vertical): centre (K, 2) xy, z (K, 2) bottom and top, radius (K,);
    ellipsoids: centre (K, 3), semi axes (K, 3), rot (K, 3, 3);
    each with albedo (K,), porosity (K,), obj (K,) int (-1 background, >= 0 object index)."""

    ground: Ground
    box_centre: np.ndarray
    box_half: np.ndarray
    box_rot: np.ndarray
    box_albedo: np.ndarray
    box_porosity: np.ndarray
    box_obj: np.ndarray
    cyl_centre: np.ndarray
    cyl_z: np.ndarray
    cyl_radius: np.ndarray
    cyl_albedo: np.ndarray
    cyl_porosity: np.ndarray
    cyl_obj: np.ndarray
    ell_centre: np.ndarray
    ell_semi: np.ndarray
    ell_rot: np.ndarray
    ell_albedo: np.ndarray
    ell_porosity: np.ndarray
    ell_obj: np.ndarray
    n_objects: int

    @property
    def n_primitives(self) -> int:
        """Boxes, cylinders and ellipsoids together (the ground not counted)."""
        return len(self.box_centre) + len(self.cyl_centre) + len(self.ell_centre)


def rotation(yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """(3, 3) rotation Rz(yaw) Ry(pitch) Rx(roll); its columns are the rotated x, y, z axes."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


@dataclass
class SceneBuilder:
    """Collects primitives one by one (scene sampling is naturally sequential), then `build()`
    packs them into a frozen `Scene` of arrays. Local to one frame's construction."""

    ground: Ground = field(default_factory=Ground)
    _boxes: list = field(default_factory=list)
    _cyls: list = field(default_factory=list)
    _ells: list = field(default_factory=list)
    n_objects: int = 0

    def new_object(self) -> int:
        """A fresh object id for the parts of one labelled object."""
        self.n_objects += 1
        return self.n_objects - 1

    def box(self, centre, size, yaw=0.0, pitch=0.0, roll=0.0, albedo=0.3, porosity=0.0,
            obj=BACKGROUND) -> None:
        """centre (3,), size (3,) full lengths along the box's own x, y, z."""
        self._boxes.append((np.asarray(centre, float), 0.5 * np.asarray(size, float),
                            rotation(yaw, pitch, roll), albedo, porosity, obj))

    def cylinder(self, x, y, z0, z1, radius, albedo=0.3, porosity=0.0, obj=BACKGROUND) -> None:
        """A vertical capped cylinder: axis at (x, y), from z0 up to z1, radius (all scalars)."""
        self._cyls.append((x, y, z0, z1, radius, albedo, porosity, obj))

    def ellipsoid(self, centre, semi, yaw=0.0, pitch=0.0, roll=0.0, albedo=0.3, porosity=0.0,
                  obj=BACKGROUND) -> None:
        """centre (3,), semi (3,) semi-axes along the ellipsoid's own x, y, z."""
        self._ells.append((np.asarray(centre, float), np.asarray(semi, float),
                           rotation(yaw, pitch, roll), albedo, porosity, obj))

    def build(self) -> Scene:
        """-> the Scene: the primitives added so far as (K, ...) arrays, K per type."""
        b, c, e = self._boxes, self._cyls, self._ells

        def col(rows, i, shape, dtype=np.float64):
            if rows:
                return np.array([r[i] for r in rows], dtype=dtype).reshape(shape)
            return np.zeros((0,) + tuple(shape[1:]), dtype=dtype)

        return Scene(
            ground=self.ground,
            box_centre=col(b, 0, (-1, 3)), box_half=col(b, 1, (-1, 3)),
            box_rot=col(b, 2, (-1, 3, 3)), box_albedo=col(b, 3, (-1,)),
            box_porosity=col(b, 4, (-1,)), box_obj=col(b, 5, (-1,), np.int32),
            cyl_centre=np.array([[r[0], r[1]] for r in c], float).reshape(-1, 2),
            cyl_z=np.array([[r[2], r[3]] for r in c], float).reshape(-1, 2),
            cyl_radius=col(c, 4, (-1,)), cyl_albedo=col(c, 5, (-1,)),
            cyl_porosity=col(c, 6, (-1,)), cyl_obj=col(c, 7, (-1,), np.int32),
            ell_centre=col(e, 0, (-1, 3)), ell_semi=col(e, 1, (-1, 3)),
            ell_rot=col(e, 2, (-1, 3, 3)), ell_albedo=col(e, 3, (-1,)),
            ell_porosity=col(e, 4, (-1,)), ell_obj=col(e, 5, (-1,), np.int32),
            n_objects=self.n_objects,
        )
