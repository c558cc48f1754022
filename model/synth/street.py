"""The street a frame is set in (NumPy only): a straight road with lanes, parking strips and
perhaps a cross street; the ground under it; kerbs, sidewalks, buildings, fences and hedges,
poles, trees and bushes; parked rows, traffic, pedestrians and cyclists. `build_scene` samples
all of it for one frame, in a fixed order of draws. Optionally street furniture too (bicycle
racks with riderless bicycles, bins, bollards, cabinets, low walls, skips, advertising columns):
unlabelled clutter of the sizes of the labelled classes, drawn from a generator of its own so
the street and its objects are those of the frame without it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from yolo3d.model import iou
from yolo3d.model.synth.parts import SIZES, Placer, bicycle_parts, place
from yolo3d.model.synth.scene import FURNITURE, Ground, SceneBuilder
from yolo3d.model.synth.sensor import SENSOR

SCENE_TYPES = ("city", "residential", "road")
SCENE_WEIGHTS = (0.35, 0.45, 0.20)
WORLD_S = (-60.0, 100.0)  # extent of the street along the road, m from the sensor
HILL_PROBABILITY = 0.7  # share of frames whose road rises or dips ahead
HILL_START = (0.0, 50.0)  # m ahead of the sensor where the vertical curve begins
HILL_LENGTH = (15.0, 60.0)  # m over which the grade changes
HILL_GRADE_SIGMA, HILL_GRADE_MAX = 0.03, 0.08  # change of grade (dz/ds), normal, clipped
HILL_RISE_MAX, HILL_RISE_AT = 1.2, 70.0  # m: the most a hill lifts or drops the road, by 70 m


# ---- the road and the ground under it --------------------------------------------------------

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
        """Whether along-road position s (m) lies on the cross street, widened by margin."""
        return self.cross_s is not None and abs(s - self.cross_s) < self.cross_half + margin


def _sample_road(kind: str, rng: np.random.Generator) -> _Road:
    """A road of scene type `kind`, centred so that the sensor's lane lies at lateral 0."""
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
    """The ground under `road`: about the sensor's height below it, tilted, curved and rippled,
    with a hill or dip ahead in HILL_PROBABILITY of frames, painted with the road's bands."""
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


# ---- kerbs, sidewalks and what stands beside the road ----------------------------------------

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


def _street(sb: SceneBuilder, pl: Placer, road: _Road, kind: str, rng: np.random.Generator):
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
    """A trunk and a porous crown standing on the ground at (x, y)."""
    zg = float(ground.height(np.float64(x), np.float64(y)))
    trunk = rng.uniform(1.8, 3.5)
    r = rng.uniform(1.2, 3.2)
    sb.cylinder(x, y, zg - 0.1, zg + trunk + r * 0.5, rng.uniform(0.1, 0.25), albedo=float(rng.uniform(0.3, 0.45)))
    sb.ellipsoid((x, y, zg + trunk + 0.8 * r), (r, r * rng.uniform(0.8, 1.2), r * rng.uniform(0.8, 1.3)),
                 yaw=rng.uniform(0, np.pi), albedo=float(rng.uniform(0.35, 0.55)), porosity=0.35)


# ---- street furniture: clutter the size of the labelled classes, never labelled ------------

