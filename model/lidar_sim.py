"""A simulated 64-beam spinning LiDAR and vectorized ray casting against scene primitives.

NumPy only. The sensor sits at the origin of the LiDAR frame (x forward, y left, z up), so flat
ground lies near z = -height. Its rays form a (beams x azimuth columns) grid; each primitive is
tested only against the block of that grid it can subtend (a rows x columns window computed
from its bounding geometry), so the work grows with the solid angle a primitive covers, not
with the number of rays x primitives. The loops are over primitives (to build index windows),
never over rays. The nearest hit of a ray wins, so occlusion falls out of the geometry.

Primitives (all in the LiDAR frame):
- one `Ground`: a gently sloped, slightly curved and undulating height field with albedo bands
  (asphalt, lane markings, verges) laid out across an axis,
- oriented boxes (any rotation), vertical cylinders with caps, oriented ellipsoids,
each carrying an albedo (diffuse reflectivity 0..1), a porosity (the chance that a ray passes
through it, for foliage and glass) and an object id (-1: background, >= 0: a labelled object).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# HDL-64E-like elevation table (degrees), beam 0 the highest: an upper block of 32 lasers at
# 1/3 degree spacing and a lower block of 32 at about 1/2 degree, spanning +2.0 .. -24.9 deg.
HDL64_ELEVATION_DEG: tuple[float, ...] = tuple(
    float(round(v, 4)) for v in np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)]
)

BACKGROUND = -1  # object id of primitives that are not labelled objects
_EGO = -2  # object id of the sensor's own vehicle: its returns are discarded
_GROUND = -3  # object id of the ground


@dataclass(frozen=True)
class Sensor:
    """The LiDAR's numbers. Angles in degrees, lengths in metres."""

    elevation_deg: tuple[float, ...] = HDL64_ELEVATION_DEG
    # KITTI's rings hold up to ~2150 points (median spacing 0.1795 deg, finer in places).
    azimuth_step_deg: float = 0.17
    height: float = 1.73  # above the road (KITTI)
    max_range: float = 120.0
    min_range: float = 0.9
    range_noise: float = 0.012  # 1 sigma, m
    range_noise_rel: float = 2e-4  # extra 1 sigma per metre of range
    dropout: float = 0.015  # returns lost whatever the surface
    # Detection: p = 1 - exp(-signal / detect_scale), signal = albedo * cos(incidence)
    # * (detect_ref / r)^2. Sets where dark and grazing surfaces stop returning.
    detect_ref: float = 50.0
    detect_scale: float = 0.0035
    # Reflectance: albedo * (ambient + (1 - ambient) cos) * gain(beam) / (1 + (r/r_half)^power),
    # minus an offset, plus noise; the offset makes dark far surfaces read 0 as KITTI's do.
    # KITTI's reflectance collapses to exactly 0 between 35 and 50 m (above the road: 24 % of
    # the points at 30-40 m, 58 % at 40-50 m, 72 % at 50-60 m in the real frames); a steep
    # falloff comes close (12 synthetic frames: 11 %, 41 %, 85 %; it was 5 %, 4 %, 8 %).
    refl_ambient: float = 0.8
    refl_range_half: float = 33.0
    refl_range_power: float = 6.0
    refl_offset: float = 0.04
    refl_noise: float = 0.025
    # The sensor's own car (LiDAR frame): x, y, z extents. Rays that hit it give no point;
    # it shadows the lowest beams ahead and behind as on the KITTI recording car.
    ego_box: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] = (
        (-3.9, 2.6), (-0.9, 0.9), (-1.5, -1.0))

    @property
    def n_beams(self) -> int:
        return len(self.elevation_deg)

    @property
    def n_columns(self) -> int:
        return int(round(360.0 / self.azimuth_step_deg))

    @property
    def azimuth_step(self) -> float:
        """Column spacing in radians: 2 pi over a whole number of columns."""
        return 2 * np.pi / self.n_columns

    @property
    def elevations(self) -> np.ndarray:
        """(B,) beam elevations in radians, beam 0 the highest."""
        return np.radians(np.asarray(self.elevation_deg, dtype=np.float64))

    def beam_gain(self) -> np.ndarray:
        """(B,) per-laser intensity gain: HDL-64 lasers differ by several percent."""
        b = np.arange(self.n_beams)
        return 1.0 + 0.07 * np.sin(2.3 * b + 0.4) * np.cos(0.7 * b)

    def azimuths(self, phase: float = 0.0) -> np.ndarray:
        """(A,) column azimuths in radians in [phase, phase + 2 pi), counter-clockwise from +x."""
        return phase + np.arange(self.n_columns) * self.azimuth_step

    def ray_directions(self, phase: float = 0.0) -> np.ndarray:
        """(B, A, 3) unit ray directions of the grid."""
        el = self.elevations[:, None]
        az = self.azimuths(phase)[None, :]
        ce = np.cos(el)
        return np.stack(np.broadcast_arrays(ce * np.cos(az), ce * np.sin(az), np.sin(el)), axis=-1)


