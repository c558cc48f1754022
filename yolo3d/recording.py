"""What `yolo3d detect` reads its frames from: point cloud files, folders of them, and ROS 2
recordings (MCAP `.mcap` or SQLite `.db3` bags, or a bag's folder with its metadata.yaml) ->
Frames in order, each a cloud file's bytes with its name, timestamp and frame id.

    source = open_source(Path("drive.mcap"), topic="/points")
    print(source.total)            # frames to come (for a progress bar)
    for frame in source:           # lazily: a drive is read one message at a time
        frame.data, frame.format   # bytes of a cloud file, as the server reads uploads

Every frame is a file's bytes, whatever it came from, so one reader (yolo3d.pointcloud, the
server's) reads them all, and local and remote detection read the same bytes. A
`sensor_msgs/msg/PointCloud2` message becomes a 1-D structured .npy of its scalar fields,
named as in the message: the reader then maps x, y, z and intensity / reflectivity by name,
as for a PCD.

The bags are read by rosbags (`pip install rosbags`, in the client extra), imported only when a
bag is opened. A bag's message is deserialised with the types of its own stored definitions,
falling back to ROS 2 Humble's for a bag that stores none.
"""
from __future__ import annotations

import io
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from yolo3d import pointcloud

BAG_SUFFIXES = (".mcap", ".db3")
BAG_METADATA = "metadata.yaml"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
# Files have no clock: their frames are stamped at KITTI's 10 Hz, from 0, so that a recording
# written from them plays back at the sensor's rate.
FILE_FRAME_PERIOD_NS = 100_000_000
FILE_FRAME_ID = "lidar"
# sensor_msgs/PointField datatypes -> NumPy's (ROS's numbering, 1..8).
_POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


class RecordingError(ValueError):
    """A recording (or folder) that cannot be read as frames: one sentence for the user."""


@dataclass(frozen=True)
class Frame:
    """One cloud to detect in: data, the bytes of a cloud file in `format` (one of
    yolo3d.pointcloud.FORMATS); name (a file's stem, a message's
    index as 000042); index from 0; stamp_ns, the sensor's time (a message's header stamp, a
    file's index at 10 Hz); log_time_ns, when it was recorded (a bag's receive time; the stamp
    for a file); frame_id (the message's, "lidar" for a file); topic (None for a file); path,
    the file (None for a message)."""

    data: bytes
    format: str
    name: str
    index: int
    stamp_ns: int
    log_time_ns: int
    frame_id: str
    topic: str | None = None
    path: Path | None = None


@dataclass
class Source:
    """Frames in order (iterate once) and how many there are (total, for a progress bar);
    kind is "files" or "bag"; description says what was opened, for messages; files, the
    files of a "files" source in their order. A context
    manager: leaving it closes the recording, read to its end or not."""

    frames: Generator[Frame, None, None]
    total: int
    kind: str
    description: str
    files: list[Path] = field(default_factory=list)
    _close: Callable[[], None] = lambda: None

    def __iter__(self) -> Iterator[Frame]:
        return self.frames

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.frames.close()
        self._close()


def is_bag(path: Path) -> bool:
    """Whether path is a ROS 2 recording: a .mcap / .db3 file, or a folder with metadata.yaml."""
    return (path.is_file() and path.suffix.lower() in BAG_SUFFIXES) or (
        path.is_dir() and (path / BAG_METADATA).is_file())


