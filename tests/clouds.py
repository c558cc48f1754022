"""Real KITTI frames written in the other formats, by the libraries that own them (pypcd4 for
PCD, plyfile for PLY, numpy for .npy / .npz), with the intensity on a driver's 0..255 scale: the
inputs of the reader, service, SDK and CLI tests of the file formats."""
from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np

# kind -> (suffix, the encoding the reader reports)
KINDS = {
    "pcd-ascii": (".pcd", "ascii"),
    "pcd-binary": (".pcd", "binary"),
    "pcd-binary_compressed": (".pcd", "binary_compressed"),
    "ply-ascii": (".ply", "ascii"),
    "ply-binary": (".ply", "binary_little_endian"),
    "npy": (".npy", None),
    "npz": (".npz", None),
}
EIGHT_BIT = np.float32(255)


def kitti_points(velodyne: Path) -> np.ndarray:
    """A KITTI .bin -> points (N, 4) float32, reflectance 0..1."""
    return np.fromfile(velodyne, dtype="<f4").reshape(-1, 4)


def on_255(points: np.ndarray) -> np.ndarray:
    """points (N, 4) float32 with the reflectance on 0..255 (as most drivers write it)."""
    out = points.copy()
    out[:, 3] *= EIGHT_BIT
    return out


def structured(columns: dict[str, np.ndarray]) -> np.ndarray:
    """{name: (N,) array} -> a structured (N,) array with those fields, in that order."""
    n = len(next(iter(columns.values())))
    arr = np.empty(n, dtype=[(name, col.dtype) for name, col in columns.items()])
    for name, col in columns.items():
        arr[name] = col
    return arr


def xyzi(points: np.ndarray) -> dict[str, np.ndarray]:
    """points (N, 4) -> {x, y, z, intensity: (N,) float32}."""
    return {name: np.ascontiguousarray(points[:, i], dtype=np.float32)
            for i, name in enumerate(("x", "y", "z", "intensity"))}


def write_pcd(columns: dict[str, np.ndarray], path: Path, encoding: str,
              width: int | None = None, height: int = 1) -> Path:
    """Fields (N,) each -> a PCD in `encoding` (ascii, binary, binary_compressed); width x
    height for an organised cloud (width * height == N)."""
    from pypcd4 import Encoding, PointCloud

    cloud = PointCloud.from_points(list(columns.values()), tuple(columns),
                                   tuple(c.dtype for c in columns.values()))
    if width is not None:
        cloud.metadata = cloud.metadata.derive(width=width, height=height)
    cloud.save(path, encoding=Encoding(encoding))
    return path


def write_ply(columns: dict[str, np.ndarray], path: Path, text: bool) -> Path:
    """Fields (N,) each -> a PLY whose vertex element has them, ascii or binary."""
    from plyfile import PlyData, PlyElement

    PlyData([PlyElement.describe(structured(columns), "vertex")], text=text).write(str(path))
    return path


def write_cloud(points: np.ndarray, path: Path, kind: str) -> Path:
    """points (N, 4) float32 -> `path` written as `kind` (a key of KINDS)."""
    fmt, _, encoding = kind.partition("-")
    if fmt == "pcd":
        return write_pcd(xyzi(points), path, encoding)
    if fmt == "ply":
        return write_ply(xyzi(points), path, text=encoding == "ascii")
    if fmt == "npy":
        np.save(path, points)
    else:
        np.savez_compressed(path, points=points)
    return path


def write_all(points: np.ndarray, folder: Path, stem: str,
              kinds: tuple[str, ...] = tuple(KINDS)) -> dict[str, Path]:
    """points (N, 4) float32, reflectance 0..1 -> each of `kinds` (KINDS' keys) in `folder`,
    reflectance on 0..255: {kind: path}. Files are named <stem>_<kind><suffix>. (plyfile
    writes an ascii PLY row by row: about 7 s for a KITTI frame.)"""
    folder.mkdir(parents=True, exist_ok=True)
    scaled = on_255(points)
    return {kind: write_cloud(scaled, folder / f"{stem}_{kind}{KINDS[kind][0]}", kind)
            for kind in kinds}


# ---- bad files ----------------------------------------------------------------------------