# ---- scene ---------------------------------------------------------------------------------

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
        self._cyls.append((x, y, z0, z1, radius, albedo, porosity, obj))

    def ellipsoid(self, centre, semi, yaw=0.0, pitch=0.0, roll=0.0, albedo=0.3, porosity=0.0,
                  obj=BACKGROUND) -> None:
        """centre (3,), semi (3,) semi-axes along the ellipsoid's own x, y, z."""
        self._ells.append((np.asarray(centre, float), np.asarray(semi, float),
                           rotation(yaw, pitch, roll), albedo, porosity, obj))

    def build(self) -> Scene:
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


# ---- ray windows ---------------------------------------------------------------------------

def _windows(az_lo, az_hi, z_lo, z_hi, rho_lo, rho_hi, full, sensor: Sensor, phase: float):
    """Per primitive (K,) bounds -> list of flat ray-index arrays, one per primitive.

    az_lo/az_hi: azimuth interval (rad, az_hi - az_lo < 2 pi); z_lo/z_hi and rho_lo/rho_hi: the
    primitive's height and horizontal-distance ranges; full: (K,) bool, all columns needed."""
    el = sensor.elevations
    n_cols = sensor.n_columns
    step = sensor.azimuth_step
    eps = 1e-9
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, np.maximum(rho_lo, eps), rho_hi))
    el_lo = np.arctan2(z_lo, np.where(z_lo < 0, np.maximum(rho_lo, eps), rho_hi))
    margin = 1e-4
    # Beams sorted by decreasing elevation: the window is a contiguous run of rows.
    neg = -el
    b0 = np.searchsorted(neg, -(el_hi + margin), side="left")
    b1 = np.searchsorted(neg, -(el_lo - margin), side="right")
    c0 = np.floor((az_lo - phase) / step).astype(np.int64) - 1
    c1 = np.ceil((az_hi - phase) / step).astype(np.int64) + 1
    full = full | (c1 - c0 + 1 >= n_cols)
    out = []
    all_cols = np.arange(n_cols)
    for k in range(len(b0)):
        if b1[k] <= b0[k]:
            out.append(np.zeros(0, np.int64))
            continue
        cols = all_cols if full[k] else np.arange(c0[k], c1[k] + 1) % n_cols
        rows = np.arange(b0[k], b1[k])
        out.append((rows[:, None] * n_cols + cols[None, :]).ravel())
    return out


def _pairs(windows):
    """list of K ray-index arrays -> (ray (P,), prim (P,)) for all primitive-ray pairs."""
    if not windows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    lengths = np.fromiter((len(w) for w in windows), dtype=np.int64, count=len(windows))
    ray = np.concatenate(windows) if lengths.sum() else np.zeros(0, np.int64)
    prim = np.repeat(np.arange(len(windows)), lengths)
    return ray, prim


def _azimuth_interval(points_xy: np.ndarray, centre_xy: np.ndarray):
    """points (K, M, 2) of a convex footprint, centre (K, 2) -> (az_lo, az_hi) (K,) each."""
    ac = np.arctan2(centre_xy[:, 1], centre_xy[:, 0])
    a = np.arctan2(points_xy[..., 1], points_xy[..., 0])
    d = (a - ac[:, None] + np.pi) % (2 * np.pi) - np.pi
    return ac + d.min(axis=1), ac + d.max(axis=1)


# ---- intersections (all vectorized over primitive-ray pairs) --------------------------------
# Each returns (keep (P,) bool, t (P,), cos_incidence (P,)) for rays from the origin.

