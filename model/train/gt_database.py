"""Ground-truth sampling: a database of real labelled objects, pasted into training scenes.

Few pedestrians and cyclists are labelled in the real frames; copying them (their LiDAR points
and their box) into other training frames multiplies what the network sees of them (the idea
of SECOND's "GT sampling"). NumPy only: building reads frames with the training's own
`frames.load_frame`, so an object in the database is exactly what training would learn.

- `build_database`: every learnt object of some frames, with exactly the points
  `geometry.points_in_boxes` gives it in its own (loaded, cropped) frame, kept in that frame's
  coordinates beside its box. Objects are pasted where they were, so no transform ever touches
  the points but a shift in z: pasting is exact.
- `paste`: draws objects per class, puts each at its own place in the new scene, on this
  scene's ground, and keeps it only if its bird's-eye footprint meets no other box and that
  ground is near its own (else the place is a wall or a hedge in this scene). Scene points
  inside a pasted object go, and (config.train.gt_occlusion) so do the points it hides from the
  sensor; a pasted object loses its own points hidden behind nearer objects, and is refused if
  it would hide any point of an object already in the scene.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from yolo3d.model import geometry, kitti
from yolo3d.model.config import Config
from yolo3d.model.eval.evaluation import DIFFICULTIES, MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT
from yolo3d.model.iou import lidar_to_bev, rect_intersection_area
from yolo3d.model.train.frames import load_frame

# Bumped whenever the arrays of a saved database change meaning: an old file is refused.
DATABASE_FORMAT = 1
NO_DIFFICULTY = -1  # an object that none of the evaluation's difficulties counts


# ---- the database ----------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Database:
    """Objects of some frames, one row each.

    classes: the class names the `cls` indices refer to (a config's `classes`).
    points (P, 4) float32: every object's points, in its source frame's LiDAR frame,
        concatenated; object i holds points[offsets[i]:offsets[i + 1]].
    offsets (n + 1,) int64; boxes (n, 7) float64 LiDAR boxes (centre z); cls (n,) int64;
    difficulty (n,) int8: 0 easy, 1 moderate, 2 hard (KITTI's rules), -1 none of them;
    frame_ids (n,) str: the frame each object comes from."""

    classes: tuple[str, ...]
    points: np.ndarray
    offsets: np.ndarray
    boxes: np.ndarray
    cls: np.ndarray
    difficulty: np.ndarray
    frame_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.boxes)

    @property
    def num_points(self) -> np.ndarray:
        """(n,) int64 points of each object."""
        return np.diff(self.offsets)

    def check_classes(self, classes: tuple[str, ...]) -> None:
        """ValueError unless the database's class indices mean these classes (a config's)."""
        if tuple(self.classes) != tuple(classes):
            raise ValueError(f"its classes {list(self.classes)} are not this run's "
                             f"{list(classes)}")

    def object_points(self, i: int) -> np.ndarray:
        """(K, 4) float32 the points of object i, in its source frame."""
        return self.points[self.offsets[i]:self.offsets[i + 1]]

    def save(self, path: Path) -> None:
        """One .npz of plain arrays (loads with allow_pickle=False)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, format=np.int64(DATABASE_FORMAT), classes=np.array(self.classes, dtype=str),
                 points=self.points, offsets=self.offsets, boxes=self.boxes, cls=self.cls,
                 difficulty=self.difficulty, frame_ids=self.frame_ids.astype(str))

    def describe(self, min_points: int = 1) -> str:
        """A table: objects per class and difficulty, those with at least `min_points` points,
        and the median point count."""
        head = ["class", "objects", *DIFFICULTIES, "none", f">={min_points} pts", "median pts"]
        rows = [head]
        n = self.num_points
        for k, name in enumerate(self.classes):
            mine = self.cls == k
            by_diff = [int(np.sum(mine & (self.difficulty == d))) for d in range(len(DIFFICULTIES))]
            rows.append([name, str(int(mine.sum())), *map(str, by_diff),
                         str(int(np.sum(mine & (self.difficulty == NO_DIFFICULTY)))),
                         str(int(np.sum(mine & (n >= min_points)))),
                         f"{np.median(n[mine]):.0f}" if mine.any() else "-"])
        widths = [max(len(r[c]) for r in rows) for c in range(len(head))]
        return "\n".join("  ".join(v.rjust(w) for v, w in zip(r, widths)) for r in rows)


