"""Log a drive's LiDAR point clouds and detected 3D boxes for Foxglove and Rerun.

Two writers, called once per frame, in order:

- `McapSceneWriter` writes an MCAP file (foxglove-sdk). Each frame is a `foxglove.PointCloud`
  on ``/yolo3d/points`` (fields x, y, z, intensity, float32) and a `foxglove.SceneUpdate` on
  ``/yolo3d/detections`` that first deletes every earlier box, then adds one entity per box:
  a translucent cube in its class's colour, a "Car 0.87" label above it, and metadata
  ``class`` / ``score``. Open it in Foxglove (app or https://app.foxglove.dev: Open local
  file -> the .mcap) and add a 3D panel; both topics are in the frame the clouds were in.
- `RerunSceneWriter` writes a Rerun recording (rerun-sdk). Each frame sets the timelines
  ``stamp`` (the sensor time), ``frame`` (0, 1, 2, ...) and ``log_time``, then logs
  ``rr.Points3D`` coloured by reflectance at ``world/{frame_id}/points`` and ``rr.Boxes3D``
  at ``world/{frame_id}/detections``. Open it with ``rerun FILE.rrd``.

Importing this module needs numpy only; each writer imports its library when it is made
and says which package to install when that library is missing.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from yolo3d import drawing, sensor_frame

# Translucent so the points inside a box stay visible.
BOX_ALPHA = 0.4
# World-space height of a label line (m): readable from a few tens of metres away.
LABEL_FONT_SIZE_M = 0.6
# Gap between a box's top face and its label (m), so the text never sits inside the cube.
LABEL_GAP_M = 0.3

_NS_PER_S = 1_000_000_000
_U64_MAX = 2**64 - 1
_STAMP_MAX_NS = (2**32 - 1) * _NS_PER_S + _NS_PER_S - 1


@dataclass(frozen=True, eq=False)  # eq=False: element-wise == on arrays has no single truth value
class SceneBoxes:
    """M boxes in the frame `frame_id` of their cloud.

    centres (M, 3) float64 box centre x, y, z (m); sizes (M, 3) float64 l (along heading),
    w, h (m); quaternions (M, 4) float64 x, y, z, w, the box's orientation (heading = its
    local +x); names M class names; scores (M,) float 0..1. The fields are stored as
    read-only float64 copies; mismatched shapes or lengths raise ValueError.
    """

    centres: np.ndarray
    sizes: np.ndarray
    quaternions: np.ndarray
    names: list[str]
    scores: np.ndarray

    def __post_init__(self) -> None:
        centres = _frozen_float64(self.centres, "centres")
        sizes = _frozen_float64(self.sizes, "sizes")
        quaternions = _frozen_float64(self.quaternions, "quaternions")
        scores = _frozen_float64(self.scores, "scores")
        if isinstance(self.names, str):
            # A bare string would otherwise be taken as one name per character.
            raise ValueError("SceneBoxes names must be a list of class names, not one string")
        names = [str(n) for n in self.names]
        m = centres.shape[0] if centres.ndim == 2 else -1
        for field, arr, width in (("centres", centres, 3), ("sizes", sizes, 3),
                                  ("quaternions", quaternions, 4)):
            if arr.ndim != 2 or arr.shape[1] != width:
                raise ValueError(f"SceneBoxes {field} must have shape (M, {width}); got {arr.shape}")
            if arr.shape[0] != m:
                raise ValueError(
                    f"SceneBoxes fields disagree on M: centres has {m} rows, {field} has {arr.shape[0]}"
                )
        if scores.shape != (m,):
            raise ValueError(f"SceneBoxes scores must have shape ({m},); got {scores.shape}")
        if len(names) != m:
            raise ValueError(f"SceneBoxes has {m} boxes but {len(names)} names")
        for field, arr in (("centres", centres), ("sizes", sizes),
                           ("quaternions", quaternions), ("scores", scores)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"SceneBoxes {field} holds a NaN or infinity")
        # The dataclass is frozen; these assignments only swap in the validated copies.
        object.__setattr__(self, "centres", centres)
        object.__setattr__(self, "sizes", sizes)
        object.__setattr__(self, "quaternions", quaternions)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "scores", scores)

    def __len__(self) -> int:
        """The number of boxes M."""
        return len(self.names)


def _frozen_float64(value: Any, field: str) -> np.ndarray:
    """Any array-like -> a read-only float64 copy (same shape); ValueError if not numeric."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"SceneBoxes {field} is not numeric: {exc}") from None
    arr.setflags(write=False)
    return arr