def _hit_boxes(d, centre, half, rot):
    """d (P, 3) unit rays; centre, half (P, 3); rot (P, 3, 3)."""
    o = -np.einsum("pij,pi->pj", rot, centre)  # the sensor in box coordinates
    dl = np.einsum("pij,pi->pj", rot, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(dl) < 1e-12, 1e-12, dl)
    t1 = (-half - o) * inv
    t2 = (half - o) * inv
    tnear = np.minimum(t1, t2)
    tfar = np.maximum(t1, t2)
    axis = np.argmax(tnear, axis=1)
    t_in = np.take_along_axis(tnear, axis[:, None], 1)[:, 0]
    t_out = tfar.min(axis=1)
    keep = (t_out >= t_in) & (t_out > 1e-6)
    t = np.where(t_in > 1e-6, t_in, t_out)
    cos = np.abs(np.take_along_axis(dl, axis[:, None], 1)[:, 0])
    return keep, t, cos


def _hit_cylinders(d, centre, z, radius):
    """d (P, 3); centre (P, 2) xy; z (P, 2) bottom, top; radius (P,). Vertical axis, capped."""
    ox, oy = -centre[:, 0], -centre[:, 1]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    a = np.maximum(dx * dx + dy * dy, 1e-12)
    b = 2 * (ox * dx + oy * dy)
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0))
    t_side = (-b - sq) / (2 * a)
    z_side = t_side * dz
    side = (disc >= 0) & (t_side > 1e-6) & (z_side >= z[:, 0]) & (z_side <= z[:, 1])
    # Caps: a ray entering through the top (going down) or the bottom (going up).
    with np.errstate(divide="ignore", invalid="ignore"):
        plane = np.where(dz < 0, z[:, 1], z[:, 0])
        t_cap = plane / np.where(np.abs(dz) < 1e-12, 1e-12, dz)
    px, py = ox + t_cap * dx, oy + t_cap * dy
    cap = (~side) & (t_cap > 1e-6) & (px * px + py * py <= radius * radius)
    t = np.where(side, t_side, t_cap)
    nx = (ox + t_side * dx) / np.maximum(radius, 1e-9)
    ny = (oy + t_side * dy) / np.maximum(radius, 1e-9)
    cos = np.where(side, np.abs(nx * dx + ny * dy), np.abs(dz))
    return side | cap, t, cos


def _hit_ellipsoids(d, centre, semi, rot):
    """d (P, 3); centre, semi (P, 3); rot (P, 3, 3)."""
    o = -np.einsum("pij,pi->pj", rot, centre) / semi
    dl = np.einsum("pij,pi->pj", rot, d) / semi
    a = np.einsum("pj,pj->p", dl, dl)
    b = 2 * np.einsum("pj,pj->p", o, dl)
    c = np.einsum("pj,pj->p", o, o) - 1
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0))
    t0 = (-b - sq) / (2 * a)
    t1 = (-b + sq) / (2 * a)
    t = np.where(t0 > 1e-6, t0, t1)
    keep = (disc >= 0) & (t > 1e-6)
    p = o + t[:, None] * dl  # on the unit sphere, in scaled coordinates
    n_local = p / semi  # gradient of the implicit surface in box-aligned coordinates
    n = np.einsum("pij,pj->pi", rot, n_local)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    cos = np.abs(np.einsum("pj,pj->p", n, d))
    return keep, t, cos


