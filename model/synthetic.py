"""A synthetic LiDAR world in the KITTI layout (NumPy only; tqdm and multiprocessing to write).

One frame: sample a street scene (road with lanes and markings, kerbs and sidewalks, buildings,
fences, poles, trees and bushes; parked rows and traffic of cars, vans, trucks and trailers,
pedestrians and cyclists built from several primitives each), ray-cast it with the simulated
HDL-64E-like sensor of `model.lidar_sim`, build a KITTI-like calib, and label every object that
camera 2 sees and the sensor hit: 2D box and truncation from the projection of its 3D box,
occlusion from the share of its rays that reached it, DontCare for those too small or far.

Everything is a function of (seed, frame index): frame i is the same whatever the number of
workers, because its generator is seeded from `SeedSequence(seed, spawn_key=(0, i))`.
"""
from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from yolo3d.model import geometry, kitti
from yolo3d.model.lidar_sim import Ground, SceneBuilder, Sensor, cast

# ---- the numbers that define the world -------------------------------------------------------

# Object sizes (l, w, h) mean and spread, close to KITTI's label statistics.
SIZES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "Car": ((3.9, 1.62, 1.53), (0.40, 0.09, 0.12)),
    "Van": ((5.1, 1.92, 2.15), (0.45, 0.12, 0.25)),
    "Truck": ((9.5, 2.55, 3.2), (2.2, 0.12, 0.35)),
    "Misc": ((3.0, 1.6, 1.6), (0.7, 0.25, 0.35)),
    "Pedestrian": ((0.80, 0.62, 1.75), (0.18, 0.08, 0.10)),
    "Cyclist": ((1.76, 0.60, 1.74), (0.14, 0.08, 0.08)),
}
SIZE_LIMITS = {"Car": ((3.0, 1.4, 1.25), (5.2, 1.95, 1.9)),
               "Van": ((4.2, 1.7, 1.8), (6.2, 2.2, 2.8)),
               "Truck": ((5.5, 2.2, 2.5), (16.0, 2.8, 4.0)),
               "Misc": ((1.5, 1.0, 0.9), (4.5, 2.2, 2.6)),
               "Pedestrian": ((0.45, 0.4, 1.45), (1.2, 0.85, 2.0)),
               "Cyclist": ((1.4, 0.45, 1.5), (2.1, 0.85, 1.95))}
SCENE_TYPES = ("city", "residential", "road")
SCENE_WEIGHTS = (0.35, 0.45, 0.20)
LABEL_MIN_HEIGHT_PX = 15.0  # below this an object becomes a DontCare region (KITTI ~20-25 px)
LABEL_MAX_DISTANCE = 80.0  # m; beyond it too (KITTI's annotators stopped about here)
LABEL_MIN_POINTS = 3  # an object needs this many points in its box to be labelled
DONTCARE_MIN_HEIGHT_PX = 4.0
# Occlusion level from the visible share v of an object's rays: v >= 0.8 -> 0, >= 0.4 -> 1, else 2.
OCCLUSION_VISIBLE = (0.8, 0.4)
WORLD_S = (-60.0, 100.0)  # extent of the street along the road, m from the sensor
HILL_PROBABILITY = 0.7  # share of frames whose road rises or dips ahead
HILL_START = (0.0, 50.0)  # m ahead of the sensor where the vertical curve begins
HILL_LENGTH = (15.0, 60.0)  # m over which the grade changes
HILL_GRADE_SIGMA, HILL_GRADE_MAX = 0.03, 0.08  # change of grade (dz/ds), normal, clipped
HILL_RISE_MAX, HILL_RISE_AT = 1.2, 70.0  # m: the most a hill lifts or drops the road, by 70 m
PART_INSET = 0.04  # m between an object's surfaces and its label box
SENSOR = Sensor()
MARKER = ".yolo3d_synth"  # written into a data set's root; lets a rerun overwrite it


# ---- calibration -------------------------------------------------------------------------------

def make_calib(rng: np.random.Generator) -> kitti.Calib:
    """A KITTI-like calib with small per-frame perturbations: a 0.54 m stereo rig, camera 2 6 cm
    left of camera 0, LiDAR about 27 cm behind and 8 cm above the cameras, axes x-fwd/y-left/z-up
    swapped to camera x-right/y-down/z-fwd."""
    f = float(rng.choice([707.05, 721.54])) * (1 + rng.normal(0, 0.002))
    cx, cy = 607.0 + rng.normal(0, 3.0), 176.0 + rng.normal(0, 4.0)
    k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])

    def proj(t):
        return k @ np.c_[np.eye(3), np.asarray(t, float)]

    p0 = proj([0, 0, 0])
    p1 = proj([-0.537, 0, 0])
    p2 = proj([0.060 + rng.normal(0, 0.002), -0.0003 + rng.normal(0, 0.0003), 0.0027])
    p3 = proj([-0.473 + rng.normal(0, 0.002), 0.003, 0.0035])
    r0 = _small_rotation(rng, 0.5)
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    r_vc = _small_rotation(rng, 0.3) @ axes
    t_vc = np.array([-0.006, -0.07, -0.29]) + rng.normal(0, [0.01, 0.008, 0.02])
    tr_vc = np.c_[r_vc, t_vc]
    tr_iv = np.c_[_small_rotation(rng, 0.5), [-0.81, 0.32, -0.80] + rng.normal(0, 0.005, 3)]
    return kitti.Calib(P0=p0, P1=p1, P2=p2, P3=p3, R0_rect=r0, Tr_velo_to_cam=tr_vc,
                       Tr_imu_to_velo=tr_iv)


def _small_rotation(rng: np.random.Generator, sigma_deg: float) -> np.ndarray:
    """(3, 3) rotation by normally distributed angles (sigma in degrees) about x, y, z."""
    ax, ay, az = np.radians(rng.normal(0, sigma_deg, 3))
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