def load_database(path: Path) -> Database:
    """A database written by `Database.save`."""
    with np.load(Path(path), allow_pickle=False) as z:
        if "format" not in z or int(z["format"]) != DATABASE_FORMAT:
            raise ValueError(f"{path}: not a ground-truth database of format {DATABASE_FORMAT} "
                             "(rebuild it with `yolo3d gt-database`)")
        return Database(classes=tuple(str(c) for c in z["classes"]), points=z["points"],
                        offsets=z["offsets"], boxes=z["boxes"], cls=z["cls"],
                        difficulty=z["difficulty"], frame_ids=z["frame_ids"])


def kitti_difficulty(labels: kitti.Labels) -> np.ndarray:
    """Labels (N,) -> (N,) int8: the easiest difficulty whose rules (the evaluation's minimum
    2D box height, maximum occlusion and truncation) count the object, -1 where none does."""
    height = labels.bbox[:, 3] - labels.bbox[:, 1]
    out = np.full(len(labels), NO_DIFFICULTY, dtype=np.int8)
    for d in reversed(range(len(DIFFICULTIES))):  # easiest last, so it wins
        ok = ((labels.occluded <= MAX_OCCLUSION[d]) & (labels.truncated <= MAX_TRUNCATION[d])
              & (height > MIN_HEIGHT[d]))
        out[ok] = d
    return out


def _label_rows(labels: kitti.Labels, boxes: np.ndarray, names: list[str], classes, calib):
    """The row of `labels` (DontCare dropped) behind each of load_frame's learnt `boxes` (M, 7)
    -> (M,) int. load_frame keeps a subsequence of the labels and computes each box with the
    same call, so the boxes match bit for bit, in order."""
    all_boxes = geometry.camera_to_lidar_boxes(labels.location, labels.dimensions,
                                               labels.rotation_y, calib)
    rows, j = [], 0
    for i, name in enumerate(names):
        if j < len(boxes) and name == classes[j] and np.array_equal(all_boxes[i], boxes[j]):
            rows.append(i)
            j += 1
    if j != len(boxes):
        raise RuntimeError("load_frame's boxes are no longer a subsequence of the labels")
    return np.array(rows, dtype=np.int64)


def build_database(root: Path, frame_ids: list[str], config: Config,
                   progress: bool = True) -> Database:
    """Every learnt object (load_frame's boxes: config.classes, holding points) of the given
    frames, with the points inside its box. Only these frames enter: pass a training split."""
    from tqdm import tqdm

    parts, boxes, cls, diff, sources = [], [], [], [], []
    for fid in tqdm(frame_ids, desc="gt-database", disable=not progress, unit="frame"):
        frame = load_frame(root, fid, config)
        if not len(frame.boxes):
            continue
        labels = frame.labels[frame.labels.type != "DontCare"]
        names = [str(t) for t in labels.type]
        rows = _label_rows(labels, frame.boxes, names,
                           [config.classes[c] for c in frame.classes], frame.calib)
        inside = geometry.points_in_boxes(frame.points, frame.boxes)
        parts += [frame.points[inside[:, m]] for m in range(len(frame.boxes))]
        boxes.append(frame.boxes)
        cls.append(frame.classes)
        diff.append(kitti_difficulty(labels[rows]))
        sources += [fid] * len(frame.boxes)
    counts = np.array([len(p) for p in parts], dtype=np.int64)
    return Database(
        classes=tuple(config.classes),
        points=(np.concatenate(parts).astype(np.float32, copy=False) if parts
                else np.zeros((0, 4), np.float32)),
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        boxes=np.concatenate(boxes) if boxes else np.zeros((0, 7)),
        cls=np.concatenate(cls).astype(np.int64) if cls else np.zeros(0, np.int64),
        difficulty=np.concatenate(diff) if diff else np.zeros(0, np.int8),
        frame_ids=np.array(sources, dtype=str),
    )


# ---- geometry of pasting -----------------------------------------------------------------


