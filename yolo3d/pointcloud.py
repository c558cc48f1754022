"""Point cloud files as the model reads them: KITTI .bin, PCD, PLY and NumPy .npy / .npz ->
points (N, 4) float32 (x, y, z, reflectance 0..1) and a CloudInfo saying how they were read.

    points, info = read_cloud(Path("frame.pcd"))            # the format from the suffix
    points, info = read_cloud(body_bytes, "ply", reflectance_scale=255, max_points=2_000_000)

The server reads uploads with it and `yolo3d detect --show` reads the files it draws, so both
sides read a file the same way. The parsing is the libraries' own: pypcd4 for PCD (ascii,
binary, binary_compressed), plyfile for PLY (ascii, binary), numpy for .npy / .npz. What is
done here is what they leave open: bounds checked before anything is decompressed or allocated
(a header can claim any number of points), truncation (pypcd4 reads a short file as fewer
points), fields picked by name, NaN / Inf rows dropped (the padding of an organised cloud),
the reflectance scale. Every refusal is a CloudFileError (a ValueError) with one sentence.

NumPy only at import: pypcd4 and plyfile are imported when a file of theirs is read, so a base
install (and `yolo3d --help`) does without them.
"""
from __future__ import annotations

import io
import math
import os
import re
import struct
import tempfile
import warnings
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

BIN, PCD, PLY, NPY, NPZ = "bin", "pcd", "ply", "npy", "npz"
FORMATS = (BIN, PCD, PLY, NPY, NPZ)
# No IANA types exist for these; the x- types are the ones tools use. A .bin is untyped bytes.
MEDIA_TYPES = {BIN: "application/octet-stream", PCD: "application/x-pcd",
               PLY: "application/x-ply", NPY: "application/x-npy", NPZ: "application/x-npz"}
FORMAT_OF_MEDIA_TYPE = {media: fmt for fmt, media in MEDIA_TYPES.items()}
FORMAT_OF_SUFFIX = {f".{fmt}": fmt for fmt in FORMATS}
# The library each format needs, and the extra that installs it.
READERS = {PCD: "pypcd4", PLY: "plyfile"}
EXTRA = "yolo3d[client]"

XYZ = ("x", "y", "z")
# Drivers name the return strength differently (Velodyne / PCL intensity, Ouster reflectivity,
# KITTI reflectance); the first one a file has is used.
REFLECTANCE_NAMES = ("intensity", "reflectivity", "reflectance")
# Unnamed data (.bin rows, plain arrays) is read by column.
COLUMNS = tuple(f"column {i}" for i in range(4))
NPZ_KEY = "points"

AUTO = "auto"
# Most drivers write 8-bit intensities (0..255); KITTI's reflectance, the model's input, is 0..1.
EIGHT_BIT_FULL_SCALE = 255.0
MODEL_FULL_SCALE = 1.0
SCALE_RANGE = (1e-6, 1e6)

KITTI_BIN_COLUMNS = 4
FLOAT32_BYTES = 4
PCD_HEADER_LINES = 10  # pypcd4 stops reading the header after 10 lines (or at DATA)
PLY_HEADER_BYTES = 65536  # where end_header must appear (real headers are a few hundred bytes)
# A compressed .npz member may hold at most this many bytes per allowed point: 16 float64
# columns, as wide as the .bin layout goes (point_dims <= 16) in double precision.
NPZ_ROW_BYTES = 16 * 8
# File signatures a KITTI .bin never starts with: read as float32 they are points 1e10 m away
# or 1e-32 m from the sensor, so a body that starts so is another format sent as a .bin.
SIGNATURES = ((b"\x93NUMPY", NPY), (b"PK\x03\x04", NPZ), (b"ply\n", PLY), (b"ply\r\n", PLY),
              (b"# .PCD", PCD), (b"VERSION", PCD), (b"FIELDS", PCD))


class CloudFileError(ValueError):
    """The file is not a point cloud of its format that the model can read (a client's 400)."""


class CloudTooLarge(CloudFileError):
    """The file holds (or its header claims) more points than allowed (a client's 413)."""