# ---- objects built from parts -------------------------------------------------------------------

@dataclass
class _Placer:
    """Puts an object's parts, given in its own frame (x along the heading, z up from the ground
    under its centre), into the scene at (x, y, yaw). Local to one frame's construction."""

    sb: SceneBuilder
    ground: Ground
    boxes: list = field(default_factory=list)  # (7,) LiDAR boxes of labelled objects
    classes: list = field(default_factory=list)
    occupied: list = field(default_factory=list)  # (x, y, radius) of everything solid

    def free(self, x: float, y: float, r: float) -> bool:
        return all((x - ox) ** 2 + (y - oy) ** 2 >= (r + orad) ** 2 for ox, oy, orad in self.occupied)

    def object(self, cls: str, x: float, y: float, yaw: float, lwh, parts) -> int:
        """parts: list of ("box", centre, size, albedo, porosity, pitch) / ("cyl", x, y, z0, z1,
        radius, albedo) / ("ell", centre, semi, albedo, pitch), all in the object frame."""
        obj = self.sb.new_object()
        zg = float(self.ground.height(np.float64(x), np.float64(y)))
        c, s = np.cos(yaw), np.sin(yaw)

        def world(px, py, pz):
            return (x + c * px - s * py, y + s * px + c * py, zg + pz)

        for p in parts:
            if p[0] == "box":
                _, ctr, size, alb, por, pitch = p
                self.sb.box(world(*ctr), size, yaw=yaw, pitch=pitch, albedo=alb, porosity=por,
                            obj=obj)
            elif p[0] == "cyl":
                _, px, py, z0, z1, r, alb = p
                wx, wy, _ = world(px, py, 0)
                self.sb.cylinder(wx, wy, zg + z0, zg + z1, r, albedo=alb, obj=obj)
            else:
                _, ctr, semi, alb, pitch = p
                self.sb.ellipsoid(world(*ctr), semi, yaw=yaw, pitch=pitch, albedo=alb, obj=obj)
        l, w, h = lwh
        self.boxes.append((x, y, zg + h / 2, l, w, h, float(geometry.wrap_angle(yaw))))
        self.classes.append(cls)
        self.occupied.append((x, y, 0.5 * np.hypot(l, w)))
        return obj


def _paint(rng: np.random.Generator) -> float:
    """Car paint albedo: dark and mid paints dominate and return weakly, as in KITTI."""
    u = rng.random()
    if u < 0.4:
        return float(rng.uniform(0.03, 0.09))
    if u < 0.8:
        return float(rng.uniform(0.09, 0.2))
    return float(rng.uniform(0.2, 0.4))


def _wheels(l, w, radius, xs, rub=0.05):
    return [("box", (xw, sy * (w / 2 - 0.11), radius), (2 * radius, 0.2, 2 * radius), rub, 0.0, 0.0)
            for xw in xs for sy in (-1, 1)]


def _plates(l, z):
    return [("box", (sx * (l / 2 - 0.01), 0.0, z), (0.02, 0.5, 0.11), 0.9, 0.0, 0.0) for sx in (-1, 1)]


def car_parts(l, w, h, rng) -> list:
    """A car: a body, a shorter and narrower glazed cabin, a bonnet slope, wheels, plates."""
    paint = _paint(rng)
    clearance = 0.16 * h
    belt = 0.6 * h
    cab_l = l * rng.uniform(0.45, 0.55)
    cab_x = -l * rng.uniform(0.02, 0.1)
    wr = min(0.31, 0.21 * h)
    parts = [
        ("box", (0, 0, (clearance + belt) / 2), (l, w, belt - clearance), paint, 0.0, 0.0),
        ("box", (cab_x, 0, (belt + h) / 2), (cab_l, 0.86 * w, h - belt), 0.08, 0.3, 0.0),
        # The windscreen: a pitched slab between the bonnet and the roof.
        ("box", (cab_x + cab_l / 2 + 0.25, 0, belt + 0.17 * (h - belt)),
         (0.6, 0.84 * w, 0.05), 0.08, 0.3, np.radians(28)),
    ]
    return parts + _wheels(l, w, wr, (0.34 * l, -0.32 * l)) + _plates(l, clearance + 0.2)


def van_parts(l, w, h, rng) -> list:
    paint = _paint(rng)
    hood = 0.16 * l
    parts = [
        ("box", (-hood / 2, 0, (0.17 * h + h) / 2), (l - hood, w, 0.83 * h), paint, 0.0, 0.0),
        ("box", (l / 2 - hood / 2, 0, 0.17 * h + 0.19 * h), (hood, w * 0.97, 0.38 * h), paint, 0.0, 0.0),
        ("box", (l / 2 - hood - 0.02, 0, 0.72 * h), (0.04, 0.9 * w, 0.4 * h), 0.08, 0.3, 0.0),
    ]
    return parts + _wheels(l, w, 0.33, (0.36 * l, -0.33 * l)) + _plates(l, 0.45)


def truck_parts(l, w, h, rng) -> list:
    cab = min(2.3, 0.3 * l)
    cab_h = min(h, rng.uniform(2.6, 3.1))
    cargo_alb = float(rng.uniform(0.1, 0.5))
    parts = [
        ("box", (l / 2 - cab / 2, 0, (0.45 + cab_h) / 2), (cab, w, cab_h - 0.45), _paint(rng), 0.0, 0.0),
        ("box", (-cab / 2 - 0.1, 0, (1.0 + h) / 2), (l - cab - 0.2, w, h - 1.0), cargo_alb, 0.0, 0.0),
        ("box", (0, 0, 0.75), (l * 0.95, 0.9, 0.5), 0.05, 0.0, 0.0),  # chassis
    ]
    return parts + _wheels(l, w, 0.5, (l / 2 - 1.2, -l / 2 + 1.5, -l / 2 + 2.9))