def _local_xy(points: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """points (N, >=2), one box (7,) -> (u, v) (N,) each: along and across its heading."""
    d = np.asarray(points, dtype=np.float64)[:, :2] - box[:2]
    c, s = np.cos(box[6]), np.sin(box[6])
    return d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c


def ground_height(points: np.ndarray, box: np.ndarray, config: Config,
                  exclude: np.ndarray | None = None) -> float:
    """The ground under a box's footprint, from the scene's own points: a low percentile of z
    over a ring (config.train.gt_ground_margin wide) around the footprint. points (N, >=3),
    box (7,), exclude (N,) bool points to leave out (those of objects: they are not ground)
    -> the height, or NaN with fewer than gt_ground_min_points points in the ring."""
    t = config.train
    hl, hw = box[3] / 2, box[4] / 2
    reach = np.hypot(hl, hw) + t.gt_ground_margin * np.sqrt(2)
    # The square around the ring first: the rest of the cloud is never converted or rotated.
    near = np.flatnonzero((np.abs(points[:, 0] - box[0]) <= reach)
                          & (np.abs(points[:, 1] - box[1]) <= reach))
    if exclude is not None:
        near = near[~exclude[near]]
    u, v = _local_xy(points[near], box)
    ring = ((np.abs(u) <= hl + t.gt_ground_margin) & (np.abs(v) <= hw + t.gt_ground_margin)
            & ~((np.abs(u) <= hl) & (np.abs(v) <= hw)))
    z = np.sort(np.asarray(points[near[ring], 2], dtype=np.float64))
    if len(z) < t.gt_ground_min_points:
        return float("nan")
    # np.percentile's linear rule, written out: its generic machinery costs more than the sort.
    at = t.gt_ground_percentile / 100 * (len(z) - 1)
    lo = int(np.floor(at))
    hi = min(lo + 1, len(z) - 1)
    return float(z[lo] + (at - lo) * (z[hi] - z[lo]))


def hidden_by(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """points (N, >=3), boxes (M, 7) -> (N, M) bool: the sensor's ray to point n (from the
    LiDAR origin) passes through box m, taken as solid, before it reaches the point. Points
    inside a box are not hidden by it."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    out = np.zeros((len(pts), len(boxes)), dtype=bool)
    if not out.size:
        return out
    # Only rays passing within a box's circumscribed circle, in the bird's-eye view, towards it
    # and reaching past its near side, can meet it: the exact test runs on those pairs only.
    radius = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
    dist = np.hypot(pts[:, 0], pts[:, 1])
    cross = np.abs(pts[:, :1] * boxes[None, :, 1] - pts[:, 1:2] * boxes[None, :, 0])
    centre = np.hypot(boxes[:, 0], boxes[:, 1])
    toward = ((pts[:, :1] * boxes[None, :, 0] + pts[:, 1:2] * boxes[None, :, 1] > 0)
              | (centre <= radius)[None])  # a box around the sensor is met in every direction
    beyond = dist[:, None] >= (centre - radius)[None]
    n, m = np.nonzero((cross <= radius[None] * dist[:, None]) & toward & beyond)
    b = boxes[m]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])

    def to_box(p: np.ndarray) -> np.ndarray:  # (P, 3) LiDAR, relative to the centre -> box axes
        return np.stack([p[:, 0] * c + p[:, 1] * s, -p[:, 0] * s + p[:, 1] * c, p[:, 2]], axis=1)

    origin = to_box(-b[:, :3])
    end = to_box(pts[n] - b[:, :3])
    d = end - origin
    half = b[:, 3:6] / 2
    # Slabs: the ray is inside the box for t in [t_in, t_out]; fmin / fmax drop the NaN of a ray
    # parallel to a face, whose +-inf bounds already say whether it is between the faces.
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = (-half - origin) / d
        hi = (half - origin) / d
    t_in = np.fmin(lo, hi).max(axis=1)
    t_out = np.fmax(lo, hi).min(axis=1)
    inside = np.all(np.abs(end) <= half, axis=1)
    out[n, m] = (t_in <= t_out) & (t_out >= 0) & (t_in < 1) & ~inside
    return out


# ---- pasting ---------------------------------------------------------------------------


@dataclass
class Pasted:
    """The scene after `paste_objects`: points (N', 4) float32; boxes (M + P, 7) and classes
    (M + P,) with the P pasted objects appended; for each pasted object, `sources` (P,) its row
    in the database and `ground` (P,) the ground estimate its bottom was set on (NaN where the
    ring held too few points and the object kept its own height)."""

    points: np.ndarray
    boxes: np.ndarray
    classes: np.ndarray
    sources: np.ndarray
    ground: np.ndarray


def _draw(database: Database, rng: np.random.Generator, config: Config) -> np.ndarray:
    """Database rows to try, config.train.gt_paste[k] of class k at most (those with at least
    gt_min_points points), nearest to the sensor first -> (C,) int64."""
    counts = config.train.gt_paste
    enough = database.num_points >= config.train.gt_min_points
    picks = []
    for k, count in enumerate(counts):
        pool = np.flatnonzero((database.cls == k) & enough)
        if count and len(pool):
            picks.append(rng.choice(pool, size=min(count, len(pool)), replace=False))
    rows = np.concatenate(picks) if picks else np.zeros(0, np.int64)
    # Nearest first: a pasted object is refused if it hides one already pasted, and near
    # objects are the ones that hide others.
    dist = np.hypot(database.boxes[rows, 0], database.boxes[rows, 1])
    return rows[np.argsort(dist, kind="stable")]


def paste_objects(points: np.ndarray, boxes: np.ndarray, classes: np.ndarray,
                  ignore: np.ndarray, database: Database, rng: np.random.Generator,
                  config: Config) -> Pasted:
    """Paste database objects into a scene (see the module docstring).

    points (N, 4) float32; boxes (M, 7) learnt LiDAR boxes with classes (M,) int; ignore (K, 7)
    boxes to ignore (kept clear like the others). Draws only from `rng`; with
    config.train.gt_paste all zero it draws nothing and returns the scene as it was."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    ignore = np.asarray(ignore, dtype=np.float64).reshape(-1, 7)
    classes = np.asarray(classes, dtype=np.int64)
    nothing = Pasted(points, boxes, classes, np.zeros(0, np.int64), np.zeros(0))
    if not any(config.train.gt_paste):
        return nothing
    database.check_classes(config.classes)  # (Config itself checks gt_paste's length)
    rows = _draw(database, rng, config)
    if not len(rows):
        return nothing
    occlusion = config.train.gt_occlusion
    existing = np.concatenate([boxes, ignore])
    cand = database.boxes[rows]
    # Every footprint overlap needed, computed at once: candidates against the scene's boxes
    # and against each other.
    cand_bev = lidar_to_bev(cand)
    hits_scene = (rect_intersection_area(cand_bev, lidar_to_bev(existing)) > 0).any(axis=1)
    hits_cand = rect_intersection_area(cand_bev, cand_bev) > 0
    labelled = (geometry.points_in_boxes(points, existing).any(axis=1) if len(existing)
                else np.zeros(len(points), dtype=bool))
    protected = [points[labelled]]  # points of objects in the scene: nothing may hide them
    taken, taken_boxes, taken_points, grounds = [], [], [], []
    for i, row in enumerate(rows):
        if hits_scene[i] or hits_cand[i, taken].any():
            continue
        box = cand[i].copy()
        ground = ground_height(points, box, config, exclude=labelled)
        dz = 0.0 if np.isnan(ground) else ground - (box[2] - box[5] / 2)
        if abs(dz) > config.train.gt_max_ground_shift:
            continue
        box[2] += dz
        own = database.object_points(row).copy()
        own[:, 2] += np.float32(dz)
        if occlusion:
            own = own[~hidden_by(own, np.concatenate([existing, *taken_boxes])).any(axis=1)]
            if len(own) < config.train.gt_min_points:
                continue
            if hidden_by(np.concatenate(protected), box).any():
                continue
            protected.append(own)
        taken.append(i)
        taken_boxes.append(box[None])
        taken_points.append(own)
        grounds.append(ground)
    if not taken:
        return nothing
    new_boxes = np.concatenate(taken_boxes)
    gone = geometry.points_in_boxes(points, new_boxes).any(axis=1)
    if occlusion:
        gone |= hidden_by(points, new_boxes).any(axis=1)
    out_points = np.concatenate([points[~gone], *taken_points]).astype(points.dtype, copy=False)
    return Pasted(points=out_points, boxes=np.concatenate([boxes, new_boxes]),
                  classes=np.concatenate([classes, database.cls[rows[taken]]]),
                  sources=rows[taken], ground=np.array(grounds))


def paste(points: np.ndarray, boxes: np.ndarray, classes: np.ndarray, ignore: np.ndarray,
          database: Database, rng: np.random.Generator, config: Config):
    """`paste_objects` as (points (N', 4), boxes (M + P, 7), classes (M + P,))."""
    p = paste_objects(points, boxes, classes, ignore, database, rng, config)
    return p.points, p.boxes, p.classes