def _furniture(sb: SceneBuilder, pl: Placer, road: _Road, kind: str, rng: np.random.Generator):
    """Street furniture on both sidewalks (and skips in the parking strips). Each piece's
    footprint, 0.3 m wider all round, keeps clear of every labelled object's box and of the
    furniture before it; not of buildings and trees (primitives may touch: the nearest hit
    wins). Real false positives sit on exactly such things: bicycle racks and bins read as
    cyclists and pedestrians, skips and low walls as cars."""
    ground = sb.ground

    def box(*args, **kw) -> None:  # every piece under the FURNITURE id, so it can be told apart
        sb.box(*args, **kw, obj=FURNITURE)

    def cylinder(*args, **kw) -> None:
        sb.cylinder(*args, **kw, obj=FURNITURE)

    taken = [iou.lidar_to_bev(np.array(pl.boxes, dtype=np.float64).reshape(-1, 7))]

    def fits(s: float, u: float, along: float, across: float) -> bool:
        """Whether a footprint centred at road (s, u), `along` x `across` m, is free; if so,
        it is taken."""
        x, y = road.to_xy(s, u)
        rect = np.array([[float(x), float(y), along + 0.6, across + 0.6, road.psi]])
        if (iou.rect_intersection_area(rect, np.concatenate(taken)) > 0).any():
            return False
        taken.append(rect)
        return True

    def zg(x, y) -> float:
        return float(ground.height(np.float64(x), np.float64(y)))

    s_lo, s_hi = -40.0, 80.0
    tries = {"city": (12, 28), "residential": (6, 16), "road": (1, 5)}[kind]
    for side in (-1, 1):
        for _ in range(int(rng.integers(*tries))):
            s = float(rng.uniform(s_lo, s_hi))
            what = str(rng.choice(["rack", "bin", "bollards", "cabinet", "wall", "column"],
                                  p=[0.25, 0.25, 0.15, 0.15, 0.12, 0.08]))
            # Across the sidewalk: a share of its width from the kerb.
            u = side * (road.half + road.sidewalk * float(rng.uniform(0.2, 0.85)))
            if road.in_cross(s, 3.0):
                continue
            x, y = road.to_xy(s, u)
            if what == "rack":  # inverted U hoops across the road, most with a bicycle
                hoops, pitch = int(rng.integers(3, 9)), float(rng.uniform(0.7, 1.0))
                if not fits(s + hoops * pitch / 2, u, hoops * pitch, 1.8):
                    continue
                for k in range(hoops):
                    hs = s + (k + 0.5) * pitch
                    for du in (-0.3, 0.3):
                        hx, hy = road.to_xy(hs, u + du)
                        cylinder(hx, hy, zg(hx, hy) - 0.05, zg(hx, hy) + 0.8, 0.025, albedo=0.5)
                    hx, hy = road.to_xy(hs, u)
                    box((hx, hy, zg(hx, hy) + 0.8), (0.05, 0.65, 0.05), yaw=road.psi, albedo=0.5)
                    if rng.random() < 0.6:
                        # Parked without a rider, which KITTI does not label a Cyclist.
                        bx, by = road.to_xy(hs + 0.15, u + float(rng.normal(0, 0.1)))
                        yaw = (road.psi + np.pi / 2 + float(rng.normal(0, 0.1))
                               + np.pi * float(rng.random() < 0.5))
                        pl.clutter(float(bx), float(by), yaw,
                                   bicycle_parts(float(rng.uniform(1.6, 1.8)), 0.6), 0.0,
                                   obj=FURNITURE)
            elif what == "bollards":  # a row at the kerb
                count, gap = int(rng.integers(3, 10)), float(rng.uniform(1.2, 2.5))
                u = side * (road.half + 0.3)
                if not fits(s + (count - 1) * gap / 2, u, (count - 1) * gap + 0.2, 0.2):
                    continue
                r, top = float(rng.uniform(0.05, 0.1)), float(rng.uniform(0.8, 1.1))
                alb = float(rng.uniform(0.3, 0.8))
                for k in range(count):
                    bx, by = road.to_xy(s + k * gap, u)
                    cylinder(bx, by, zg(bx, by) - 0.05, zg(bx, by) + top, r, albedo=alb)
            elif what == "bin":
                r = float(rng.uniform(0.22, 0.35))
                if not fits(s, u, 2 * r, 2 * r):
                    continue
                cylinder(x, y, zg(x, y) - 0.05, zg(x, y) + float(rng.uniform(0.8, 1.15)), r,
                         albedo=float(rng.uniform(0.1, 0.5)))
            elif what == "cabinet":  # a utility cabinet, a pedestrian's height
                l, w, h = float(rng.uniform(0.5, 1.3)), float(rng.uniform(0.3, 0.6)), float(rng.uniform(1.0, 1.7))
                if not fits(s, u, l, w):
                    continue
                box((x, y, zg(x, y) + h / 2 - 0.05), (l, w, h + 0.1), yaw=road.psi,
                    albedo=float(rng.uniform(0.2, 0.6)))
            elif what == "wall":  # a low wall or a wall's end, along or across the sidewalk's back
                length, hgt = float(rng.uniform(1.5, 6.0)), float(rng.uniform(0.5, 1.4))
                thick = float(rng.uniform(0.2, 0.45))
                across = bool(rng.random() < 0.5)
                u = side * (road.half + road.sidewalk + (length / 2 if across else thick))
                dims = (thick, length) if across else (length, thick)
                if not fits(s, u, *dims):
                    continue
                x, y = road.to_xy(s, u)
                box((x, y, zg(x, y) + hgt / 2 - 0.1), (*dims, hgt + 0.2), yaw=road.psi,
                    albedo=float(rng.uniform(0.25, 0.55)))
            else:  # an advertising column: a pedestrian's height, twice its girth
                r = float(rng.uniform(0.45, 0.7))
                if not fits(s, u, 2 * r, 2 * r):
                    continue
                cylinder(x, y, zg(x, y) - 0.05, zg(x, y) + float(rng.uniform(2.4, 3.0)), r,
                         albedo=float(rng.uniform(0.3, 0.7)))
    # Skips and containers in the parking strips: a car's footprint without a car's shape.
    for u in road.parking:
        for _ in range(int(rng.integers(0, 3))):
            s = float(rng.uniform(s_lo, s_hi))
            l, w, h = float(rng.uniform(2.5, 4.5)), float(rng.uniform(1.5, 2.1)), float(rng.uniform(0.9, 1.6))
            if road.in_cross(s, 3 + l / 2) or not fits(s, u, l, w):
                continue
            x, y = road.to_xy(s, u)
            box((x, y, zg(x, y) + h / 2 - 0.05), (l, w, h + 0.1), yaw=road.psi,
                albedo=float(rng.uniform(0.1, 0.5)))