def misc_parts(l, w, h, rng) -> list:
    """A trailer: a box body on a drawbar and one axle."""
    alb = float(rng.uniform(0.1, 0.45))
    body = l - 0.9
    return ([("box", (-0.45, 0, (0.4 + h) / 2), (body, w, h - 0.4), alb, 0.0, 0.0),
             ("box", (l / 2 - 0.45, 0, 0.45), (0.9, 0.12, 0.1), 0.1, 0.0, 0.0)]
            + _wheels(body, w, 0.3, (-0.45,)))


def pedestrian_parts(l, w, h, rng) -> list:
    """Legs in a walking stride, an ellipsoid torso, arms and a head."""
    cloth = float(rng.uniform(0.08, 0.5))
    skin = float(rng.uniform(0.25, 0.4))
    stride = rng.uniform(0.0, max(l - 0.3, 0.0)) / 2
    leg_r, arm_r = 0.075, 0.045
    sy = max(min(w / 2 - 0.1 - arm_r, 0.2), 0.1)
    return [
        ("cyl", stride, 0.1, 0.0, 0.48 * h, leg_r, cloth),
        ("cyl", -stride, -0.1, 0.0, 0.48 * h, leg_r, cloth),
        ("ell", (0, 0, 0.65 * h), (0.13, sy, 0.18 * h), cloth, 0.0),
        ("cyl", 0.3 * stride, sy + 0.05, 0.45 * h, 0.8 * h, arm_r, cloth),
        ("cyl", -0.3 * stride, -sy - 0.05, 0.45 * h, 0.8 * h, arm_r, cloth),
        ("ell", (0, 0, h - 0.115), (0.095, 0.085, 0.115), skin, 0.0),
    ]


def cyclist_parts(l, w, h, rng) -> list:
    """A bicycle (two wheels, frame, handlebar) and a rider leaning forward."""
    cloth = float(rng.uniform(0.08, 0.5))
    wr = 0.33
    bar_x = l / 2 - 0.42
    return [
        ("box", (l / 2 - wr, 0, wr), (2 * wr, 0.04, 2 * wr), 0.06, 0.5, 0.0),
        ("box", (-l / 2 + wr, 0, wr), (2 * wr, 0.04, 2 * wr), 0.06, 0.5, 0.0),
        ("box", (0, 0, 0.55), (l - 2 * wr, 0.05, 0.1), 0.3, 0.0, 0.0),
        ("box", (bar_x, 0, 0.98), (0.05, min(0.5, w - 0.04), 0.04), 0.3, 0.0, 0.0),
        ("cyl", -0.05, 0.12, 0.3, 0.88, 0.07, cloth),
        ("cyl", 0.05, -0.12, 0.3, 0.88, 0.07, cloth),
        ("ell", (-0.12, 0, 1.18), (0.14, 0.18, 0.3), cloth, np.radians(25)),
        ("ell", ((bar_x - 0.05) / 2, 0, 1.15), (0.27, min(0.24, w / 2 - 0.06), 0.05), cloth, np.radians(35)),
        ("ell", (0.08, 0, h - 0.12), (0.1, 0.09, 0.12), 0.3, 0.0),
    ]


_PARTS = {"Car": car_parts, "Van": van_parts, "Truck": truck_parts, "Misc": misc_parts,
          "Pedestrian": pedestrian_parts, "Cyclist": cyclist_parts}


def sample_size(cls: str, rng: np.random.Generator) -> tuple[float, float, float]:
    """(l, w, h) for a class: normal around KITTI-like means, clipped to plausible limits."""
    mean, sd = SIZES[cls]
    lo, hi = SIZE_LIMITS[cls]
    v = np.clip(rng.normal(mean, sd), lo, hi)
    return float(v[0]), float(v[1]), float(v[2])


# ---- the street --------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Road:
    """A straight road: heading psi, lateral offset of its centre line from the sensor, half width
    of the carriageway (kerb to kerb), lanes, parking strips, sidewalk width, kerb height."""

    psi: float
    centre: float
    half: float
    lanes: tuple[float, ...]  # lane centre offsets (lateral, m); > 0 is the left of the road
    lane_dirs: tuple[int, ...]  # +1 with the sensor's direction, -1 oncoming
    parking: tuple[float, ...]  # lateral offsets of parked rows
    sidewalk: float
    kerb: float
    cross_s: float | None  # along-road position of a cross street, or None
    cross_half: float

    def to_xy(self, s, u):
        """Road coordinates (along s, lateral u) -> LiDAR x, y."""
        c, sn = np.cos(self.psi), np.sin(self.psi)
        uu = np.asarray(u) + self.centre
        return c * np.asarray(s) - sn * uu, sn * np.asarray(s) + c * uu

    def in_cross(self, s, margin=0.0) -> bool:
        return self.cross_s is not None and abs(s - self.cross_s) < self.cross_half + margin