def open_source(inputs: list[Path], topic: str | None = None,
                input_format: str | None = None) -> Source:
    """The command's inputs -> their frames. inputs: cloud files, and/or folders of them (their
    .bin / .pcd / .ply / .npy / .npz files, by name), or one ROS 2 recording (then nothing else);
    topic: the recording's PointCloud2 topic (None: its only one); input_format: read every
    file as this format, whatever its suffix. RecordingError for what cannot be read."""
    bags = [p for p in inputs if is_bag(p)]
    if bags:
        if len(inputs) > 1:
            raise RecordingError(f"{bags[0]} is a recording: give it alone (one recording per "
                                 "run, so its frames keep one clock)")
        if input_format is not None:
            raise RecordingError("--input-format is for point cloud files; a recording's "
                                 "PointCloud2 messages name their own fields")
        return _bag_source(bags[0], topic)
    if topic is not None:
        raise RecordingError("--topic is for a ROS 2 recording (.mcap, .db3 or a bag folder); "
                             "the inputs are point cloud files")
    files = _cloud_files(inputs)
    return Source(_file_frames(files, input_format), len(files), "files",
                  f"{len(files)} file{'s' if len(files) != 1 else ''}", files)


def _cloud_files(inputs: list[Path]) -> list[Path]:
    """Files as given, folders expanded to their cloud files sorted by name."""
    files: list[Path] = []
    for p in inputs:
        if p.is_dir():
            found = sorted(f for f in p.iterdir()
                           if f.is_file() and pointcloud.format_of_path(f) is not None)
            if not found:
                raise RecordingError(f"folder {p} holds no point cloud files (.bin, .pcd, .ply, "
                                     ".npy, .npz) and is not a ROS 2 bag (no metadata.yaml)")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise RecordingError(f"no such file: {p}")
    return files


def _file_frames(files: list[Path], input_format: str | None) -> Iterator[Frame]:
    for i, f in enumerate(files):
        # An unknown suffix is a KITTI .bin, as it always was for `yolo3d detect`.
        fmt = input_format or pointcloud.format_of_path(f) or pointcloud.BIN
        stamp = i * FILE_FRAME_PERIOD_NS
        yield Frame(f.read_bytes(), fmt, f.stem, i, stamp, stamp, FILE_FRAME_ID, path=f)


# ---- ROS 2 bags (rosbags) -----------------------------------------------------------------

def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as e:
        raise ImportError(f"reading ROS 2 bags needs rosbags ({e}): pip install "
                          f"'{pointcloud.EXTRA}'", name="rosbags") from None
    return AnyReader, get_typestore(Stores.ROS2_HUMBLE)


def bag_topics(path: Path) -> dict[str, tuple[str, int]]:
    """A recording -> {topic: (message type, message count)}."""
    reader_cls, typestore = _rosbags()
    with _open_bag(reader_cls, typestore, path) as reader:
        topics: dict[str, tuple[str, int]] = {}
        for c in reader.connections:
            _, count = topics.get(c.topic, (c.msgtype, 0))
            topics[c.topic] = (c.msgtype, count + c.msgcount)
        return topics


def _open_bag(reader_cls, typestore, path: Path):
    try:
        return reader_cls([path], default_typestore=typestore)
    except Exception as e:  # rosbags raises its own errors for a file it cannot open
        raise RecordingError(f"{path} cannot be read as a ROS 2 bag: {e}") from None


def _bag_source(path: Path, topic: str | None) -> Source:
    reader_cls, typestore = _rosbags()
    reader = _open_bag(reader_cls, typestore, path)
    try:
        reader.open()
    except Exception as e:
        raise RecordingError(f"{path} cannot be read as a ROS 2 bag: {e}") from None
    try:
        clouds = sorted({c.topic for c in reader.connections if c.msgtype == POINTCLOUD2})
        if topic is None:
            if len(clouds) != 1:
                raise RecordingError(
                    f"{path} has {'no' if not clouds else len(clouds)} {POINTCLOUD2} topics"
                    f"{': ' + ', '.join(clouds) if clouds else ''}; "
                    + ("name one with --topic" if clouds else "nothing to detect in"))
            topic = clouds[0]
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise RecordingError(f"{path} has no topic {topic}; its {POINTCLOUD2} topics: "
                                 f"{', '.join(clouds) or 'none'}")
        if any(c.msgtype != POINTCLOUD2 for c in conns):
            raise RecordingError(f"{path}: topic {topic} carries {conns[0].msgtype}, not "
                                 f"{POINTCLOUD2}")
    except BaseException:
        reader.close()
        raise
    total = sum(c.msgcount for c in conns)
    close = _once(reader.close)
    return Source(_bag_frames(reader, conns, topic, close), total, "bag",
                  f"{path}: {topic}, {total} message{'s' if total != 1 else ''}", close)