@dataclass(frozen=True)
class CloudInfo:
    """How a file was read: its format and encoding (PCD: ascii, binary, binary_compressed;
    PLY: ascii, binary_little_endian, binary_big_endian; None for .bin / .npy / .npz), the
    fields (or columns) read as x, y, z and as reflectance (None: none, reflectance is 0), the
    divisor the reflectance went through and whether "auto" chose it, the rows read and the
    rows dropped for NaN / Inf, and warnings for the caller to show."""

    format: str
    encoding: str | None
    fields: tuple[str, str, str]
    reflectance_field: str | None
    reflectance_scale: float
    reflectance_scale_auto: bool
    points_read: int
    points_dropped: int
    warnings: tuple[str, ...] = ()


@dataclass
class _Columns:
    """What a format reader found: xyz (N, 3), reflectance (N,) or None, their source names."""

    xyz: np.ndarray
    reflectance: np.ndarray | None
    fields: tuple[str, str, str]
    reflectance_field: str | None
    encoding: str | None = None


# ---- options and formats ------------------------------------------------------------------

def reflectance_option(value: object) -> str | float:
    """A reflectance_scale as given ("auto", 255, "255") -> "auto" or the divisor (float).
    ValueError with a sentence for anything else (the server's 422, the CLI's error line)."""
    given = value
    if isinstance(value, str):
        if value.strip().lower() == AUTO:
            return AUTO
        try:
            value = float(value)
        except ValueError:
            value = math.nan
    lo, hi = SCALE_RANGE
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
        # (NaN fails the range too)
        raise ValueError(f"reflectance_scale must be {AUTO!r} or a number in [{lo:g}, {hi:g}] "
                         f"(the sensor's full scale: 255 for 0..255, 1 for KITTI's 0..1), "
                         f"got {given!r}")
    return float(value)


def format_of_path(path: str | os.PathLike) -> str | None:
    """A file name -> its format by suffix (.pcd -> "pcd"), None for a suffix not read here."""
    return FORMAT_OF_SUFFIX.get(Path(path).suffix.lower())


def sniff_format(data: bytes) -> str | None:
    """The format whose signature `data` starts with (NumPy's magic, a ZIP's, "ply", a PCD
    header), None when it starts like none of them (a .bin has no signature)."""
    for signature, fmt in SIGNATURES:
        if data.startswith(signature):
            return fmt
    return None