def _sample_road(kind: str, rng: np.random.Generator) -> _Road:
    lane_w = rng.uniform(3.0, 3.6)
    n = int(rng.choice([2, 2, 4] if kind != "residential" else [2, 2, 2, 4]))
    park_w = 2.2
    parked_sides = {"city": [(-1, 0.8), (1, 0.6)], "residential": [(-1, 0.9), (1, 0.8)],
                    "road": [(-1, 0.1), (1, 0.05)]}[kind]
    has_park = [side for side, p in parked_sides if rng.random() < p]
    right = -(n / 2) * lane_w - (park_w if -1 in has_park else 0.0)
    left = (n / 2) * lane_w + (park_w if 1 in has_park else 0.0)
    lanes = tuple((i - n / 2 + 0.5) * lane_w for i in range(n))
    dirs = tuple(1 if u < 0 else -1 for u in lanes)
    # The sensor drives in one of the lanes going its way; the road centre is offset from it.
    own = [u for u, d in zip(lanes, dirs) if d > 0]
    ego_u = float(rng.choice(own)) + rng.normal(0, 0.25)
    parking = tuple(([right + park_w / 2] if -1 in has_park else [])
                    + ([left - park_w / 2] if 1 in has_park else []))
    # Centre the carriageway so that the ego lane sits at lateral 0.
    mid = (left + right) / 2
    half = (left - right) / 2
    shift = -mid
    return _Road(
        psi=float(rng.normal(0, np.radians(3))),
        centre=-(ego_u + shift),
        half=half,
        lanes=tuple(u + shift for u in lanes),
        lane_dirs=dirs,
        parking=tuple(p + shift for p in parking),
        sidewalk=float(rng.uniform(2.0, 4.5) if kind != "road" else rng.uniform(1.0, 2.0)),
        kerb=float(rng.uniform(0.1, 0.17) if kind != "road" else rng.uniform(0.05, 0.12)),
        cross_s=float(rng.uniform(18, 60)) if rng.random() < (0.45 if kind != "road" else 0.1) else None,
        cross_half=float(rng.uniform(4.0, 7.0)),
    )


def _sample_ground(road: _Road, rng: np.random.Generator) -> Ground:
    waves = tuple((float(rng.uniform(0.01, 0.04)), *(2 * np.pi / rng.uniform(8, 30)
                   * np.array([np.cos(a), np.sin(a)])), float(rng.uniform(0, 2 * np.pi)))
                  for a in rng.uniform(0, np.pi, 2))
    asphalt = float(rng.uniform(0.3, 0.42))
    mark = float(rng.uniform(0.6, 0.9))
    bands = [(-road.half, road.half, asphalt, 0.0, 0.0)]
    lanes = sorted(road.lanes)
    for a, b in zip(lanes[:-1], lanes[1:]):
        m = (a + b) / 2
        solid = (len(lanes) == 4 and abs(m) < 0.1)
        bands.append((m - 0.07, m + 0.07, mark, 0.0 if solid else 9.0, 1.0 if solid else 0.35))
    for edge in (lanes[0] - 1.6, lanes[-1] + 1.6):
        if abs(edge) < road.half:
            bands.append((edge - 0.06, edge + 0.06, mark, 0.0, 1.0))
    # Vertical curves: KITTI's labelled objects at 30-70 m stand 0.3-0.8 m above or below the
    # sensor's ground plane (the real sample frames); a hill or dip ahead of the sensor.
    hilly = rng.random() < HILL_PROBABILITY
    hill = dict(hill_along=(float(np.cos(road.psi)), float(np.sin(road.psi))),
                hill_start=float(rng.uniform(*HILL_START)), hill_length=float(rng.uniform(*HILL_LENGTH)),
                hill_grade=float(np.clip(rng.normal(0, HILL_GRADE_SIGMA), -HILL_GRADE_MAX, HILL_GRADE_MAX)))
    # Kept within what the z range can hold: at most HILL_RISE_MAX up or down at the range's end.
    rise = Ground(**hill).height(np.float64(HILL_RISE_AT), np.float64(0.0)) + Ground().h0
    if abs(rise) > HILL_RISE_MAX:
        hill["hill_grade"] *= HILL_RISE_MAX / abs(rise)
    if not hilly:
        hill["hill_grade"] = 0.0
    return Ground(
        **hill,
        h0=float(SENSOR.height + rng.normal(0, 0.03)),
        slope=tuple(float(v) for v in rng.normal(0, 0.01, 2)),
        curvature=float(rng.normal(0, 2e-5)),
        waves=waves,
        albedo=float(rng.uniform(0.4, 0.55)),  # verges and grass off the road
        origin=tuple(float(v) for v in road.to_xy(0.0, 0.0)),
        across=(-float(np.sin(road.psi)), float(np.cos(road.psi))),
        bands=tuple(bands),
    )


def _slab(sb: SceneBuilder, ground: Ground, road: _Road, s0, s1, u0, u1, top, albedo,
          depth=0.15) -> None:
    """A slab following the ground (sidewalk, kerb): from s0..s1 along, u0..u1 across, `top` m
    above the ground, reaching `depth` below it so no gap opens on the undulations."""
    sc, uc = (s0 + s1) / 2, (u0 + u1) / 2
    x, y = road.to_xy(sc, uc)
    zg = float(ground.height(np.float64(x), np.float64(y)))
    gx, gy = ground.gradient(np.float64(x), np.float64(y))
    c, sn = np.cos(road.psi), np.sin(road.psi)
    g_s, g_u = gx * c + gy * sn, -gx * sn + gy * c
    sb.box((x, y, zg + (top - depth) / 2), (s1 - s0, u1 - u0, top + depth), yaw=road.psi,
           pitch=-float(np.arctan(g_s)), roll=float(np.arctan(g_u)), albedo=albedo)


