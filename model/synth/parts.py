"""Labelled objects built from parts, and the sizes they are drawn at (NumPy only).

Cars, vans, trucks, trailers (Misc), pedestrians and cyclists are each a few boxes, cylinders
and ellipsoids given in the object's own frame (x along the heading, z up from the ground under
its centre): each `<class>_parts(l, w, h, rng)` returns the list of parts `Placer.object` takes.
`Placer` puts them into a `SceneBuilder` on the ground and records the label box; `place` draws
a class's size, builds its parts and places it where nothing solid stands.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from yolo3d.model import geometry
from yolo3d.model.synth.scene import BACKGROUND, Ground, SceneBuilder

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
PART_INSET = 0.04  # m between an object's surfaces and its label box


@dataclass
class Placer:
    """Puts an object's parts, given in its own frame (x along the heading, z up from the ground
    under its centre), into the scene at (x, y, yaw). Local to one frame's construction."""

    sb: SceneBuilder
    ground: Ground
    boxes: list = field(default_factory=list)  # (7,) LiDAR boxes of labelled objects
    classes: list = field(default_factory=list)
    occupied: list = field(default_factory=list)  # (x, y, radius) of everything solid

    def free(self, x: float, y: float, r: float) -> bool:
        """Whether a disc of radius r (m) at (x, y) keeps clear of everything solid placed."""
        return all((x - ox) ** 2 + (y - oy) ** 2 >= (r + orad) ** 2 for ox, oy, orad in self.occupied)

    def object(self, cls: str, x: float, y: float, yaw: float, lwh, parts) -> int:
        """parts: list of ("box", centre, size, albedo, porosity, pitch) / ("cyl", x, y, z0, z1,
        radius, albedo) / ("ell", centre, semi, albedo, pitch), all in the object frame;
        lwh: the label box's (l, w, h) -> the object's id."""
        obj = self.sb.new_object()
        zg = self._put(x, y, yaw, parts, obj)
        l, w, h = lwh
        self.boxes.append((x, y, zg + h / 2, l, w, h, float(geometry.wrap_angle(yaw))))
        self.classes.append(cls)
        self.occupied.append((x, y, 0.5 * np.hypot(l, w)))
        return obj

    def clutter(self, x: float, y: float, yaw: float, parts, radius: float,
                obj: int = BACKGROUND) -> None:
        """The same parts as `object`, but unlabelled (obj: BACKGROUND or FURNITURE); its
        footprint (a disc of `radius` m) is taken."""
        self._put(x, y, yaw, parts, obj)
        self.occupied.append((x, y, radius))

    def _put(self, x: float, y: float, yaw: float, parts, obj: int) -> float:
        """Parts into the scene at (x, y, yaw), standing on the ground -> the ground's height."""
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
        return zg


def _paint(rng: np.random.Generator) -> float:
    """Car paint albedo: dark and mid paints dominate and return weakly, as in KITTI."""
    u = rng.random()
    if u < 0.4:
        return float(rng.uniform(0.03, 0.09))
    if u < 0.8:
        return float(rng.uniform(0.09, 0.2))
    return float(rng.uniform(0.2, 0.4))


def _wheels(l, w, radius, xs, rub=0.05):
    """A pair of box wheels of `radius` at the body's sides for each axle position x in xs."""
    return [("box", (xw, sy * (w / 2 - 0.11), radius), (2 * radius, 0.2, 2 * radius), rub, 0.0, 0.0)
            for xw in xs for sy in (-1, 1)]


def _plates(l, z):
    """Bright number plates at the front and back, z above the ground."""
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
    """A van: a tall body, a short bonnet, a glazed front, wheels, plates."""
    paint = _paint(rng)
    hood = 0.16 * l
    parts = [
        ("box", (-hood / 2, 0, (0.17 * h + h) / 2), (l - hood, w, 0.83 * h), paint, 0.0, 0.0),
        ("box", (l / 2 - hood / 2, 0, 0.17 * h + 0.19 * h), (hood, w * 0.97, 0.38 * h), paint, 0.0, 0.0),
        ("box", (l / 2 - hood - 0.02, 0, 0.72 * h), (0.04, 0.9 * w, 0.4 * h), 0.08, 0.3, 0.0),
    ]
    return parts + _wheels(l, w, 0.33, (0.36 * l, -0.33 * l)) + _plates(l, 0.45)


def truck_parts(l, w, h, rng) -> list:
    """A truck: a cab, a cargo box behind it on a chassis, three axles."""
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


BAR_BACK = 0.42  # m from a bicycle's front to its handlebar (the rider's hands are there)


def bicycle_parts(l, w) -> list:
    """A bicycle alone, `l` m long, handlebar at most `w` wide: two porous wheels, the frame and
    the handlebar (a Cyclist's without its rider; parked, it is clutter)."""
    wr = 0.33
    return [
        ("box", (l / 2 - wr, 0, wr), (2 * wr, 0.04, 2 * wr), 0.06, 0.5, 0.0),
        ("box", (-l / 2 + wr, 0, wr), (2 * wr, 0.04, 2 * wr), 0.06, 0.5, 0.0),
        ("box", (0, 0, 0.55), (l - 2 * wr, 0.05, 0.1), 0.3, 0.0, 0.0),
        ("box", (l / 2 - BAR_BACK, 0, 0.98), (0.05, min(0.5, w - 0.04), 0.04), 0.3, 0.0, 0.0),
    ]


def cyclist_parts(l, w, h, rng) -> list:
    """A bicycle (two wheels, frame, handlebar) and a rider leaning forward."""
    cloth = float(rng.uniform(0.08, 0.5))
    bar_x = l / 2 - BAR_BACK
    return bicycle_parts(l, w) + [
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


def place(pl: Placer, cls: str, x, y, yaw, rng) -> bool:
    """An object of class `cls` at (x, y) heading yaw, of a drawn size, unless its footprint is
    taken or it would stand on the sensor -> whether it was placed."""
    l, w, h = sample_size(cls, rng)
    r = 0.5 * np.hypot(l, w) * 0.9
    if not pl.free(x, y, r) or np.hypot(x, y) < 3.5:
        return False
    # Parts are built a few centimetres inside the label box, so range noise leaves the
    # object's points inside its box, as KITTI's boxes enclose their points.
    parts = _PARTS[cls](l - 2 * PART_INSET, w - 2 * PART_INSET, h - PART_INSET, rng)
    pl.object(cls, float(x), float(y), float(yaw), (l, w, h), parts)
    return True