def bin_rows(data: bytes, point_dims: int = KITTI_BIN_COLUMNS) -> np.ndarray:
    """A KITTI .bin's bytes (little-endian float32 rows of point_dims columns) -> a read-only
    view (N, point_dims) float32. CloudFileError when the bytes are not whole rows."""
    row = FLOAT32_BYTES * point_dims
    if len(data) % row:
        raise CloudFileError(f"body of {len(data)} bytes is not a whole number of points: "
                             f"{point_dims} float32 columns make {row} bytes per point "
                             f"(point_dims={point_dims}; KITTI .bin files have 4)")
    return np.frombuffer(data, dtype="<f4").reshape(len(data) // row, point_dims)


# ---- reading ------------------------------------------------------------------------------

def read_cloud(source: bytes | str | os.PathLike, fmt: str | None = None, *,
               point_dims: int = KITTI_BIN_COLUMNS, reflectance_scale: str | float = AUTO,
               max_points: int | None = None) -> tuple[np.ndarray, CloudInfo]:
    """A point cloud file (its bytes, or a path) -> (points (M, 4) float32, CloudInfo).

    fmt: one of FORMATS; None takes a path's suffix (an unknown one, or bytes, mean .bin).
    point_dims: float32 columns per row of a .bin (the others name their own fields).
    reflectance_scale: "auto" (divide by 255 when the largest reflectance is above 1, else
        keep it) or the divisor (1: as is, 255: 0..255).
    max_points: refuse (CloudTooLarge) a file of more points, before reading its data where
        the header says how many.
    Rows with NaN or Inf in x, y, z or reflectance are dropped (M <= N rows read) and counted.
    Raises CloudFileError (a ValueError) for a file that cannot be read as `fmt`; ImportError
    with the install command when the format's library is missing."""
    if fmt is None:
        fmt = (format_of_path(source) if isinstance(source, (str, os.PathLike)) else None) or BIN
    if fmt not in FORMATS:
        raise CloudFileError(f"unknown point cloud format {fmt!r}: one of {', '.join(FORMATS)}")
    scale_option = reflectance_option(reflectance_scale)
    if fmt == PLY:  # plyfile is given a real file where it helps: see _ply_stream
        cols = _read_ply(source, max_points)
    else:
        data = source if isinstance(source, bytes) else Path(source).read_bytes()
        if fmt == BIN:
            rows = bin_rows(data, point_dims)
            cols = _Columns(rows[:, :3], rows[:, 3], COLUMNS[:3], COLUMNS[3])
        elif fmt == PCD:
            cols = _read_pcd(data, max_points)
        else:
            cols = _read_numpy(data, fmt, max_points)
    return _finish(cols, fmt, scale_option, max_points)


def _finish(cols: _Columns, fmt: str, scale_option: str | float, max_points: int | None
            ) -> tuple[np.ndarray, CloudInfo]:
    """A reader's columns -> (points (M, 4) float32 without NaN / Inf rows, CloudInfo)."""
    n = len(cols.xyz)
    _check_count(n, max_points)
    points = np.zeros((n, 4), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32 becomes Inf
        points[:, :3] = cols.xyz
        if cols.reflectance is not None:
            points[:, 3] = cols.reflectance
    valid = np.isfinite(points).all(axis=1)
    dropped = n - int(np.count_nonzero(valid))
    if dropped:
        points = points[valid]
    notes = []
    if cols.reflectance is None:
        notes.append(f"no reflectance field (looked for {', '.join(REFLECTANCE_NAMES)}): "
                     "reflectance set to 0 for every point")
    scale, auto, scale_notes = scale_reflectance(points, scale_option)
    return points, CloudInfo(fmt, cols.encoding, cols.fields, cols.reflectance_field, scale,
                             auto, n, dropped, tuple(notes + scale_notes))


def scale_reflectance(points: np.ndarray, option: str | float
                      ) -> tuple[float, bool, list[str]]:
    """Divide points (N, 4) float32's reflectance column in place by the scale `option` says ->
    (the divisor, whether "auto" chose it, warnings). "auto" looks only at rows finite in all
    four columns, so a NaN or Inf row (the .bin path keeps them for the voxelizer to count)
    cannot decide it."""
    reflectance = points[:, 3]
    values = points.reshape(-1)
    # min and max propagate NaN and reach +-Inf: two fast reductions clear the usual all-finite
    # cloud (a row-wise isfinite(...).all(axis=1) took 2.5 ms of a 120k-point frame)
    if len(values) and np.isfinite(values.min()) and np.isfinite(values.max()):
        top = float(reflectance.max())
    else:
        finite = reflectance[np.isfinite(points).all(axis=1)]
        top = float(finite.max()) if len(finite) else 0.0
    auto = option == AUTO
    scale = (EIGHT_BIT_FULL_SCALE if top > MODEL_FULL_SCALE else 1.0) if auto else float(option)
    if scale != 1.0:
        reflectance /= np.float32(scale)
    notes = []
    if top / scale > MODEL_FULL_SCALE:
        notes.append(f"reflectance reaches {top / scale:g} after dividing by {scale:g}, the model "
                     f"expects 0..1: give reflectance_scale the sensor's full scale (e.g. 65535 "
                     f"for 16-bit intensities)")
    return scale, auto, notes


def _check_count(n: int, max_points: int | None) -> None:
    if max_points is not None and n > max_points:
        raise CloudTooLarge(f"{n} points is over the limit of {max_points}")


def _library(fmt: str):
    """The library that reads `fmt`, imported now; ImportError saying how to install it."""
    name = READERS[fmt]
    try:  # spelt out, not import_module(name): the server imports no code a name picks
        if fmt == PCD:
            import pypcd4
            return pypcd4
        import plyfile
        return plyfile
    except ImportError as e:
        raise ImportError(f"reading .{fmt} files needs {name} ({e}): pip install '{EXTRA}'",
                          name=name) from None


def _field_names(names, what: str) -> tuple[tuple[str, str, str], str | None]:
    """A file's field names -> (the names read as x, y, z (any case), the first reflectance
    name found or None). CloudFileError naming the fields when x, y or z is missing."""
    by_lower: dict[str, str] = {}
    for name in names:
        by_lower.setdefault(name.lower(), name)
    missing = [a for a in XYZ if a not in by_lower]
    if missing:
        # pypcd4 names a PCD's unnamed padding fields "#$%&~~...": not worth showing.
        shown = ", ".join(n for n in names if not n.startswith("#")) or "none"
        raise CloudFileError(f"{what} has no {', '.join(missing)} field (its fields: {shown}); "
                             "x, y and z are needed")
    reflectance = next((by_lower[n] for n in REFLECTANCE_NAMES if n in by_lower), None)
    return tuple(by_lower[a] for a in XYZ), reflectance


def _named(columns: dict[str, np.ndarray], what: str, encoding: str | None) -> _Columns:
    """Fields by name, each (N,) -> x, y, z and the reflectance (_field_names picks them)."""
    fields, reflectance_field = _field_names(list(columns), what)
    for name in (*fields, reflectance_field):
        col = columns.get(name) if name is not None else None
        if col is not None and (col.ndim != 1 or col.dtype.kind not in "fiu"):
            raise CloudFileError(f"{what}: field {name!r} is {col.dtype} of shape {col.shape[1:]} "
                                 "per point, not one number")
    xyz = np.stack([columns[n] for n in fields], axis=1)
    reflectance = columns[reflectance_field] if reflectance_field else None
    return _Columns(xyz, reflectance, fields, reflectance_field, encoding)


# ---- PCD (pypcd4) -------------------------------------------------------------------------

def _read_pcd(data: bytes, max_points: int | None) -> _Columns:
    pypcd4 = _library(PCD)
    fp = io.BytesIO(data)
    meta, itemsize = _pcd_header(pypcd4, fp)
    encoding = meta.data.value
    _check_count(meta.points, max_points)
    _field_names(meta.fields, "the PCD")  # before its data is read
    start, need = fp.tell(), meta.points * itemsize
    follows = len(data) - start
    if encoding == pypcd4.Encoding.BINARY.value and follows < need:
        raise CloudFileError(f"truncated PCD: its header says {meta.points} points of {itemsize} "
                             f"bytes ({need} bytes), {follows} follow the header")
    if encoding == pypcd4.Encoding.BINARY_COMPRESSED.value and meta.points:
        # Checked before pypcd4 decompresses: lzf would allocate whatever size the file names.
        if follows < 8:
            raise CloudFileError("truncated PCD: its binary_compressed data lacks the two sizes "
                                 "that start it")
        compressed, uncompressed = struct.unpack("<II", data[start:start + 8])
        if uncompressed != need:
            raise CloudFileError(f"corrupt PCD: {meta.points} points of {itemsize} bytes are "
                                 f"{need} bytes, but the data says {uncompressed} uncompressed")
        if compressed > follows - 8:
            raise CloudFileError(f"truncated PCD: its compressed data is {compressed} bytes, "
                                 f"{follows - 8} follow")
    fp.seek(0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # numpy's "no data" for 0 ascii rows
            cloud = pypcd4.PointCloud.from_fileobj(fp)
    except Exception as e:  # whatever a broken file makes pypcd4, lzf or numpy raise
        raise CloudFileError(f"corrupt or truncated PCD data ({encoding}): "
                             f"{_first_line(e)}") from None
    rows = np.atleast_1d(cloud.pc_data)  # loadtxt gives a 0-d array for one ascii row
    if len(rows) != meta.points:  # pypcd4 reads a short file as fewer points
        short = "truncated PCD" if len(rows) < meta.points else "corrupt PCD"
        raise CloudFileError(f"{short}: its header says {meta.points} points, the data holds "
                             f"{len(rows)}")
    return _named({name: rows[name] for name in rows.dtype.names}, "the PCD", encoding)


def _pcd_header(pypcd4, fp: io.BytesIO):
    """The PCD header, parsed by pypcd4 from the lines it would read (up to DATA) -> (MetaData,
    bytes per point); fp is left at the first byte of the data."""
    lines = []
    try:
        for raw in fp:
            line = raw.decode("utf-8").strip()
            if line.startswith("#") or not line:
                continue
            lines.append(line)
            if line.startswith("DATA") or len(lines) >= PCD_HEADER_LINES:
                break
    except UnicodeDecodeError:
        raise CloudFileError("not a PCD file: its header is not text") from None
    if not lines or not lines[-1].startswith("DATA"):
        raise CloudFileError(f"not a PCD file: no DATA line in the first {PCD_HEADER_LINES} "
                             "header lines")
    try:
        meta = pypcd4.MetaData.parse_header(lines)
        itemsize = meta.build_dtype().itemsize
    except Exception as e:  # pydantic's ValidationError, a TYPE/SIZE pair numpy has no type for
        raise CloudFileError(f"not a valid PCD header: {_header_problem(e)}") from None
    return meta, itemsize


def _header_problem(e: Exception) -> str:
    """pydantic's many-line ValidationError -> 'FIELDS missing; SIZE: ...', one line."""
    errors = getattr(e, "errors", None)
    if callable(errors):
        parts = []
        for err in errors():
            where = str(err.get("loc", ("?",))[0]).upper()
            parts.append(f"{where} missing" if err.get("type") == "missing"
                         else f"{where}: {err.get('msg')}")
        return "; ".join(dict.fromkeys(parts))
    return _first_line(e)


# ---- PLY (plyfile) ------------------------------------------------------------------------

def _read_ply(source: bytes | str | os.PathLike, max_points: int | None) -> _Columns:
    plyfile = _library(PLY)
    if isinstance(source, bytes):
        head = source[:PLY_HEADER_BYTES]
    else:
        with open(source, "rb") as fp:
            head = fp.read(PLY_HEADER_BYTES)
    text = _ply_counts(head, max_points)
    with _ply_stream(source, text) as fp:
        try:
            ply = plyfile.PlyData.read(fp)
            elements = [e.name for e in ply.elements]
            if "vertex" not in elements:
                raise CloudFileError(f"the PLY has no vertex element (its elements: "
                                     f"{', '.join(elements) or 'none'})")
            vertex = ply["vertex"].data
            # Copied out of the memory map before the file closes.
            columns = {name: np.array(vertex[name]) for name in vertex.dtype.names}
        except CloudFileError:
            raise
        except Exception as e:  # plyfile's parse errors, a memory map past the end (truncated)
            raise CloudFileError(f"corrupt or truncated PLY: {_first_line(e)}") from None
    encoding = "ascii" if ply.text else {"<": "binary_little_endian",
                                         ">": "binary_big_endian"}.get(ply.byte_order, "binary")
    return _named(columns, "the PLY's vertex element", encoding)


@contextmanager
def _ply_stream(source: bytes | str | os.PathLike, text: bool) -> Iterator:
    """What to give plyfile. A binary PLY as a real file, which it memory-maps: from an
    in-memory stream it reads rows one property at a time (about a second per 100k points).
    An ascii one in memory: plyfile reads it line by line either way, and the text wrapper it
    puts around a real file is never closed (a ResourceWarning)."""
    if text:
        yield io.BytesIO(source if isinstance(source, bytes) else Path(source).read_bytes())
    elif not isinstance(source, bytes):
        with open(source, "rb") as fp:
            yield fp
    else:
        with tempfile.TemporaryFile(prefix="yolo3d-", suffix=".ply") as fp:
            fp.write(source)
            fp.seek(0)
            yield fp


def _ply_counts(head: bytes, max_points: int | None) -> bool:
    """A PLY's first bytes -> whether it is ascii. Refuses a header without its start or end,
    and element counts over max_points (before plyfile allocates them)."""
    if not head.startswith(b"ply") or b"end_header" not in head:
        raise CloudFileError("not a PLY file: it must start with 'ply' and its header end with "
                             f"'end_header' within {PLY_HEADER_BYTES} bytes")
    for line in head.split(b"end_header", 1)[0].splitlines():
        words = line.split()
        if len(words) == 3 and words[0] == b"element" and words[2].isdigit():
            _check_count(int(words[2]), max_points)
    return re.search(rb"^format\s+ascii\b", head, re.MULTILINE) is not None


# ---- .npy / .npz (numpy) ------------------------------------------------------------------

def _read_numpy(data: bytes, fmt: str, max_points: int | None) -> _Columns:
    if fmt == NPY:
        fp = io.BytesIO(data)
        shape, dtype = _npy_header(fp, "the .npy")
        _check_array(shape, dtype, "the .npy", max_points)
        need, follows = math.prod(shape) * dtype.itemsize, len(data) - fp.tell()
        if follows < need:
            raise CloudFileError(f"truncated .npy: shape {shape} of {dtype} is {need} bytes, "
                                 f"{follows} follow the header")
        fp.seek(0)
        return _array_columns(_load(lambda: np.load(fp, allow_pickle=False), "the .npy"),
                              "the .npy")
    if data.startswith(b"\x93NUMPY"):
        raise CloudFileError("not an .npz file: it is a single .npy array (send it as npy)")
    if not zipfile.is_zipfile(io.BytesIO(data)):
        raise CloudFileError("not an .npz file: no ZIP directory at its end (cut short, or not "
                             "written by np.savez)")
    try:
        npz = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:  # a broken directory
        raise CloudFileError(f"not an .npz file: {_first_line(e)}") from None
    with npz:
        key = _npz_key(npz.files)
        what = f"the .npz's {key!r}"
        member_name = f"{key}.npy" if f"{key}.npy" in npz.zip.namelist() else key
        try:
            with npz.zip.open(member_name) as member:
                shape, dtype = _npy_header(member, what)
        except CloudFileError:
            raise
        except Exception as e:
            raise CloudFileError(f"{what} cannot be opened: {_first_line(e)}") from None
        _check_array(shape, dtype, what, max_points)
        size = math.prod(shape) * dtype.itemsize
        if max_points is not None and size > max_points * NPZ_ROW_BYTES:
            raise CloudTooLarge(f"{what} is {size} bytes "
                                f"uncompressed, over {NPZ_ROW_BYTES} bytes for each of the "
                                f"{max_points} points allowed")
        return _array_columns(_load(lambda: npz[key], what), what)


def _npz_key(keys: list[str]) -> str:
    """The array of an .npz to read: 'points', else its only one."""
    if NPZ_KEY in keys:
        return NPZ_KEY
    if len(keys) == 1:
        return keys[0]
    raise CloudFileError(f"the .npz holds {len(keys)} arrays ({', '.join(keys[:8]) or 'none'}): "
                         f"name the point cloud {NPZ_KEY!r} (np.savez(f, {NPZ_KEY}=...))")


def _npy_header(fp, what: str) -> tuple[tuple[int, ...], np.dtype]:
    """An .npy's header, read by numpy -> (shape, dtype); fp is left at the data."""
    try:
        version = np.lib.format.read_magic(fp)
        read = {(1, 0): np.lib.format.read_array_header_1_0,
                (2, 0): np.lib.format.read_array_header_2_0}.get(version)
        if read is None:
            raise CloudFileError(f"{what} is .npy version {version[0]}.{version[1]}; versions "
                                 "1.0 and 2.0 (what np.save writes for numbers) are read")
        shape, _, dtype = read(fp)
    except CloudFileError:
        raise
    except Exception as e:
        raise CloudFileError(f"{what} is not a readable .npy array: {_first_line(e)}") from None
    return tuple(shape), dtype


def _check_array(shape: tuple[int, ...], dtype: np.dtype, what: str,
                 max_points: int | None) -> None:
    """Refuse, from the header alone, what _array_columns could not read, and too many rows."""
    if dtype.hasobject:
        raise CloudFileError(f"{what} holds Python objects, which are not read (numbers only)")
    structured = dtype.names is not None
    if (structured and len(shape) != 1) or (not structured and (len(shape) != 2 or shape[1] < 3)):
        raise CloudFileError(f"{what} has shape {shape}: points are (N, 3) x y z or (N, 4+) "
                             "x y z reflectance [extra columns], or a 1-D array with fields "
                             "named x, y, z")
    _check_count(shape[0], max_points)


def _load(load, what: str) -> np.ndarray:
    try:
        return load()
    except Exception as e:  # a corrupt member (CRC), data shorter than its header says
        raise CloudFileError(f"{what} cannot be read: {_first_line(e)}") from None


def _array_columns(arr: np.ndarray, what: str) -> _Columns:
    """A 1-D structured array (fields by name) or (N, 3) / (N, 4+) numbers (by column)."""
    if arr.dtype.names is not None:
        return _named({name: arr[name] for name in arr.dtype.names}, what, None)
    if arr.dtype.kind not in "fiu":
        raise CloudFileError(f"{what} is {arr.dtype}: points must be numbers")
    reflectance = arr[:, 3] if arr.shape[1] > 3 else None
    return _Columns(arr[:, :3], reflectance, COLUMNS[:3], COLUMNS[3] if arr.shape[1] > 3 else None)


def _first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__