def _street(sb: SceneBuilder, pl: _Placer, road: _Road, kind: str, rng: np.random.Generator):
    """Kerbs and sidewalks, buildings, fences, poles, trees and bushes on both sides."""
    ground = sb.ground
    seg = 8.0
    s_lo, s_hi = WORLD_S
    walk_alb = float(rng.uniform(0.33, 0.45))
    for side in (-1, 1):
        u_in = side * road.half
        u_out = side * (road.half + road.sidewalk)
        lo_u, hi_u = min(u_in, u_out), max(u_in, u_out)
        for s0 in np.arange(s_lo, s_hi, seg):
            s1 = s0 + seg
            for a, b in _minus_cross(road, s0, s1):
                _slab(sb, ground, road, a, b, lo_u, hi_u, road.kerb, walk_alb)
        # Buildings (city: a closed row at the back of the sidewalk; residential: houses set
        # back in gardens; road: a few far ones).
        setback = {"city": rng.uniform(0.0, 1.5), "residential": rng.uniform(4.0, 12.0),
                   "road": rng.uniform(12.0, 35.0)}[kind]
        s = s_lo - 10
        while s < s_hi + 20:
            width = rng.uniform(8, 25) if kind == "city" else rng.uniform(8, 16)
            gap = {"city": rng.uniform(0, 4), "residential": rng.uniform(4, 14),
                   "road": rng.uniform(15, 60)}[kind]
            depth = rng.uniform(8, 15)
            height = rng.uniform(8, 22) if kind == "city" else rng.uniform(5, 10)
            sc = s + width / 2
            if not road.in_cross(sc, width / 2 + 1) and (kind != "road" or rng.random() < 0.5):
                u = side * (road.half + road.sidewalk + setback + depth / 2 + rng.uniform(0, 1))
                x, y = road.to_xy(sc, u)
                zg = float(ground.height(np.float64(x), np.float64(y)))
                sb.box((x, y, zg + height / 2 - 0.3), (width, depth, height + 0.3),
                       yaw=road.psi + rng.normal(0, 0.03), albedo=float(rng.uniform(0.2, 0.6)))
                pl.occupied.append((x, y, 0.5 * np.hypot(width, depth)))
            s += width + gap
        # A fence or hedge along gardens and verges.
        if kind != "city" and rng.random() < 0.7:
            hedge = rng.random() < 0.5
            u = side * (road.half + road.sidewalk + rng.uniform(0.3, 2.0))
            for s0 in np.arange(s_lo, s_hi, 12.0):
                for a, b in _minus_cross(road, s0, s0 + 12.0 - rng.uniform(0, 3)):
                    x, y = road.to_xy((a + b) / 2, u)
                    zg = float(ground.height(np.float64(x), np.float64(y)))
                    hgt = rng.uniform(0.8, 1.8)
                    sb.box((x, y, zg + hgt / 2), (b - a, rng.uniform(0.4, 0.9) if hedge else 0.06, hgt),
                           yaw=road.psi, albedo=0.45 if hedge else float(rng.uniform(0.2, 0.4)),
                           porosity=0.2 if hedge else 0.05)
        # Street lights and signs at the kerb; trees along the sidewalk.
        s = s_lo + rng.uniform(0, 20)
        while s < s_hi:
            if not road.in_cross(s, 1.5):
                u = side * (road.half + 0.5)
                x, y = road.to_xy(s, u)
                zg = float(ground.height(np.float64(x), np.float64(y)))
                if rng.random() < 0.6:
                    top = rng.uniform(6, 9)
                    sb.cylinder(x, y, zg - 0.1, zg + top, rng.uniform(0.07, 0.12), albedo=0.3)
                    ax, ay = road.to_xy(s, u - side * 0.9)
                    sb.box((ax, ay, zg + top - 0.1), (0.3, 1.8, 0.15), yaw=road.psi, albedo=0.3)
                else:
                    top = rng.uniform(2.2, 3.0)
                    sb.cylinder(x, y, zg - 0.1, zg + top, 0.04, albedo=0.3)
                    sb.box((x, y, zg + top - 0.35), (0.05, 0.65, 0.65), yaw=road.psi + np.pi / 2 * rng.integers(0, 2),
                           albedo=0.95)  # retro-reflective sign plate
                pl.occupied.append((x, y, 0.3))
            s += rng.uniform(15, 40)
        n_tree_gap = {"city": (15, 40), "residential": (7, 18), "road": (5, 14)}[kind]
        s = s_lo + rng.uniform(0, 10)
        while s < s_hi:
            u = side * (road.half + road.sidewalk * rng.uniform(0.55, 0.85)
                        + (rng.uniform(1, 10) if kind == "road" else 0.0))
            x, y = road.to_xy(s, u)
            if not road.in_cross(s, 2.0) and pl.free(x, y, 0.5):
                _tree(sb, ground, x, y, rng)
                pl.occupied.append((x, y, 0.5))
            s += rng.uniform(*n_tree_gap)
        for _ in range(int(rng.integers(0, 8 if kind != "city" else 3))):
            s = rng.uniform(s_lo, s_hi)
            u = side * (road.half + road.sidewalk + rng.uniform(0.5, 4.0))
            x, y = road.to_xy(s, u)
            zg = float(ground.height(np.float64(x), np.float64(y)))
            r = rng.uniform(0.4, 1.2)
            sb.ellipsoid((x, y, zg + 0.5 * r), (r, r * rng.uniform(0.7, 1.3), 0.8 * r),
                         yaw=rng.uniform(0, np.pi), albedo=float(rng.uniform(0.35, 0.55)), porosity=0.25)


def _minus_cross(road: _Road, s0: float, s1: float) -> list[tuple[float, float]]:
    """The parts of [s0, s1) outside the cross street."""
    if road.cross_s is None:
        return [(s0, s1)]
    a, b = road.cross_s - road.cross_half, road.cross_s + road.cross_half
    out = [(s0, min(s1, a)), (max(s0, b), s1)]
    return [(p, q) for p, q in out if q - p > 0.05]


def _tree(sb: SceneBuilder, ground: Ground, x: float, y: float, rng: np.random.Generator) -> None:
    zg = float(ground.height(np.float64(x), np.float64(y)))
    trunk = rng.uniform(1.8, 3.5)
    r = rng.uniform(1.2, 3.2)
    sb.cylinder(x, y, zg - 0.1, zg + trunk + r * 0.5, rng.uniform(0.1, 0.25), albedo=float(rng.uniform(0.3, 0.45)))
    sb.ellipsoid((x, y, zg + trunk + 0.8 * r), (r, r * rng.uniform(0.8, 1.2), r * rng.uniform(0.8, 1.3)),
                 yaw=rng.uniform(0, np.pi), albedo=float(rng.uniform(0.35, 0.55)), porosity=0.35)


