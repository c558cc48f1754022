"""The one configuration object of the detector, and its named presets.

Every number of the model lives here (docs/design.md §2-5); nothing else in the project hard-codes
a range, a voxel size, a width or an anchor. `Config` is a frozen dataclass, so a config can be
shared, hashed and written into a bundle manifest (`to_dict` / `from_dict`) without surprises.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# How each layer kind moves the output stride, as a power of two.
STRIDE_STEP = {"conv": 0, "pool": 1, "up": -1}
# The 3DNet layers of thesis Table 4.1: ("conv", kernel, filters) or ("pool",); and ("up", filters),
# not the thesis': a 2x2 stride-2 transposed conv back to the stride before the last unmatched
# pool, its output concatenated with the body's map there (a skip, as YOLOv3's route, SECOND's and
# PointPillars' necks): a fine head over a coarse body. The last 1x1 conv
# (B * (8 + K + D) filters, no BN, no activation) is the head and is added by the network itself.
PAPER_3DNET: tuple[tuple, ...] = (
    ("conv", 3, 64), ("conv", 3, 128), ("pool",),
    ("conv", 3, 128), ("conv", 1, 64), ("conv", 3, 128), ("pool",),
    ("conv", 3, 256), ("conv", 1, 128), ("conv", 3, 256), ("pool",),
    ("conv", 3, 512), ("conv", 1, 256), ("conv", 3, 512), ("conv", 1, 256), ("conv", 3, 512),
)


@dataclass(frozen=True)
class Anchor:
    """An anchor shape in the LiDAR frame: l along the heading, w across, h up; z is the centre."""

    cls: str
    l: float
    w: float
    h: float
    z: float


DEFAULT_ANCHORS: tuple[Anchor, ...] = (
    Anchor("Car", 4.0, 1.6, 1.6, -1.0),
    Anchor("Pedestrian", 0.7, 0.5, 1.7, -0.6),  # the thesis' w=1.5 is a typo (docs/design.md §3)
    Anchor("Cyclist", 2.0, 0.7, 1.6, -0.6),
)


TRAIN_PRECISIONS = ("auto", "fp32", "mixed")


@dataclass(frozen=True)
class TrainConfig:
    """How the detector is trained (docs/design.md §4): optimiser, schedule, augmentation."""

    epochs: int = 20
    batch_size: int = 4
    lr: float = 2e-3  # AdamW peak learning rate of a one-cycle schedule
    weight_decay: float = 1e-2
    warmup_fraction: float = 0.1
    grad_clip: float = 10.0  # max global gradient norm
    workers: int = 2  # DataLoader worker processes
    val_every: int = 1  # epochs between validations
    # fp32; mixed (autocast: float16 with loss scaling on CUDA, bfloat16 on a CPU); or auto:
    # mixed on CUDA, fp32 on a CPU (what every run before this option did).
    precision: str = "auto"
    crop_to_fov: bool = True  # KITTI labels only the camera's view: train on what is labelled
    # Augmentation (VoxelNet's).
    flip_probability: float = 0.5
    rotation: float = math.pi / 4  # global rotation uniform in [-rotation, rotation]
    scale: tuple[float, float] = (0.95, 1.05)
    object_shift: float = 0.25  # m, std of the per-object xy jitter
    object_rotation: float = math.pi / 20  # per-object rotation uniform in [-r, r]
    # Another road and another mounting (docs/training.md): the whole cloud raised by a normal
    # shift of this std, and tilted about the sensor's x and y axes, each uniform in [-t, t].
    z_shift: float = 0.0  # m
    tilt: float = 0.0  # rad
    # Ground-truth sampling (model/train/gt_database.py, docs/training.md): objects of a
    # database pasted into each training frame before augmentation.
    gt_paste: tuple[int, ...] = ()  # objects to try per class of Config.classes; () or 0s: off
    gt_min_points: int = 5  # a pasted object keeps at least this many LiDAR points
    # The ground under a pasted object: this percentile of z over a ring this wide around its
    # footprint, from at least this many points (else it keeps its own height). On the 92 real
    # frames the 20th percentile of a 1 m ring lies a median 6 cm from the labelled bottoms.
    gt_ground_margin: float = 1.0  # m
    gt_ground_percentile: float = 20.0
    gt_ground_min_points: int = 10
    # A place whose ground is further than this from the object's own bottom is refused: there
    # the ring is mostly a wall or a hedge, not ground (a fifth of the candidates on those
    # frames would rise above 0.5 m, and only 2 % sink that far).
    gt_max_ground_shift: float = 0.5  # m
    gt_occlusion: bool = True  # drop points a pasted object hides from the sensor


@dataclass(frozen=True)
class Config:
    """Every number of the detector. Lengths in metres, angles in radians, LiDAR frame."""

    preset: str = "paper"
    # Crop range [min, max) per axis, LiDAR frame (x forward, y left, z up).
    x_range: tuple[float, float] = (0.0, 70.4)
    y_range: tuple[float, float] = (-40.0, 40.0)
    z_range: tuple[float, float] = (-3.0, 1.0)
    voxel_size: tuple[float, float, float] = (0.1, 0.1, 0.2)  # (x, y, z)
    max_points_per_voxel: int = 8  # T
    max_voxels: int = 40000
    point_features: int = 7  # x, y, z, r and the offsets from the voxel's centroid
    # FLN: VFE(a, b) layers given by their output widths b, then FC(fln_out) + max-pool.
    vfe_widths: tuple[int, ...] = (16, 16, 16)
    fln_out: int = 16  # C
    # 3DNet body; the network appends the B * (8 + K + D) head.
    net_layers: tuple[tuple, ...] = PAPER_3DNET
    classes: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
    anchors: tuple[Anchor, ...] = DEFAULT_ANCHORS
    anchor_yaws: tuple[float, ...] = (0.0, math.pi / 2)
    # Heading bins per anchor: 0, the yaw is known modulo pi (the thesis); 2, two more head
    # channels per anchor say whether the box faces the regressed yaw or its opposite.
    direction_bins: int = 0
    # Loss (docs/design.md §4).
    lambda_coord: float = 5.0
    lambda_noobj: float = 0.5
    lambda_direction: float = 1.0
    # Hard negatives: per frame, the hard_negatives no-object predictors of highest confidence
    # (the clutter the model mistakes for objects) are also counted in a term of their own,
    # times lambda_hard; 0 leaves the thesis' loss.
    hard_negatives: int = 0
    lambda_hard: float = 2.0
    ignore_iou: float = 0.6
    # Inference (docs/design.md §5).
    score_threshold: float = 0.5
    eval_score_threshold: float = 0.05
    nms_iou: float = 0.5
    # The sensor the model expects (KITTI: HDL-64E mounted 1.73 m above the road).
    sensor_height: float = 1.73
    # Heights from the road (model/ground.py): fit the ground plane to each cloud and level it
    # to a flat road sensor_height below the sensor before voxelizing, in training and serving.
    level_ground: bool = False
    ground_cell: float = 4.0  # m, BEV cell whose lowest point is a ground candidate
    ground_inlier: float = 0.2  # m, a candidate this close to the plane refits it
    ground_max_slope: float = 0.1  # |dz/dx|, |dz/dy| of the plane (10 %)
    ground_min_cells: int = 10  # fewer candidates: the flat road
    reflectance_range: tuple[float, float] = (0.0, 1.0)
    seed: int = 0
    train: TrainConfig = TrainConfig()

    def __post_init__(self) -> None:
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ValueError(f"{name} must be (min, max) with max > min, got {(lo, hi)}")
        if any(v <= 0 for v in self.voxel_size):
            raise ValueError(f"voxel_size must be positive, got {self.voxel_size}")
        if self.direction_bins not in (0, 2):
            raise ValueError(f"direction_bins must be 0 (yaw modulo pi) or 2, got "
                             f"{self.direction_bins}")
        grid = self.grid_size
        for axis, n, size in zip("xyz", grid, self.voxel_size):
            rng = getattr(self, f"{axis}_range")
            if abs(n * size - (rng[1] - rng[0])) > 1e-6:
                raise ValueError(f"{axis}_range {rng} is not a whole number of {size} m voxels")
        missing = {c for c in self.classes} - {a.cls for a in self.anchors}
        if missing:
            raise ValueError(f"no anchor for classes {sorted(missing)}")
        if self.hard_negatives < 0 or self.lambda_hard < 0:
            raise ValueError(f"hard_negatives and lambda_hard must be >= 0, got "
                             f"{self.hard_negatives}, {self.lambda_hard}")
        if self.max_points_per_voxel < 1 or self.max_voxels < 1:
            raise ValueError("max_points_per_voxel and max_voxels must be >= 1")
        if (self.ground_cell <= 0 or self.ground_inlier <= 0 or self.ground_max_slope < 0
                or self.ground_min_cells < 3):
            raise ValueError("ground_cell, ground_inlier must be > 0, ground_max_slope >= 0 and "
                             "ground_min_cells >= 3 (a plane needs three points)")
        t = self.train
        if t.z_shift < 0 or not 0 <= t.tilt < math.pi / 4:
            raise ValueError(f"train.z_shift must be >= 0 and 0 <= train.tilt < pi/4, got "
                             f"{t.z_shift}, {t.tilt}")
        for name, ok in (("epochs", t.epochs >= 1), ("batch_size", t.batch_size >= 1),
                         ("lr", t.lr > 0), ("weight_decay", t.weight_decay >= 0),
                         ("warmup_fraction", 0 <= t.warmup_fraction < 1),
                         ("grad_clip", t.grad_clip > 0), ("workers", t.workers >= 0),
                         ("val_every", t.val_every >= 1)):
            if not ok:
                raise ValueError(f"train.{name} = {getattr(t, name)} is out of range (epochs, "
                                 "batch_size, val_every >= 1; lr, grad_clip > 0; weight_decay, "
                                 "workers >= 0; 0 <= warmup_fraction < 1)")
        if t.gt_paste and (len(t.gt_paste) != len(self.classes) or min(t.gt_paste) < 0):
            raise ValueError(f"train.gt_paste = {t.gt_paste} must be empty or one count >= 0 per "
                             f"class of {self.classes}")
        if (t.gt_min_points < 1 or t.gt_ground_margin <= 0 or t.gt_ground_min_points < 1
                or not 0 <= t.gt_ground_percentile <= 100 or t.gt_max_ground_shift < 0):
            raise ValueError("train.gt_min_points, gt_ground_min_points must be >= 1, "
                             "gt_ground_margin > 0, gt_max_ground_shift >= 0 and "
                             "0 <= gt_ground_percentile <= 100")
        depth = 0
        for layer in self.net_layers:
            kind = layer[0] if layer else None
            shape_ok = {"conv": len(layer) == 3, "pool": len(layer) == 1, "up": len(layer) == 2}
            if kind not in shape_ok or not shape_ok[kind] or not all(
                    isinstance(v, int) and v > 0 for v in layer[1:]):
                raise ValueError(f"net_layers: {list(layer)} is not ['conv', kernel, filters], "
                                 "['pool'] or ['up', filters]")
            depth += STRIDE_STEP[kind]
            if depth < 0:
                raise ValueError("net_layers: an 'up' layer needs an earlier 'pool' to undo")
        if self.train.precision not in TRAIN_PRECISIONS:
            raise ValueError(f"train.precision must be one of {', '.join(TRAIN_PRECISIONS)}, "
                             f"got {self.train.precision!r}")

    # ---- derived sizes -------------------------------------------------------------------
    @property
    def grid_size(self) -> tuple[int, int, int]:
        """(W, H, D): voxels along x, y, z."""
        return tuple(
            int(round((r[1] - r[0]) / s))
            for r, s in zip((self.x_range, self.y_range, self.z_range), self.voxel_size)
        )

    @property
    def bev_channels(self) -> int:
        """3DNet input channels: C * D."""
        return self.fln_out * self.grid_size[2]

    @property
    def output_stride(self) -> int:
        """Grid cells per head cell along x and y: 2 ** (pools - ups)."""
        return 2 ** sum(STRIDE_STEP[layer[0]] for layer in self.net_layers)

    def net_channels(self) -> list[tuple[tuple, int, int]]:
        """(layer, channels in, channels out) of every 3DNet layer in order: a pool keeps its
        input's width; an 'up' gives its filters plus those of the map it returns to (the
        input of the last pool not yet undone). The head reads the last layer's output."""
        rows, cin, skips = [], self.bev_channels, []
        for layer in self.net_layers:
            if layer[0] == "pool":
                skips.append(cin)
                cout = cin
            elif layer[0] == "up":
                cout = layer[1] + skips.pop()
            else:
                cout = layer[2]
            rows.append((layer, cin, cout))
            cin = cout
        return rows

    @property
    def output_grid(self) -> tuple[int, int]:
        """(H_out, W_out) of the head: rows along y, columns along x."""
        w, h, _ = self.grid_size
        return h // self.output_stride, w // self.output_stride

    @property
    def num_anchors_per_cell(self) -> int:
        """B = anchors per class x yaws per anchor."""
        return len(self.classes) * len(self.anchor_yaws)

    @property
    def anchor_channels(self) -> int:
        """8 + K + D per anchor: t_x, t_y, t_z, t_w, t_l, t_h, t_yaw, c, p_1..p_K, d_1..d_D."""
        return 8 + len(self.classes) + self.direction_bins

    @property
    def head_channels(self) -> int:
        """B * (8 + K + D): the anchors' channels, anchor after anchor."""
        return self.num_anchors_per_cell * self.anchor_channels

    def anchor_for(self, cls: str) -> Anchor:
        for a in self.anchors:
            if a.cls == cls:
                return a
        raise KeyError(f"no anchor for class {cls!r}; known: {[a.cls for a in self.anchors]}")

    # ---- (de)serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["net_layers"] = [list(layer) for layer in self.net_layers]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Config":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        kw = dict(d)
        for k in ("x_range", "y_range", "z_range", "voxel_size", "vfe_widths", "classes",
                  "anchor_yaws", "reflectance_range"):
            if k in kw:
                kw[k] = tuple(kw[k])
        if "net_layers" in kw:
            kw["net_layers"] = tuple(tuple(layer) for layer in kw["net_layers"])
        if "train" in kw and not isinstance(kw["train"], TrainConfig):
            t = dict(kw["train"])
            t["scale"] = tuple(t.get("scale", TrainConfig.scale))
            t["gt_paste"] = tuple(t.get("gt_paste", TrainConfig.gt_paste))  # JSON gives a list
            kw["train"] = TrainConfig(**t)
        if "anchors" in kw:
            kw["anchors"] = tuple(a if isinstance(a, Anchor) else Anchor(**a) for a in kw["anchors"])
        return cls(**kw)

    def replace(self, **changes: Any) -> "Config":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_layers(cls, preset: str, file: str | Path | None = None,
                    train: dict[str, Any] | None = None, **changes: Any) -> "Config":
        """A run's config, each layer over the one before: the named preset; a JSON file of
        fields (its "train" fields over the preset's, the others untouched); `train` fields;
        then top-level `changes` (e.g. seed). A file that is not JSON, or names an unknown
        field, is a ValueError naming it."""
        config = get_config(preset)
        if file is not None:
            text = Path(file).read_text()
            try:
                layer = json.loads(text)
            except json.JSONDecodeError as e:
                raise ValueError(f"{file}: not valid JSON ({e})") from None
            if not isinstance(layer, dict):
                raise ValueError(f"{file}: a config file holds one JSON object of fields")
            base = config.to_dict()
            merged_train = {**base["train"], **layer.pop("train", {})}
            config = cls.from_dict({**base, **layer, "train": merged_train})
        if train:  # through from_dict, which makes JSON's lists the tuples the fields hold
            base = config.to_dict()
            config = cls.from_dict({**base, "train": {**base["train"], **train}})
        return config.replace(**changes) if changes else config


def _narrow(layers: tuple[tuple, ...], divisor: int) -> tuple[tuple, ...]:
    """The same layers with every conv's filters divided by `divisor`."""
    return tuple((l[0], l[1], l[2] // divisor) if l[0] == "conv" else l for l in layers)


PRESETS: dict[str, Config] = {
    "paper": Config(),
    "fast": Config(
        preset="fast",
        voxel_size=(0.2, 0.2, 0.4),
        max_points_per_voxel=16,
        max_voxels=20000,
        # The specification's fast row halves the widths; a quarter runs in real time on a 2-core
        # CPU (benchmarks/bench_fast_preset.py, docs/fast_preset.md): 5.3 GMACs, about 73 ms on
        # onnxruntime's CPU EP in fp32 and 27 ms on the OpenVINO EP in bf16, against 133 / 34 ms
        # for the halved widths.
        net_layers=_narrow(PAPER_3DNET, 4),
    ),
}


def get_config(preset: str, **overrides: Any) -> Config:
    """The named preset, with any field overridden: `get_config("fast", max_voxels=12000)`."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[preset].replace(**overrides) if overrides else PRESETS[preset]