# ---- traffic ---------------------------------------------------------------------------------

def _vehicle_class(rng: np.random.Generator, parked: bool) -> str:
    """A vehicle class drawn with the mix of parked (or moving) traffic."""
    p = (0.84, 0.12, 0.01, 0.03) if parked else (0.80, 0.10, 0.08, 0.02)
    return str(rng.choice(["Car", "Van", "Truck", "Misc"], p=p))



def _traffic(pl: Placer, road: _Road, kind: str, rng: np.random.Generator) -> None:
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
                place(pl, cls, x, y, yaw, rng)
            s += l + rng.uniform(0.6, 3.0)
    # Moving traffic.
    gap_range = {"city": (4, 25), "residential": (8, 45), "road": (10, 45)}[kind]
    for u, d in zip(road.lanes, road.lane_dirs):
        s = s_lo + rng.uniform(0, 15)
        while s < s_hi:
            cls = _vehicle_class(rng, parked=False)
            x, y = road.to_xy(s, u + rng.normal(0, 0.25))
            if abs(u + road.centre) > 1.5 or abs(s) > 8:  # keep the sensor's own spot free
                place(pl, cls, x, y, road.psi + (0.0 if d > 0 else np.pi) + rng.normal(0, 0.03), rng)
            s += SIZES[cls][0][0] + rng.uniform(*gap_range)
    # Cars on the cross street, queued at the junction.
    if road.cross_s is not None:
        for side in (-1, 1):
            for k in range(int(rng.integers(0, 4))):
                along = road.half + 3 + k * rng.uniform(5.5, 9)
                lat = road.cross_s + side * rng.uniform(1.2, 2.2)
                x, y = road.to_xy(lat, side * along)
                place(pl, _vehicle_class(rng, parked=False), x, y,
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
            place(pl, "Pedestrian", x, y, heading + rng.normal(0, 0.2), rng)
    if road.cross_s is not None:
        for _ in range(int(rng.integers(0, 4))):
            s = road.cross_s + rng.choice([-1, 1]) * (road.cross_half + rng.uniform(-2.0, 0.5))
            x, y = road.to_xy(s, rng.uniform(-road.half, road.half))
            place(pl, "Pedestrian", x, y, road.psi + rng.choice([-1, 1]) * np.pi / 2 + rng.normal(0, 0.2), rng)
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
        place(pl, "Cyclist", x, y, road.psi + (0.0 if d > 0 else np.pi) + rng.normal(0, 0.08), rng)


# ---- one street ------------------------------------------------------------------------------

def build_scene(rng: np.random.Generator, kind: str | None = None,
                furniture: np.random.Generator | None = None):
    """Sample a street -> (scene.Scene, boxes (K, 7) LiDAR x, y, z, l, w, h, yaw of every object,
    classes (K,) str, kind); kind None draws one of SCENE_TYPES by SCENE_WEIGHTS. furniture: a
    generator of its own for street furniture, or None for none; rng's draws are the same either
    way, so a street with furniture is the same street with more clutter."""
    if kind is None:
        kind = str(rng.choice(SCENE_TYPES, p=SCENE_WEIGHTS))
    road = _sample_road(kind, rng)
    sb = SceneBuilder(ground=_sample_ground(road, rng))
    pl = Placer(sb, sb.ground)
    _traffic(pl, road, kind, rng)  # first, so streetside clutter keeps clear of the vehicles
    _street(sb, pl, road, kind, rng)
    if furniture is not None:
        _furniture(sb, pl, road, kind, furniture)
    boxes = np.array(pl.boxes, dtype=np.float64).reshape(-1, 7)
    return sb.build(), boxes, np.array(pl.classes, dtype=object), kind