def _vehicle_class(rng: np.random.Generator, parked: bool) -> str:
    p = (0.84, 0.12, 0.01, 0.03) if parked else (0.80, 0.10, 0.08, 0.02)
    return str(rng.choice(["Car", "Van", "Truck", "Misc"], p=p))


def _place(pl: _Placer, cls: str, x, y, yaw, rng) -> bool:
    l, w, h = sample_size(cls, rng)
    r = 0.5 * np.hypot(l, w) * 0.9
    if not pl.free(x, y, r) or np.hypot(x, y) < 3.5:
        return False
    # Parts are built a few centimetres inside the label box, so range noise leaves the
    # object's points inside its box, as KITTI's boxes enclose their points.
    parts = _PARTS[cls](l - 2 * PART_INSET, w - 2 * PART_INSET, h - PART_INSET, rng)
    pl.object(cls, float(x), float(y), float(yaw), (l, w, h), parts)
    return True


def _traffic(pl: _Placer, road: _Road, kind: str, rng: np.random.Generator) -> None:
    """Parked rows, moving vehicles in the lanes, pedestrians on sidewalks, cyclists."""
    s_lo, s_hi = -45.0, 85.0
    # Parked rows: bumper to bumper with gaps, some slots empty, headings with the kerb.
    for u in road.parking:
        fill = rng.uniform(0.5, 0.95)
        flip_p = 0.15 if u < 0 else 0.6
        s = s_lo + rng.uniform(0, 5)
        while s < s_hi:
            cls = _vehicle_class(rng, parked=True)
            l = SIZES[cls][0][0]
            sc = s + l / 2
            if rng.random() < fill and not road.in_cross(sc, 3 + l / 2):
                yaw = road.psi + (np.pi if rng.random() < flip_p else 0.0) + rng.normal(0, 0.03)
                x, y = road.to_xy(sc, u + rng.normal(0, 0.12))
                _place(pl, cls, x, y, yaw, rng)
            s += l + rng.uniform(0.6, 3.0)
    # Moving traffic.
    gap_range = {"city": (4, 25), "residential": (8, 45), "road": (10, 45)}[kind]
    for u, d in zip(road.lanes, road.lane_dirs):
        s = s_lo + rng.uniform(0, 15)
        while s < s_hi:
            cls = _vehicle_class(rng, parked=False)
            x, y = road.to_xy(s, u + rng.normal(0, 0.25))
            if abs(u + road.centre) > 1.5 or abs(s) > 8:  # keep the sensor's own spot free
                _place(pl, cls, x, y, road.psi + (0.0 if d > 0 else np.pi) + rng.normal(0, 0.03), rng)
            s += SIZES[cls][0][0] + rng.uniform(*gap_range)
    # Cars on the cross street, queued at the junction.
    if road.cross_s is not None:
        for side in (-1, 1):
            for k in range(int(rng.integers(0, 4))):
                along = road.half + 3 + k * rng.uniform(5.5, 9)
                lat = road.cross_s + side * rng.uniform(1.2, 2.2)
                x, y = road.to_xy(lat, side * along)
                _place(pl, _vehicle_class(rng, parked=False), x, y,
                       road.psi - side * np.pi / 2 + rng.normal(0, 0.05), rng)
    # Pedestrians: on the sidewalks, alone or in small groups, some crossing.
    n_ped = {"city": rng.integers(6, 22), "residential": rng.integers(2, 10), "road": rng.integers(0, 3)}[kind]
    for _ in range(int(n_ped)):
        side = rng.choice([-1, 1])
        s = rng.uniform(-15, 60)
        u = side * (road.half + road.sidewalk * rng.uniform(0.2, 0.8))
        heading = road.psi + (0.0 if rng.random() < 0.5 else np.pi) + rng.normal(0, 0.3)
        group = 1 if rng.random() < 0.7 else int(rng.integers(2, 5))
        for g in range(group):
            x, y = road.to_xy(s + g * rng.uniform(0.7, 1.2), u + rng.normal(0, 0.3))
            _place(pl, "Pedestrian", x, y, heading + rng.normal(0, 0.2), rng)
    if road.cross_s is not None:
        for _ in range(int(rng.integers(0, 4))):
            s = road.cross_s + rng.choice([-1, 1]) * (road.cross_half + rng.uniform(-2.0, 0.5))
            x, y = road.to_xy(s, rng.uniform(-road.half, road.half))
            _place(pl, "Pedestrian", x, y, road.psi + rng.choice([-1, 1]) * np.pi / 2 + rng.normal(0, 0.2), rng)
    # Cyclists: near the right edge of the carriageway (or on the sidewalk), with the traffic.
    n_cyc = {"city": rng.integers(3, 10), "residential": rng.integers(2, 7), "road": rng.integers(0, 4)}[kind]
    for _ in range(int(n_cyc)):
        s = rng.uniform(-5, 60)
        d = rng.choice([-1, 1])
        on_walk = rng.random() < 0.2
        edge = d * -1 * (road.half + (road.sidewalk / 2 if on_walk else -0.6))
        if not on_walk and road.parking:
            # Ride just outside a parked row.
            rows = [p for p in road.parking if np.sign(p) == np.sign(edge)]
            if rows:
                edge = rows[0] - np.sign(edge) * 1.6
        x, y = road.to_xy(s, edge + rng.normal(0, 0.2))
        _place(pl, "Cyclist", x, y, road.psi + (0.0 if d > 0 else np.pi) + rng.normal(0, 0.08), rng)