def boxes_from_yaw(boxes: np.ndarray, names: Sequence[str], scores: np.ndarray,
                   transform: np.ndarray | None = None) -> SceneBoxes:
    """Detector boxes (M, 7) x, y, z (centre), l, w, h, yaw (rad about +z, CCW from +x),
    names (M,) and scores (M,) -> SceneBoxes with M boxes, in the frame the boxes are in, or,
    with transform (4, 4) (sensor -> the boxes' frame, as the service applied it), back in the
    sensor's frame (sensor_frame.boxes_to_sensor: there a box may be tilted).

    Without a transform the quaternion is (0, 0, sin(yaw/2), cos(yaw/2)) up to its sign, which
    turns the box's +x (its heading) to (cos yaw, sin yaw, 0). An empty input (size 0) gives
    an empty SceneBoxes.
    """
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.size == 0:
        arr = arr.reshape(0, 7)
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"boxes must have shape (M, 7) x, y, z, l, w, h, yaw; got {arr.shape}")
    centres, quaternions = sensor_frame.boxes_to_sensor(arr, transform)
    scores_arr = np.asarray(scores, dtype=np.float64).reshape(-1)
    return SceneBoxes(centres, arr[:, 3:6], quaternions, list(names), scores_arr)


def class_rgb(name: str) -> tuple[float, float, float]:
    """A class name -> its (3,) r, g, b in 0..1: drawing.class_colour's "#rrggbb" (OTHER_COLOUR
    for classes without one)."""
    hex_colour = drawing.class_colour(name).lstrip("#")
    return tuple(int(hex_colour[i:i + 2], 16) / 255.0 for i in (0, 2, 4))  # type: ignore[return-value]