def _first_root(qa, qb, qc, lo, hi):
    """The smallest root t of qa t^2 + qb t + qc = 0 with max(lo, 0) < t <= hi, else inf; all (R,)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        disc = qb * qb - 4 * qa * qc
        sq = np.sqrt(np.maximum(disc, 0))
        q = -0.5 * (qb + np.where(qb >= 0, sq, -sq))  # the cancellation-free pair of roots
        linear = np.abs(qa) < 1e-12
        r1 = np.where(linear, -qc / qb, q / qa)
        r2 = np.where(linear, np.inf, qc / q)
    best = np.full(qa.shape, np.inf)
    for r in (r1, r2):
        ok = (disc >= 0) & np.isfinite(r) & (r > np.maximum(lo, 0)) & (r <= hi)
        best = np.where(ok & (r < best), r, best)
    return best


def _hit_ground(d, ground: Ground, max_range: float):
    """d (R, 3) -> (keep, t, cos) (R,) against the height field."""
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    rho2 = dx * dx + dy * dy
    # Without the waves, the height along a ray is quadratic in t on each piece of the hill
    # (before, on and after its curve), so every piece is solved exactly; qa t^2 + qb t + qc = 0.
    qa = ground.curvature * rho2
    qb = ground.slope[0] * dx + ground.slope[1] * dy - dz
    qc = np.full_like(dx, -ground.h0)
    if not ground.hill_grade:
        t = _first_root(qa, qb, qc, 0.0, np.inf)
    else:
        u = ground.hill_along[0] * dx + ground.hill_along[1] * dy  # ds/dt
        s0, length, grade = ground.hill_start, ground.hill_length, ground.hill_grade
        with np.errstate(divide="ignore"):
            inv_u = np.where(u > 1e-9, 1.0 / u, np.inf)  # a ray going backwards never climbs it
        t0 = np.where(u > 1e-9, s0 * inv_u, np.inf)
        t1 = np.where(u > 1e-9, (s0 + length) * inv_u, np.inf)
        k = grade / (2 * length)
        before = _first_root(qa, qb, qc, 0.0, t0)
        curve = _first_root(qa + k * u * u, qb - 2 * k * u * s0, qc + k * s0 * s0, t0, t1)
        after = _first_root(qa, qb + grade * u, qc - grade * (s0 + length / 2), t1, np.inf)
        t = np.where(np.isfinite(before), before, np.where(np.isfinite(curve), curve, after))
    # The small undulations: Newton steps on f(t) = t dz - z_g(t d), clipped, from the solve above.
    ok = np.isfinite(t) & (t < 1.5 * max_range)
    if ground.waves and ok.any():
        tt = t[ok]
        ddx, ddy, ddz = dx[ok], dy[ok], dz[ok]
        for _ in range(3):
            x, y = tt * ddx, tt * ddy
            f = tt * ddz - ground.height(x, y)
            gx, gy = ground.gradient(x, y)
            fp = ddz - gx * ddx - gy * ddy
            step = np.where(fp < -1e-6, -f / np.where(fp < -1e-6, fp, -1.0), 0.0)
            tt = tt + np.clip(step, -0.1 * tt, 0.1 * tt)
        t[ok] = tt
    keep = np.isfinite(t) & (t <= max_range) & (t > 0)
    t_kept = np.where(keep, t, 0.0)
    x, y = t_kept * dx, t_kept * dy
    gx, gy = ground.gradient(x, y)
    nrm = np.sqrt(gx * gx + gy * gy + 1)
    cos = np.abs(-gx * dx - gy * dy + dz) / nrm
    return keep, t, cos


# ---- the scan ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Scan:
    """One revolution's returns, ring by ring (beam 0 first), azimuth increasing from the phase.

    points (N, 4) float32 x, y, z, reflectance; ring (N,) int16 beam index; column (N,) int32
    azimuth column; obj (N,) int32 object id (-1 background or ground); rays_total (n_obj,)
    rays whose line meets an object at all; rays_visible (n_obj,) rays whose nearest hit is it
    (both before drop-outs: they measure occlusion, not sensor losses); phase (rad)."""

    points: np.ndarray
    ring: np.ndarray
    column: np.ndarray
    obj: np.ndarray
    rays_total: np.ndarray
    rays_visible: np.ndarray
    phase: float


def cast(scene: Scene, sensor: Sensor, rng: np.random.Generator, phase: float | None = None) -> Scan:
    """Ray-cast one revolution of `sensor` through `scene`. Deterministic for a given rng state.

    phase: azimuth (rad) of column 0; drawn from rng in [0, step) when None."""
    step = sensor.azimuth_step
    if phase is None:
        phase = float(rng.uniform(0, step))
    dirs = sensor.ray_directions(phase).reshape(-1, 3)
    n_rays = len(dirs)
    n_obj = scene.n_objects

    rays, ts, coss, albs, objs, poros = [], [], [], [], [], []

    def add(keep, ray, t, cos, alb, obj, por):
        rays.append(ray[keep]); ts.append(t[keep]); coss.append(cos[keep])
        albs.append(np.broadcast_to(alb, keep.shape)[keep])
        objs.append(np.broadcast_to(obj, keep.shape)[keep])
        poros.append(np.broadcast_to(por, keep.shape)[keep])

    # Ground: every ray.
    all_rays = np.arange(n_rays)
    keep, t, cos = _hit_ground(dirs, scene.ground, sensor.max_range)
    gx, gy = np.where(keep, t * dirs[:, 0], 0), np.where(keep, t * dirs[:, 1], 0)
    add(keep, all_rays, t, cos, scene.ground.surface_albedo(gx, gy), np.int32(_GROUND), 0.0)

    # Boxes, with the ego vehicle as one more box.
    (ex0, ex1), (ey0, ey1), (ez0, ez1) = sensor.ego_box
    centre = np.vstack([scene.box_centre, [[(ex0 + ex1) / 2, (ey0 + ey1) / 2, (ez0 + ez1) / 2]]])
    half = np.vstack([scene.box_half, [[(ex1 - ex0) / 2, (ey1 - ey0) / 2, (ez1 - ez0) / 2]]])
    rot = np.concatenate([scene.box_rot, np.eye(3)[None]])
    alb = np.r_[scene.box_albedo, 0.0]
    por = np.r_[scene.box_porosity, 0.0]
    obj = np.r_[scene.box_obj, _EGO].astype(np.int32)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    corners = centre[:, None, :] + np.einsum("kij,kmj->kmi", rot, signs[None] * half[:, None])
    rho_c = np.hypot(centre[:, 0], centre[:, 1])
    radius = np.linalg.norm(corners[..., :2] - centre[:, None, :2], axis=2).max(axis=1)
    az_lo, az_hi = _azimuth_interval(corners[..., :2], centre[:, :2])
    win = _windows(az_lo, az_hi, corners[..., 2].min(1), corners[..., 2].max(1),
                   np.maximum(rho_c - radius, 0), rho_c + radius, rho_c <= radius, sensor, phase)
    ray, k = _pairs(win)
    if len(ray):
        keep, t, cos = _hit_boxes(dirs[ray], centre[k], half[k], rot[k])
        add(keep, ray, t, cos, alb[k], obj[k], por[k])

    # Cylinders.
    if len(scene.cyl_centre):
        c, r = scene.cyl_centre, scene.cyl_radius
        rho_c = np.hypot(c[:, 0], c[:, 1])
        ac = np.arctan2(c[:, 1], c[:, 0])
        half_ang = np.arcsin(np.clip(r / np.maximum(rho_c, 1e-9), 0, 1))
        win = _windows(ac - half_ang, ac + half_ang, scene.cyl_z[:, 0], scene.cyl_z[:, 1],
                       np.maximum(rho_c - r, 0), rho_c + r, rho_c <= r, sensor, phase)
        ray, k = _pairs(win)
        if len(ray):
            keep, t, cos = _hit_cylinders(dirs[ray], c[k], scene.cyl_z[k], r[k])
            add(keep, ray, t, cos, scene.cyl_albedo[k], scene.cyl_obj[k], scene.cyl_porosity[k])

    # Ellipsoids, bounded by their circumscribed spheres.
    if len(scene.ell_centre):
        c = scene.ell_centre
        r = scene.ell_semi.max(axis=1)
        rho_c = np.hypot(c[:, 0], c[:, 1])
        ac = np.arctan2(c[:, 1], c[:, 0])
        half_ang = np.arcsin(np.clip(r / np.maximum(rho_c, 1e-9), 0, 1))
        win = _windows(ac - half_ang, ac + half_ang, c[:, 2] - r, c[:, 2] + r,
                       np.maximum(rho_c - r, 0), rho_c + r, rho_c <= r, sensor, phase)
        ray, k = _pairs(win)
        if len(ray):
            keep, t, cos = _hit_ellipsoids(dirs[ray], c[k], scene.ell_semi[k], scene.ell_rot[k])
            add(keep, ray, t, cos, scene.ell_albedo[k], scene.ell_obj[k], scene.ell_porosity[k])

    ray = np.concatenate(rays); t = np.concatenate(ts); cos = np.concatenate(coss)
    alb = np.concatenate(albs); obj = np.concatenate(objs); por = np.concatenate(poros)
    in_range = t <= sensor.max_range
    ray, t, cos, alb, obj, por = ray[in_range], t[in_range], cos[in_range], alb[in_range], obj[in_range], por[in_range]

    # Geometric coverage of each object: the distinct rays meeting any of its parts, and the
    # nearest such hit along each of them.
    is_obj = obj >= 0
    m = max(n_obj, 1)
    key = ray[is_obj] * m + obj[is_obj]
    order = np.lexsort((t[is_obj], key))
    key, t_first = key[order], t[is_obj][order]
    first = np.r_[True, key[1:] != key[:-1]] if len(key) else np.zeros(0, bool)
    key, t_first = key[first], t_first[first]
    rays_total = np.bincount(key % m, minlength=n_obj)[:n_obj].astype(np.int64)

    # Porous parts (foliage, glass) let a share of rays through to what lies behind.
    passes = rng.random(len(ray)) < por
    ray, t, cos, alb, obj = ray[~passes], t[~passes], cos[~passes], alb[~passes], obj[~passes]

    # Nearest hit per ray.
    order = np.lexsort((t, ray))
    ray, t, cos, alb, obj = ray[order], t[order], cos[order], alb[order], obj[order]
    first = np.r_[True, ray[1:] != ray[:-1]]
    ray, t, cos, alb, obj = ray[first], t[first], cos[first], alb[first], obj[first]

    # A ray sees an object unless something opaque is hit before the object's surface; rays
    # that pass through its own glass still count, occluding foliage that lets them by too.
    win_t = np.full(n_rays, np.inf)
    win_t[ray] = t
    win_obj = np.full(n_rays, BACKGROUND, dtype=np.int64)
    win_obj[ray] = obj
    k_ray, k_obj = key // m, key % m
    seen = (win_obj[k_ray] == k_obj) | (win_t[k_ray] >= t_first - 1e-6)
    rays_visible = np.bincount(k_obj[seen], minlength=n_obj)[:n_obj].astype(np.int64)

    # Sensor losses: its own car, too near, too dark or grazing, random drop-outs.
    r_noisy = t + rng.normal(0.0, 1.0, len(t)) * (sensor.range_noise + sensor.range_noise_rel * t)
    signal = alb * cos * (sensor.detect_ref / np.maximum(t, 1e-3)) ** 2
    p_det = (1.0 - np.exp(-signal / sensor.detect_scale)) * (1.0 - sensor.dropout)
    u = rng.random(len(t))
    ok = (obj != _EGO) & (r_noisy >= sensor.min_range) & (r_noisy <= sensor.max_range) & (u < p_det)
    ray, r_noisy, cos, alb, obj, t = ray[ok], r_noisy[ok], cos[ok], alb[ok], obj[ok], t[ok]

    beam = ray // sensor.n_columns
    refl = (alb * (sensor.refl_ambient + (1 - sensor.refl_ambient) * cos) * sensor.beam_gain()[beam]
            / (1.0 + (t / sensor.refl_range_half) ** sensor.refl_range_power) - sensor.refl_offset
            + rng.normal(0.0, sensor.refl_noise, len(t)))
    refl = np.round(np.clip(refl, 0.0, 1.0), 2)  # KITTI stores reflectance in 0.01 steps
    xyz = dirs[ray] * r_noisy[:, None]
    points = np.concatenate([xyz, refl[:, None]], axis=1).astype(np.float32)
    return Scan(points=points, ring=beam.astype(np.int16),
                column=(ray % sensor.n_columns).astype(np.int32),
                obj=np.where(obj >= 0, obj, BACKGROUND).astype(np.int32),
                rays_total=rays_total, rays_visible=rays_visible, phase=phase)


def infer_rings(points: np.ndarray) -> np.ndarray:
    """points (N, >=3) stored ring by ring with azimuth increasing (KITTI's order) -> ring (N,).

    A new ring starts where the azimuth, taken in [0, 2 pi), wraps back towards 0."""
    az = np.arctan2(points[:, 1], points[:, 0]) % (2 * np.pi)
    wraps = np.diff(az) < -np.pi
    return np.r_[0, np.cumsum(wraps)].astype(np.int64)