# ---- one frame ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class SynthFrame:
    """One synthetic frame.

    points (N, 4) float32 x, y, z, reflectance (LiDAR frame); ring (N,) int beam index (0 top);
    point_object (N,) int object index or -1; labels: kitti.Labels (camera frame, KITTI lines,
    labelled objects first, then DontCare); calib: kitti.Calib; boxes (K, 7) LiDAR boxes of every
    object in the scene; classes (K,) str; object_points (K,) points inside each object's own
    box; visible_share (K,) share of the object's rays that reached it (NaN when none met it);
    label_object (L,) the object index behind each label line; scene_type str;
    ground: the frame's lidar_sim.Ground (objects stand on it)."""

    points: np.ndarray
    ring: np.ndarray
    point_object: np.ndarray
    labels: kitti.Labels
    calib: kitti.Calib
    boxes: np.ndarray
    classes: np.ndarray
    object_points: np.ndarray
    visible_share: np.ndarray
    label_object: np.ndarray
    scene_type: str
    ground: Ground

    @property
    def label_boxes(self) -> np.ndarray:
        """(L', 7) LiDAR boxes of the labelled (non-DontCare) lines, in label order."""
        keep = self.labels.type != "DontCare"
        return self.boxes[self.label_object[keep]] if keep.any() else np.zeros((0, 7))


def frame_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of frame `index`: independent of any other frame and of the worker count."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0, int(index))))


def build_scene(rng: np.random.Generator, kind: str | None = None):
    """Sample a street -> (scene (lidar_sim.Scene), boxes (K, 7), classes (K,), kind)."""
    if kind is None:
        kind = str(rng.choice(SCENE_TYPES, p=SCENE_WEIGHTS))
    road = _sample_road(kind, rng)
    sb = SceneBuilder(ground=_sample_ground(road, rng))
    pl = _Placer(sb, sb.ground)
    _traffic(pl, road, kind, rng)  # first, so streetside clutter keeps clear of the vehicles
    _street(sb, pl, road, kind, rng)
    boxes = np.array(pl.boxes, dtype=np.float64).reshape(-1, 7)
    return sb.build(), boxes, np.array(pl.classes, dtype=object), kind


def occlusion_level(visible_share: np.ndarray) -> np.ndarray:
    """visible_share (K,) in [0, 1] or NaN -> KITTI occluded (K,): 0 / 1 / 2, 3 when unknown."""
    v = np.asarray(visible_share, dtype=np.float64)
    full, part = OCCLUSION_VISIBLE
    out = np.where(v >= full, 0, np.where(v >= part, 1, 2))
    return np.where(np.isnan(v), 3, out).astype(np.int64)


def make_labels(boxes: np.ndarray, classes: np.ndarray, object_points: np.ndarray,
                visible_share: np.ndarray, calib: kitti.Calib,
                image_size: tuple[int, int] = kitti.DEFAULT_IMAGE_SIZE):
    """Objects -> (kitti.Labels, label_object (L,)).

    boxes (K, 7) LiDAR; classes (K,); object_points (K,) points in each box; visible_share (K,).
    An object gets a line when its 3D box projects into image 2 and the sensor put points in it:
    its class when it is at least LABEL_MIN_HEIGHT_PX tall, within LABEL_MAX_DISTANCE and holds
    LABEL_MIN_POINTS points, else DontCare (if at least DONTCARE_MIN_HEIGHT_PX tall)."""
    if len(boxes) == 0:
        return kitti.Labels(), np.zeros(0, np.int64)
    loc, dims, ry = geometry.lidar_to_camera_boxes(boxes, calib)
    corners = geometry.camera_box_corners(loc, dims, ry)
    bbox, trunc, visible = geometry.project_boxes_to_image(corners, calib, image_size)
    alpha = geometry.alpha_from_rotation_y(ry, loc)
    height_px = bbox[:, 3] - bbox[:, 1]
    dist = np.hypot(boxes[:, 0], boxes[:, 1])
    seen = visible & (object_points > 0)
    labelled = (seen & (height_px >= LABEL_MIN_HEIGHT_PX) & (dist <= LABEL_MAX_DISTANCE)
                & (object_points >= LABEL_MIN_POINTS))
    dontcare = seen & ~labelled & (height_px >= DONTCARE_MIN_HEIGHT_PX)
    lab = np.flatnonzero(labelled)
    lab = lab[np.argsort(loc[lab, 2], kind="stable")]
    dc = np.flatnonzero(dontcare)
    dc = dc[np.argsort(loc[dc, 2], kind="stable")]
    occ = occlusion_level(visible_share)
    n_l, n_d = len(lab), len(dc)
    labels = kitti.Labels(
        type=np.array(list(classes[lab]) + ["DontCare"] * n_d, dtype=object),
        truncated=np.r_[trunc[lab], np.full(n_d, -1.0)],
        occluded=np.r_[occ[lab], np.full(n_d, -1)].astype(np.int64),
        alpha=np.r_[alpha[lab], np.full(n_d, -10.0)],
        bbox=np.r_[bbox[lab], bbox[dc]].reshape(-1, 4),
        dimensions=np.r_[dims[lab], np.full((n_d, 3), -1.0)].reshape(-1, 3),
        location=np.r_[loc[lab], np.full((n_d, 3), -1000.0)].reshape(-1, 3),
        rotation_y=np.r_[ry[lab], np.full(n_d, -10.0)],
        score=np.full(n_l + n_d, np.nan),
    )
    return labels, np.r_[lab, dc].astype(np.int64)


