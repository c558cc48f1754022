"""The simulated 64-beam spinning LiDAR and its scan of a scene (NumPy only).

The sensor sits at the origin of the LiDAR frame (x forward, y left, z up), so flat ground lies
near z = -height. Its rays form a (beams x azimuth columns) grid; each primitive is tested only
against the block of that grid it can subtend (a rows x columns window computed from its
bounding geometry), so the work grows with the solid angle a primitive covers, not with the
number of rays x primitives. The loops are over primitives (to build index windows), never over
rays. The nearest hit of a ray wins, so occlusion falls out of the geometry.

Here: the sensor's numbers (`Sensor`; `SENSOR`, the one the synthetic world is scanned with),
the ray windows, one revolution's scan (`Scan`, `cast`) and `infer_rings` for stored scans. The
primitives are in `scene`, the ray-primitive intersections in `intersect`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from yolo3d.model.synth.intersect import hit_boxes, hit_cylinders, hit_ellipsoids, hit_ground
from yolo3d.model.synth.scene import BACKGROUND, FURNITURE, Scene

# HDL-64E-like elevation table (degrees), beam 0 the highest: an upper block of 32 lasers at
# 1/3 degree spacing and a lower block of 32 at about 1/2 degree, spanning +2.0 .. -24.9 deg.
HDL64_ELEVATION_DEG: tuple[float, ...] = tuple(
    float(round(v, 4)) for v in np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)]
)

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
        """B: beams, the rows of the ray grid."""
        return len(self.elevation_deg)

    @property
    def n_columns(self) -> int:
        """A: azimuth columns a revolution, the columns of the ray grid."""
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


# The world's sensor: the ground is mounted under it (street) and every frame is scanned with it
# (frame), so both read it from here.
SENSOR = Sensor()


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
    keep, t, cos = hit_ground(dirs, scene.ground, sensor.max_range)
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
        keep, t, cos = hit_boxes(dirs[ray], centre[k], half[k], rot[k])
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
            keep, t, cos = hit_cylinders(dirs[ray], c[k], scene.cyl_z[k], r[k])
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
            keep, t, cos = hit_ellipsoids(dirs[ray], c[k], scene.ell_semi[k], scene.ell_rot[k])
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
                obj=np.where((obj >= 0) | (obj == FURNITURE), obj, BACKGROUND).astype(np.int32),
                rays_total=rays_total, rays_visible=rays_visible, phase=phase)


def infer_rings(points: np.ndarray) -> np.ndarray:
    """points (N, >=3) stored ring by ring with azimuth increasing (KITTI's order) -> ring (N,).

    A new ring starts where the azimuth, taken in [0, 2 pi), wraps back towards 0."""
    az = np.arctan2(points[:, 1], points[:, 0]) % (2 * np.pi)
    wraps = np.diff(az) < -np.pi
    return np.r_[0, np.cumsum(wraps)].astype(np.int64)