def _check_points(points: np.ndarray) -> np.ndarray:
    """(N, 4) x, y, z, reflectance -> a C-contiguous float32 (N, 4); ValueError otherwise."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"points must have shape (N, 4) x, y, z, reflectance; got {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _check_frame(log_time_ns: int, stamp_ns: int, frame_id: str, boxes: SceneBoxes) -> None:
    """Refuse times the formats cannot hold, an empty frame_id and boxes that are not SceneBoxes."""
    # MCAP log times are u64 ns; a foxglove Timestamp has u32 seconds (up to the year 2106).
    for name, value, limit in (("log_time_ns", log_time_ns, _U64_MAX),
                               ("stamp_ns", stamp_ns, _STAMP_MAX_NS)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{name} must be an integer number of nanoseconds; got {value!r}")
        if not 0 <= int(value) <= limit:
            raise ValueError(f"{name} must be 0..{limit} ns; got {value}")
    if not isinstance(frame_id, str) or not frame_id:
        raise ValueError("frame_id must be a non-empty string (the points' coordinate frame)")
    if not isinstance(boxes, SceneBoxes):
        raise ValueError(f"boxes must be a SceneBoxes (see boxes_from_yaw); got {type(boxes).__name__}")


def _prepare_output(path: str | os.PathLike[str], overwrite: bool) -> Path:
    """The output path, its parent created; FileExistsError if it exists and overwrite is False."""
    out = Path(path)
    if out.is_dir():
        raise IsADirectoryError(f"{out} is a directory; give a file path to write the log to")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists; pass overwrite=True to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


class McapSceneWriter:
    """Writes frames (a point cloud plus its boxes) to an MCAP file for Foxglove.

    Use as a context manager, or call close(): the file is only readable once closed.
    Each writer has its own foxglove Context, so several can be open in one process,
    each writing only its own messages.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        points_topic: str = "/yolo3d/points",
        boxes_topic: str = "/yolo3d/detections",
        overwrite: bool = False,
    ) -> None:
        """Open `path` (parents created) for writing; FileExistsError if it exists and not
        `overwrite`; ImportError naming foxglove-sdk if it is not installed."""
        try:
            import foxglove
            from foxglove import channels, messages
        except ImportError as exc:
            raise ImportError(
                "McapSceneWriter needs the Foxglove SDK: pip install foxglove-sdk"
            ) from exc
        if points_topic == boxes_topic:
            raise ValueError(f"points_topic and boxes_topic must differ; both are {points_topic!r}")
        self.path = _prepare_output(path, overwrite)
        self._m = messages
        # A private context: the global one would send these messages to every other
        # open MCAP writer (and server) in the process.
        self._context = foxglove.Context()
        self._writer = foxglove.open_mcap(self.path, context=self._context, allow_overwrite=overwrite)
        self._points = channels.PointCloudChannel(points_topic, context=self._context)
        self._boxes = channels.SceneUpdateChannel(boxes_topic, context=self._context)
        m = messages
        self._fields = [
            m.PackedElementField(name=n, offset=4 * i, type=m.PackedElementFieldNumericType.Float32)
            for i, n in enumerate(("x", "y", "z", "intensity"))
        ]
        self._closed = False

    def write(self, log_time_ns: int, stamp_ns: int, frame_id: str, points: np.ndarray,
              boxes: SceneBoxes) -> None:
        """Log one frame: points (N, 4) float32 x, y, z, reflectance 0..1 in `frame_id`, and
        `boxes` (M boxes, M may be 0) in the same frame; both at log_time `log_time_ns`
        with header timestamp `stamp_ns` (ns since the epoch)."""
        if self._closed:
            raise ValueError(f"McapSceneWriter for {self.path} is closed")
        _check_frame(log_time_ns, stamp_ns, frame_id, boxes)
        pts = _check_points(points)
        m = self._m
        stamp = m.Timestamp(int(stamp_ns) // _NS_PER_S, int(stamp_ns) % _NS_PER_S)
        cloud = m.PointCloud(
            timestamp=stamp,
            frame_id=frame_id,
            # Identity pose: the points are already in frame_id.
            pose=m.Pose(position=m.Vector3(), orientation=m.Quaternion(w=1.0)),
            point_stride=16,
            fields=self._fields,
            data=pts.tobytes(),
        )
        update = m.SceneUpdate(
            # Deletions are applied before the entities of the same message, so this clears
            # the previous frame's boxes (a frame with fewer boxes leaves none behind) and
            # keeps this frame's.
            deletions=[m.SceneEntityDeletion(timestamp=stamp, type=m.SceneEntityDeletionType.All)],
            entities=[self._entity(i, stamp, frame_id, boxes) for i in range(len(boxes))],
        )
        self._points.log(cloud, log_time=int(log_time_ns))
        self._boxes.log(update, log_time=int(log_time_ns))

    def _entity(self, i: int, stamp: Any, frame_id: str, boxes: SceneBoxes) -> Any:
        """Box i of `boxes` -> a foxglove SceneEntity (a cube, a label, class/score metadata)."""
        m = self._m
        cx, cy, cz = (float(v) for v in boxes.centres[i])
        length, width, height = (float(v) for v in boxes.sizes[i])
        qx, qy, qz, qw = (float(v) for v in boxes.quaternions[i])
        name, score = boxes.names[i], float(boxes.scores[i])
        r, g, b = class_rgb(name)
        cube = m.CubePrimitive(
            pose=m.Pose(position=m.Vector3(x=cx, y=cy, z=cz),
                        orientation=m.Quaternion(x=qx, y=qy, z=qz, w=qw)),
            size=m.Vector3(x=length, y=width, z=height),
            color=m.Color(r=r, g=g, b=b, a=BOX_ALPHA),
        )
        label = m.TextPrimitive(
            # The detector turns boxes about z only, so the top face is h/2 above the centre.
            pose=m.Pose(position=m.Vector3(x=cx, y=cy, z=cz + height / 2.0 + LABEL_GAP_M),
                        orientation=m.Quaternion(w=1.0)),
            billboard=True,
            font_size=LABEL_FONT_SIZE_M,
            scale_invariant=False,
            color=m.Color(r=r, g=g, b=b, a=1.0),
            text=_label(name, score),
        )
        return m.SceneEntity(
            timestamp=stamp,
            frame_id=frame_id,
            # Unique within the frame; the All-deletion clears last frame's ids first.
            id=f"box-{i}",
            metadata=[m.KeyValuePair(key="class", value=name),
                      m.KeyValuePair(key="score", value=f"{score:.3f}")],
            cubes=[cube],
            texts=[label],
        )

    def close(self) -> None:
        """Finish the MCAP file (summary, index); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._writer.close()
        self._points.close()
        self._boxes.close()

    def __enter__(self) -> McapSceneWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _label(name: str, score: float) -> str:
    """A class name and score -> the label text, e.g. "Car 0.87"."""
    return f"{name} {score:.2f}"


# Reflectance 0..1 -> colour stops (dark blue, cyan, yellow, red): low-reflectance road
# stays dark and signs / plates stand out.
_REFLECTANCE_STOPS = np.array([0.0, 0.33, 0.66, 1.0])
_REFLECTANCE_COLOURS = np.array([[20, 30, 140], [0, 200, 220], [250, 230, 40], [230, 30, 30]], dtype=np.float64)


def reflectance_colours(reflectance: np.ndarray) -> np.ndarray:
    """(N,) reflectance (clipped to 0..1) -> (N, 3) uint8 r, g, b."""
    refl = np.clip(np.nan_to_num(np.asarray(reflectance, dtype=np.float64), nan=0.0), 0.0, 1.0)
    rgb = np.stack([np.interp(refl, _REFLECTANCE_STOPS, _REFLECTANCE_COLOURS[:, c]) for c in range(3)], axis=1)
    return np.round(rgb).astype(np.uint8)


class RerunSceneWriter:
    """Writes frames (a point cloud plus its boxes) to a Rerun .rrd file.

    Use as a context manager, or call close(): the file is only complete once closed.
    Each writer has its own RecordingStream (not the global one), so several can be open
    in one process.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        points_entity: str = "world/{frame_id}/points",
        boxes_entity: str = "world/{frame_id}/detections",
        overwrite: bool = False,
    ) -> None:
        """Open `path` (parents created) for writing; the entity paths may hold "{frame_id}".
        FileExistsError if `path` exists and not `overwrite`; ImportError naming rerun-sdk
        if it is not installed."""
        try:
            import rerun as rr
        except ImportError as exc:
            raise ImportError("RerunSceneWriter needs the Rerun SDK: pip install rerun-sdk") from exc
        self.path = _prepare_output(path, overwrite)
        self._rr = rr
        self._points_entity = points_entity
        self._boxes_entity = boxes_entity
        self._rec = rr.RecordingStream(application_id="yolo3d")
        # Rerun stamps every row with the wall clock on "log_time"; the caller's log time
        # goes there instead, so a file says when the data was logged, as the MCAP does.
        self._rec.set_log_time_enabled(False)
        self._rec.save(self.path)
        # LiDAR frames are z-up; without this the viewer guesses the up axis.
        self._rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._frame = 0
        self._closed = False

    def write(self, log_time_ns: int, stamp_ns: int, frame_id: str, points: np.ndarray,
              boxes: SceneBoxes) -> None:
        """Log one frame: points (N, 4) float32 x, y, z, reflectance 0..1 in `frame_id` and
        `boxes` (M boxes, M may be 0) in the same frame, at timelines stamp = `stamp_ns`,
        log_time = `log_time_ns` (ns since the epoch) and frame = 0, 1, 2, ..."""
        if self._closed:
            raise ValueError(f"RerunSceneWriter for {self.path} is closed")
        _check_frame(log_time_ns, stamp_ns, frame_id, boxes)
        pts = _check_points(points)
        rr, rec = self._rr, self._rec
        # datetime64 keeps nanoseconds; a float of seconds since the epoch would not.
        rec.set_time("stamp", timestamp=np.datetime64(int(stamp_ns), "ns"))
        rec.set_time("log_time", timestamp=np.datetime64(int(log_time_ns), "ns"))
        rec.set_time("frame", sequence=self._frame)
        # A leading "/" (ROS style) would give an empty path part.
        frame = frame_id.strip("/") or "frame"
        rec.log(self._points_entity.format(frame_id=frame),
                rr.Points3D(pts[:, :3], colors=reflectance_colours(pts[:, 3])))
        alpha = round(BOX_ALPHA * 255)
        colours = np.array([[round(c * 255) for c in class_rgb(n)] + [alpha] for n in boxes.names],
                           dtype=np.uint8).reshape(-1, 4)
        # Logged even when M == 0: an empty batch replaces the last frame's boxes.
        rec.log(self._boxes_entity.format(frame_id=frame), rr.Boxes3D(
            centers=boxes.centres,
            half_sizes=boxes.sizes / 2.0,
            quaternions=boxes.quaternions,
            labels=[_label(n, float(s)) for n, s in zip(boxes.names, boxes.scores)],
            colors=colours,
        ))
        self._frame += 1

    def close(self) -> None:
        """Flush everything and finish the .rrd file (footer); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._rec.flush()
        self._rec.disconnect()

    def __enter__(self) -> RerunSceneWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