def _bag_frames(reader, conns, topic: str, close: Callable[[], None]) -> Iterator[Frame]:
    try:
        for i, (conn, log_time, raw) in enumerate(reader.messages(connections=conns)):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as e:
                raise RecordingError(f"{topic} message {i} cannot be deserialised: {e}") from None
            cloud = _model_fields(pointcloud2_array(msg, f"{topic} message {i}"))
            stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
            yield Frame(npy_bytes(cloud), pointcloud.NPY, f"{i:06d}", i, stamp, int(log_time),
                        str(msg.header.frame_id), topic=topic)
    finally:
        close()


def _once(close: Callable[[], None]) -> Callable[[], None]:
    """close, callable any number of times: the frames' end and the Source's close may both
    get there, and rosbags refuses to close a reader twice."""
    done = []

    def close_once() -> None:
        if not done:
            done.append(True)
            close()

    return close_once


def pointcloud2_array(msg, what: str = "the PointCloud2") -> np.ndarray:
    """A sensor_msgs/msg/PointCloud2 (height x width points of point_step bytes, rows row_step
    apart) -> a 1-D structured array (height * width,) of its scalar fields, by name (fields
    of count > 1 are left out). RecordingError when its sizes do not add up."""
    height, width = int(msg.height), int(msg.width)
    step, row_step = int(msg.point_step), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if width * step > row_step or height * row_step > len(data):
        raise RecordingError(f"{what}: {height} x {width} points of {step} bytes in rows of "
                             f"{row_step} bytes need {height * row_step} bytes, it holds "
                             f"{len(data)}")
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        kind = _POINTFIELD_TYPES.get(int(f.datatype))
        if kind is None:
            raise RecordingError(f"{what}: field {f.name!r} has datatype {f.datatype}, not one "
                                 "of PointField's 1..8")
        if int(f.count) != 1 or f.name in names:
            continue
        if int(f.offset) + np.dtype(kind).itemsize > step:
            raise RecordingError(f"{what}: field {f.name!r} at byte {f.offset} runs past the "
                                 f"point's {step} bytes")
        names.append(f.name)
        formats.append(order + kind)
        offsets.append(int(f.offset))
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    if height * width == 0:
        return np.zeros(0, dtype=_packed(dtype))
    # Rows may carry padding past width * point_step: cut it off, then view the points.
    rows = data[:height * row_step].reshape(height, row_step)[:, :width * step]
    return np.ascontiguousarray(rows).view(dtype).reshape(-1)


def _model_fields(cloud: np.ndarray) -> np.ndarray:
    """A structured cloud (N,) -> only the fields the reader may use (x, y, z and those named
    as a reflectance), so an Ouster's nine fields do not all travel; every field when x, y or
    z is missing, so the reader's refusal names them."""
    wanted = {*pointcloud.XYZ, *pointcloud.REFLECTANCE_NAMES}
    keep = [n for n in cloud.dtype.names if n.lower() in wanted]
    if len({n.lower() for n in keep} & set(pointcloud.XYZ)) < len(pointcloud.XYZ):
        return cloud
    return cloud[keep]


def _packed(dtype: np.dtype) -> np.dtype:
    return np.dtype([(n, dtype.fields[n][0]) for n in dtype.names])


def npy_bytes(array: np.ndarray) -> bytes:
    """An array -> the bytes of its .npy file (a structured array's padding is dropped, so
    the file holds only the named fields)."""
    if array.dtype.names is not None:
        array = array.astype(_packed(array.dtype))
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()