def npy_bytes(arr: np.ndarray, **kw) -> bytes:
    """An array as the bytes of its .npy."""
    buf = io.BytesIO()
    np.save(buf, arr, **kw)
    return buf.getvalue()


def npz_bytes(**arrays) -> bytes:
    """Named arrays as the bytes of their (uncompressed) .npz."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def pcd_bytes(columns: dict[str, np.ndarray], encoding: str, tmp_path: Path) -> bytes:
    """Fields (N,) each -> the bytes of their PCD in `encoding`."""
    return write_pcd(columns, tmp_path / "x.pcd", encoding).read_bytes()


def bad_files(small: np.ndarray, tmp_path: Path) -> list[tuple[str, str, bytes, list[str]]]:
    """A few real points (N, 4) -> (case, format, bytes, words the refusal says) for every kind
    of bad file: truncated, fields missing, corrupt headers and data, wrong shapes."""
    cols = {k: small[:, i].copy() for i, k in enumerate(("x", "y", "z", "intensity"))}
    binary, compressed, ascii_ = (pcd_bytes(cols, e, tmp_path)
                                  for e in ("binary", "binary_compressed", "ascii"))
    head = compressed.index(b"binary_compressed\n") + len(b"binary_compressed\n")
    lying = compressed[:head] + struct.pack("<II", 100, 2**31) + compressed[head + 8:]
    ply_binary = write_cloud(small, tmp_path / "x.ply", "ply-binary").read_bytes()
    ascii_lines = ascii_.splitlines(keepends=True)
    return [
        ("pcd binary cut by whole rows", "pcd", binary[:-16 * 5], ["truncated PCD", "40 points"]),
        ("pcd binary cut mid-row", "pcd", binary[:-7], ["truncated PCD"]),
        ("pcd binary_compressed cut", "pcd", compressed[:-20], ["truncated PCD", "compressed"]),
        ("pcd ascii without its last lines", "pcd", b"".join(ascii_lines[:-3]),
         ["truncated PCD", "says 40 points", "holds 37"]),
        # (A cut inside the last number of an ascii file still reads, as a shorter number.)
        ("pcd ascii cut mid-line", "pcd", ascii_[:-30], ["corrupt or truncated PCD data"]),
        ("pcd header only", "pcd", binary[:binary.index(b"DATA binary") + 12], ["truncated PCD"]),
        ("pcd without z", "pcd", pcd_bytes({"x": cols["x"], "y": cols["y"], "intensity": cols["z"]},
                                      "binary", tmp_path), ["no z field", "x, y, intensity"]),
        ("pcd fields a b c", "pcd", binary.replace(b"FIELDS x y z", b"FIELDS a b c"),
         ["no x, y, z field", "a, b, c, intensity"]),
        ("pcd header without SIZE", "pcd", binary.replace(b"SIZE 4 4 4 4\n", b""),
         ["not a valid PCD header", "SIZE missing"]),
        ("pcd unknown DATA", "pcd", binary.replace(b"DATA binary", b"DATA zipped"),
         ["not a valid PCD header", "DATA"]),
        ("pcd compressed size lies", "pcd", lying, ["corrupt PCD", str(2**31)]),
        ("pcd compressed bytes broken", "pcd", compressed[:head + 8] + b"\xff" * 64
         + compressed[head + 72:], ["corrupt or truncated PCD data"]),
        ("pcd of random bytes", "pcd", np.random.default_rng(0).bytes(500), ["not a PCD file"]),
        ("pcd empty", "pcd", b"", ["not a PCD file"]),
        ("ply binary cut", "ply", ply_binary[:-10], ["corrupt or truncated PLY"]),
        ("ply without x", "ply", ply_binary.replace(b"property float x\n", b"property float q\n"),
         ["no x field", "q, y, z, intensity"]),
        ("ply without end_header", "ply", b"ply\nformat ascii 1.0\nelement vertex 1\n",
         ["not a PLY file"]),
        ("ply bad property type", "ply",
         ply_binary.replace(b"property float y", b"property wide y"),
         ["corrupt or truncated PLY"]),
        ("ply of random bytes", "ply", np.random.default_rng(1).bytes(500), ["not a PLY file"]),
        ("ply with no vertex", "ply", ply_binary.replace(b"element vertex", b"element points"),
         ["no vertex element", "points"]),
        ("npy cut", "npy", npy_bytes(small)[:-5], ["truncated .npy", "(40, 4)"]),
        ("npy of 2 columns", "npy", npy_bytes(small[:, :2]), ["shape (40, 2)", "(N, 3)"]),
        ("npy 1-D", "npy", npy_bytes(small[:, 0]), ["shape (40,)"]),
        ("npy of objects", "npy", npy_bytes(np.array([None, 1], dtype=object), allow_pickle=True),
         ["Python objects"]),
        ("npy of strings", "npy", npy_bytes(np.array([["a", "b", "c"]])),
         ["points must be numbers"]),
        ("npy of random bytes", "npy", np.random.default_rng(2).bytes(300),
         ["not a readable .npy"]),
        ("npz of two arrays", "npz", npz_bytes(a=small, b=small), ["2 arrays", "a, b", "'points'"]),
        ("npz cut", "npz", npz_bytes(points=small)[:-30], ["not an .npz file", "cut short"]),
        ("npz holding an npy", "npz", npy_bytes(small), ["single .npy array", "send it as npy"]),
        ("npz of random bytes", "npz", np.random.default_rng(3).bytes(300), ["not an .npz file"]),
        ("bin not whole rows", "bin", small.tobytes()[:-3], ["not a whole number of points"]),
    ]


# ---- ROS 2 bags (rosbags) -----------------------------------------------------------------

POINTS_TOPIC = "/velodyne_points"
BAG_FRAME_ID = "velo_link"
FIELD_FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32


def pointcloud2(points: np.ndarray, stamp_ns: int, frame_id: str = BAG_FRAME_ID, *,
                height: int = 1, row_padding: int = 0, names=("x", "y", "z", "intensity"),
                extra_field: bool = False):
    """points (N, 4) float32 -> a rosbags sensor_msgs/msg/PointCloud2: float32 fields `names`,
    height rows of N / height points (an organised cloud), row_padding bytes after each row,
    and with extra_field a 2-element 'pad' field (count 2) after them, which readers skip."""
    from rosbags.typesys import Stores, get_typestore

    types = get_typestore(Stores.ROS2_HUMBLE).types
    field = types["sensor_msgs/msg/PointField"]
    fields = [field(name=n, offset=4 * i, datatype=FIELD_FLOAT32, count=1)
              for i, n in enumerate(names)]
    step = 16
    if extra_field:
        fields.append(field(name="pad", offset=16, datatype=FIELD_FLOAT32, count=2))
        step = 24
    width = len(points) // height
    rows = np.zeros((height, width * step + row_padding), dtype=np.uint8)
    packed = np.zeros((len(points), step // 4), dtype="<f4")
    packed[:, :4] = points
    rows[:, :width * step] = packed.view(np.uint8).reshape(height, width * step)
    return types["sensor_msgs/msg/PointCloud2"](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                      nanosec=stamp_ns % 10**9),
            frame_id=frame_id),
        height=height, width=width, fields=fields, is_bigendian=False, point_step=step,
        row_step=width * step + row_padding, data=rows.reshape(-1), is_dense=False)


def write_bag(messages: list, path: Path, storage: str, topic: str = POINTS_TOPIC,
              log_times: list[int] | None = None, other_topics: dict | None = None) -> Path:
    """PointCloud2 messages -> a ROS 2 bag folder at `path` (storage "mcap" or "sqlite3",
    written by rosbags, as `ros2 bag record` lays it out): the messages on `topic` at
    log_times (default: their header stamps + 1 ms); other_topics {topic: msgtype} adds empty
    connections. -> the bag's data file (.mcap or .db3)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    msgtype = "sensor_msgs/msg/PointCloud2"
    with Writer(path, version=8, storage_plugin=plugin) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=typestore)
        for name, other in (other_topics or {}).items():
            writer.add_connection(name, other, typestore=typestore)
        for i, msg in enumerate(messages):
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            t = log_times[i] if log_times is not None else stamp + 1_000_000
            writer.write(conn, t, typestore.serialize_cdr(msg, msgtype))
    return path / f"{path.name}{'.mcap' if storage == 'mcap' else '.db3'}"