def generate_frame(seed: int, index: int, sensor: Sensor = SENSOR) -> SynthFrame:
    """Frame `index` of the data set of `seed`: a sampled street, its scan, calib and labels."""
    rng = frame_rng(seed, index)
    scene, boxes, classes, kind = build_scene(rng)
    calib = make_calib(rng)
    scan = cast(scene, sensor, rng)
    k = len(boxes)
    object_points = np.zeros(k, np.int64)
    if k:
        order = np.argsort(scan.obj, kind="stable")
        starts = np.searchsorted(scan.obj[order], np.arange(k + 1))
        for j in range(k):
            idx = order[starts[j]:starts[j + 1]]
            if len(idx):
                object_points[j] = int(geometry.points_in_boxes(scan.points[idx], boxes[j:j + 1]).sum())
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(scan.rays_total > 0, scan.rays_visible / np.maximum(scan.rays_total, 1), np.nan)
    labels, label_object = make_labels(boxes, classes, object_points, share, calib)
    return SynthFrame(points=scan.points, ring=scan.ring.astype(np.int64), point_object=scan.obj,
                      labels=labels, calib=calib, boxes=boxes, classes=classes,
                      object_points=object_points, visible_share=share,
                      label_object=label_object, scene_type=kind, ground=scene.ground)


# ---- the data set ------------------------------------------------------------------------------

@dataclass(frozen=True)
class SynthSummary:
    """What `generate_dataset` wrote."""

    out: Path
    frames: int
    workers: int
    seconds: float
    points_per_frame: tuple[float, int, int]  # mean, min, max
    objects: dict[str, int]  # label lines per class, DontCare included
    train: int
    val: int

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")

    def describe(self) -> str:
        mean, lo, hi = self.points_per_frame
        objs = ", ".join(f"{k} {v}" for k, v in sorted(self.objects.items(), key=lambda kv: -kv[1]))
        return (f"wrote {self.frames} frames to {self.out} (train {self.train}, val {self.val})\n"
                f"points per frame: mean {mean:.0f}, min {lo}, max {hi}\n"
                f"objects: {objs or 'none'}\n"
                f"{self.seconds:.1f} s with {self.workers} worker(s), "
                f"{self.frames_per_second:.2f} frames/s")


def _write_one(job: tuple[Path, int, int]) -> tuple[int, dict[str, int]]:
    """Generate and write one frame -> (points, label lines per class). Runs in a worker."""
    out, seed, index = job
    fr = generate_frame(seed, index)
    paths = kitti.FramePaths(out, f"{index:06d}")
    kitti.write_velodyne(paths.velodyne, fr.points)
    kitti.write_labels(paths.label, fr.labels)
    kitti.write_calib(paths.calib, fr.calib)
    types, counts = np.unique(fr.labels.type.astype(str), return_counts=True)
    return len(fr.points), {str(t): int(c) for t, c in zip(types, counts)}


def split_ids(frames: int, seed: int, val_fraction: float) -> tuple[list[str], list[str]]:
    """(train ids, val ids), sorted; a seeded random split of round(val_fraction * frames) to val."""
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(1,)))
    n_val = int(round(val_fraction * frames))
    val = set(rng.permutation(frames)[:n_val].tolist())
    ids = [f"{i:06d}" for i in range(frames)]
    return [ids[i] for i in range(frames) if i not in val], [ids[i] for i in range(frames) if i in val]


_FRAME_FILE = re.compile(r"^\d{6}\.(bin|txt)$")


def _prepare(out: Path) -> None:
    """Make the layout; refuse a non-empty folder unless an earlier synth run wrote it, whose
    frame files are then removed so no stale frames survive."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        if not (out / MARKER).exists():
            raise ValueError(f"{out} is not empty and was not written by `yolo3d synth` "
                             f"(no {MARKER} file); choose an empty or new folder")
        for sub in ("velodyne", "label_2", "calib"):
            folder = out / "training" / sub
            if folder.is_dir():
                for p in folder.iterdir():
                    if _FRAME_FILE.match(p.name):
                        p.unlink()
    for sub in ("velodyne", "label_2", "calib"):
        (out / "training" / sub).mkdir(parents=True, exist_ok=True)
    (out / "ImageSets").mkdir(parents=True, exist_ok=True)


def generate_dataset(out: Path, frames: int, seed: int, workers: int | None = None,
                     val_fraction: float = 0.5, progress: bool = True) -> SynthSummary:
    """Write `frames` synthetic frames in the KITTI layout under `out`:
    training/{velodyne,label_2,calib}/NNNNNN.{bin,txt,txt}, ImageSets/{train,val,trainval}.txt.

    workers: processes (default os.cpu_count()); frame i is identical for any worker count."""
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"frames must be an integer >= 1, got {frames!r}")
    if not 0.0 <= float(val_fraction) <= 1.0:
        raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction!r}")
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    out = Path(out)
    _prepare(out)
    (out / MARKER).write_text(f"yolo3d synth seed={seed} frames={frames}\n")
    workers = int(min(workers, frames))
    jobs = [(out, int(seed), i) for i in range(int(frames))]
    from tqdm import tqdm

    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(jobs), desc="synth", unit="frame", disable=not progress)
    if workers == 1:
        for job in jobs:
            results.append(_write_one(job))
            bar.update()
    else:
        with get_context("spawn" if os.name == "nt" else "fork").Pool(workers) as pool:
            for r in pool.imap(_write_one, jobs, chunksize=1):
                results.append(r)
                bar.update()
    bar.close()
    seconds = time.perf_counter() - t0
    train, val = split_ids(int(frames), seed, float(val_fraction))
    kitti.write_image_set(out / "ImageSets" / "train.txt", train)
    kitti.write_image_set(out / "ImageSets" / "val.txt", val)
    kitti.write_image_set(out / "ImageSets" / "trainval.txt", sorted(train + val))
    npts = np.array([r[0] for r in results])
    objects: dict[str, int] = {}
    for _, counts in results:
        for k, v in counts.items():
            objects[k] = objects.get(k, 0) + v
    return SynthSummary(out=out, frames=int(frames), workers=workers, seconds=seconds,
                        points_per_frame=(float(npts.mean()), int(npts.min()), int(npts.max())),
                        objects=objects, train=len(train), val=len(val))
