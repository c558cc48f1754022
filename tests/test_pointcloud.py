"""yolo3d.pointcloud: real KITTI frames written as PCD (ascii, binary, binary_compressed), PLY
(ascii, binary), .npy and .npz by pypcd4, plyfile and numpy read back as the .bin's points;
fields by name, the reflectance scale, NaN-padded organised clouds, and every kind of bad file
refused with a CloudFileError (never another exception), before a header's claims are
allocated."""
from __future__ import annotations

import io
import sys
import zipfile

import numpy as np
import pytest

from tests.clouds import (KINDS, bad_files, kitti_points, npy_bytes, on_255, pcd_bytes,
                          structured, write_all, write_cloud, write_pcd, write_ply, xyzi)
from tests.conftest import SAMPLE_IDS
from yolo3d import pointcloud
from yolo3d.pointcloud import CloudFileError, CloudTooLarge, read_cloud


def _velodyne(root, frame_id: str):
    return root / "training" / "velodyne" / f"{frame_id}.bin"


@pytest.fixture(scope="module")
def frame(kitti_root) -> np.ndarray:
    return kitti_points(_velodyne(kitti_root, "000001"))


@pytest.fixture(scope="module")
def small(frame) -> np.ndarray:
    """40 real points, reflectance on 0..255: small files for the sweeps."""
    return on_255(frame[::3000][:40])


def _bytes(points: np.ndarray, kind: str, tmp_path) -> bytes:
    suffix = KINDS[kind][0]
    return write_cloud(points, tmp_path / f"c_{kind}{suffix}", kind).read_bytes()


# ---- round trips on real frames -----------------------------------------------------------

@pytest.mark.parametrize("frame_id", SAMPLE_IDS)
def test_every_format_reads_back_the_kitti_frame(kitti_root, tmp_path, frame_id, frame_clouds):
    """Frame 000001 in every format; the other two in all but ascii PLY (7 s to write each)."""
    want = kitti_points(_velodyne(kitti_root, frame_id))
    assert want[:, 3].max() <= 1.0 and want[:, 3].max() > 0.5  # KITTI's 0..1
    written = frame_clouds if frame_id == "000001" else write_all(
        want, tmp_path, frame_id, tuple(k for k in KINDS if k != "ply-ascii"))
    for kind, path in written.items():
        fmt = kind.split("-")[0]
        got, info = read_cloud(path)  # the format from the suffix
        # 0..255 divided by 255 gives KITTI's float32 values back, bit for bit.
        assert np.array_equal(got, want), kind
        assert info.format == fmt and info.encoding == KINDS[kind][1], (kind, info)
        assert info.reflectance_scale == 255.0 and info.reflectance_scale_auto
        assert info.points_read == len(want) and info.points_dropped == 0
        assert info.warnings == ()
        named = fmt in ("pcd", "ply")
        assert info.fields == (("x", "y", "z") if named else pointcloud.COLUMNS[:3])
        assert info.reflectance_field == ("intensity" if named else "column 3")
    # The server reads bytes: the same points.
    for kind, path in written.items():
        got, _ = read_cloud(path.read_bytes(), kind.split("-")[0], max_points=len(want))
        assert np.array_equal(got, want), kind


def test_more_real_frames_in_the_binary_formats(kitti_real_root, tmp_path):
    frames = sorted((kitti_real_root / "training" / "velodyne").glob("*.bin"))[::15]
    assert len(frames) >= 5
    for velodyne in frames:
        want = kitti_points(velodyne)
        scaled = on_255(want)
        for kind in ("pcd-binary_compressed", "ply-binary", "npz"):
            got, info = read_cloud(_bytes(scaled, kind, tmp_path), kind.split("-")[0])
            assert np.array_equal(got, want), (velodyne.name, kind)
            assert info.reflectance_scale == 255.0


def test_a_bin_is_read_by_rows_and_unknown_suffixes_are_bins(frame, tmp_path):
    raw = tmp_path / "frame.velodyne"
    raw.write_bytes(frame.tobytes())
    got, info = read_cloud(raw)
    assert np.array_equal(got, frame) and info.format == "bin" and info.reflectance_scale == 1.0
    five = np.c_[frame, np.arange(len(frame)) % 64].astype("<f4")
    got, info = read_cloud(five.tobytes(), point_dims=5)
    assert np.array_equal(got, frame) and info.points_read == len(frame)


# ---- fields, reflectance, NaN ---------------------------------------------------------------

def test_fields_are_found_by_name(frame, tmp_path):
    n = len(frame)
    # An Ouster-like PCD: reflectivity as uint16, other fields around it, in another order.
    ouster = {"t": np.arange(n, dtype=np.uint32), "reflectivity": np.round(frame[:, 3] * 255)
              .astype(np.uint16), "z": frame[:, 2].copy(), "ring": (np.arange(n) % 64)
              .astype(np.uint16), "x": frame[:, 0].copy(), "y": frame[:, 1].copy()}
    got, info = read_cloud(write_pcd(ouster, tmp_path / "ouster.pcd", "binary"))
    assert info.fields == ("x", "y", "z") and info.reflectance_field == "reflectivity"
    assert np.array_equal(got[:, :3], frame[:, :3])
    np.testing.assert_allclose(got[:, 3], frame[:, 3], atol=0.5 / 255 + 1e-7)
    # intensity comes first when a file has both; names match in any case.
    both = {"X": frame[:, 0].copy(), "Y": frame[:, 1].copy(), "Z": frame[:, 2].copy(),
            "Reflectance": np.zeros(n, np.float32), "Intensity": frame[:, 3] * np.float32(255)}
    got, info = read_cloud(write_ply(both, tmp_path / "both.ply", text=False))
    assert info.fields == ("X", "Y", "Z") and info.reflectance_field == "Intensity"
    assert np.array_equal(got, frame)
    # A structured .npy is read by name too.
    arr = np.zeros(n, dtype=[("intensity", "<f4"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    for i, name in enumerate("xyz"):
        arr[name] = frame[:, i]
    arr["intensity"] = frame[:, 3]
    buf = io.BytesIO()
    np.save(buf, arr)
    got, info = read_cloud(buf.getvalue(), "npy")
    assert np.array_equal(got, frame) and info.reflectance_scale == 1.0


def test_no_reflectance_field_gives_zeros_and_says_so(frame, tmp_path):
    xyz = {name: frame[:, i].copy() for i, name in enumerate("xyz")}
    for path in (write_pcd(xyz, tmp_path / "xyz.pcd", "binary_compressed"),
                 write_ply(xyz, tmp_path / "xyz.ply", text=False)):
        got, info = read_cloud(path)
        assert np.array_equal(got[:, :3], frame[:, :3]) and not got[:, 3].any()
        assert info.reflectance_field is None and info.reflectance_scale == 1.0
        assert len(info.warnings) == 1 and "no reflectance field" in info.warnings[0]
        assert "intensity, reflectivity, reflectance" in info.warnings[0]
    buf = io.BytesIO()
    np.save(buf, frame[:, :3])
    got, info = read_cloud(buf.getvalue(), "npy")
    assert not got[:, 3].any() and info.reflectance_field is None and info.warnings


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_auto_scale_is_decided_by_the_finite_rows_only(frame, bad):
    # A .bin keeps its non-finite rows for the voxelizer to count; such a row's reflectance
    # (here 300, on a row whose x is NaN or Inf) must not make "auto" divide by 255.
    points = frame.copy()
    points[5] = [bad, 1.0, 1.0, 300.0]
    scale, auto, _ = pointcloud.scale_reflectance(points, "auto")
    assert (scale, auto) == (1.0, True) and points[5, 3] == 300.0
    points[7, 3] = 200.0  # a finite row above 1 does decide it
    scale, _, _ = pointcloud.scale_reflectance(points, "auto")
    assert scale == 255.0 and points[7, 3] == np.float32(200.0) / np.float32(255.0)
    unit = frame.copy()
    assert pointcloud.scale_reflectance(unit, "auto")[0] == 1.0
    assert np.array_equal(unit, frame)


def test_the_reflectance_scale(frame, tmp_path):
    path = write_cloud(on_255(frame), tmp_path / "f.pcd", "pcd-binary")
    auto, info = read_cloud(path)
    assert info.reflectance_scale == 255.0 and info.reflectance_scale_auto
    same, info = read_cloud(path, reflectance_scale="255")
    assert np.array_equal(same, auto) and not info.reflectance_scale_auto
    kept, info = read_cloud(path, reflectance_scale=1)
    assert np.array_equal(kept[:, 3], on_255(frame)[:, 3]) and info.reflectance_scale == 1.0
    assert any("the model expects 0..1" in w for w in info.warnings)
    # Already 0..1: auto keeps it.
    got, info = read_cloud(write_cloud(frame, tmp_path / "unit.ply", "ply-binary"))
    assert np.array_equal(got, frame) and info.reflectance_scale == 1.0
    # 16-bit intensities: auto divides by 255 and says it is not enough.
    sixteen = frame.copy()
    sixteen[:, 3] *= np.float32(4095)
    _, info = read_cloud(write_cloud(sixteen, tmp_path / "s.npz", "npz"))
    assert info.reflectance_scale == 255.0 and "65535" in " ".join(info.warnings)
    for bad in ("abc", -1, 0, "nan", float("inf"), True, None):
        with pytest.raises(ValueError, match="reflectance_scale"):
            pointcloud.reflectance_option(bad)
    assert pointcloud.reflectance_option(" AUTO ") == "auto"


@pytest.mark.parametrize("encoding", ["binary", "binary_compressed", "ascii"])
def test_nan_padded_organised_cloud_keeps_the_valid_points(frame, tmp_path, encoding):
    height = 64  # the HDL-64E's beams; a tenth of the slots had no return
    width = int(len(frame) * 1.1) // height
    pad = width * height - len(frame)
    rng = np.random.default_rng(3)
    slots = np.sort(rng.choice(width * height, len(frame), replace=False))
    grid = np.full((width * height, 4), np.nan, np.float32)  # no return: NaN, as PCL writes it
    grid[slots] = on_255(frame)
    grid[np.setdiff1d(np.arange(len(grid)), slots)[::2], 3] = 0.0  # some with an intensity
    path = write_pcd({k: grid[:, i].copy() for i, k in enumerate(("x", "y", "z", "intensity"))},
                     tmp_path / f"organised_{encoding}.pcd", encoding, width=width, height=height)
    got, info = read_cloud(path)
    assert pad > 1000 and info.points_read == width * height and info.points_dropped == pad
    assert np.array_equal(got, frame)  # the valid points, in their order


# ---- bad files ------------------------------------------------------------------------------

def test_every_bad_file_is_a_cloud_file_error_with_its_reason(small, tmp_path):
    cases = bad_files(small, tmp_path)
    assert len({c[0] for c in cases}) == len(cases)
    for case, fmt, data, words in cases:
        with pytest.raises(CloudFileError) as e:
            read_cloud(data, fmt, max_points=10_000)
        message = str(e.value)
        assert "\n" not in message, (case, message)
        for w in words:
            assert w in message, (case, w, message)


def test_header_claims_are_refused_before_they_are_allocated(small, tmp_path):
    """A few bytes claiming a billion points: CloudTooLarge from the header, nothing read."""
    billion = 10**9
    cols = {k: small[:, i].copy() for i, k in enumerate(("x", "y", "z", "intensity"))}
    pcd = pcd_bytes(cols, "binary_compressed", tmp_path).replace(b"POINTS 40",
                                                                 b"POINTS %d" % billion)
    ply = write_cloud(small, tmp_path / "x.ply", "ply-ascii").read_bytes().replace(
        b"element vertex 40", b"element vertex %d" % billion)
    npy = npy_bytes(small).replace(b"(40, 4)", b"(%d, 4)" % billion)
    npz_buf = io.BytesIO()
    with zipfile.ZipFile(npz_buf, "w") as z:
        z.writestr("points.npy", npy)
    for fmt, data in (("pcd", pcd), ("ply", ply), ("npy", npy), ("npz", npz_buf.getvalue())):
        with pytest.raises(CloudTooLarge, match=f"{billion} points is over the limit of 1000"):
            read_cloud(data, fmt, max_points=1000)
    # Without a limit the claims are still checked against the bytes there are.
    with pytest.raises(CloudFileError, match="corrupt PCD"):
        read_cloud(pcd, "pcd")
    with pytest.raises(CloudFileError, match="truncated .npy"):
        read_cloud(npy, "npy")
    # A real file over the limit.
    with pytest.raises(CloudTooLarge, match="40 points is over the limit of 39"):
        read_cloud(npy_bytes(small), "npy", max_points=39)


@pytest.mark.parametrize("kind", list(KINDS))
def test_truncated_or_flipped_anywhere_is_a_cloud_file_error_or_a_cloud(small, tmp_path, kind):
    """Every cut of the header, and of the data at ~200 places, and one byte flipped at each of
    those places: a CloudFileError or (n, 4) finite points, never another exception."""
    data = _bytes(small, kind, tmp_path)
    fmt = kind.split("-")[0]
    head = 400 if fmt != "npz" else 0  # a zip's directory is at its end
    places = sorted(set(range(min(head, len(data)))) | set(range(0, len(data),
                                                                 max(1, len(data) // 200))))
    read = 0
    for at in places:
        flipped = bytearray(data)
        flipped[at] ^= 0xFF
        for variant in (data[:at], bytes(flipped)):
            try:
                got, info = read_cloud(variant, fmt, max_points=1000)
            except CloudFileError as e:
                assert str(e) and "\n" not in str(e)
                continue
            read += 1
            assert got.dtype == np.float32 and got.ndim == 2 and got.shape[1] == 4
            assert np.isfinite(got).all() and info.points_read - info.points_dropped == len(got)
    assert read > 0  # the flips inside the data still read (as other numbers)


def test_signatures_are_told_apart_from_kitti_bins(small, tmp_path, kitti_root):
    for kind in KINDS:
        assert pointcloud.sniff_format(_bytes(small, kind, tmp_path)) == kind.split("-")[0]
    for frame_id in SAMPLE_IDS:
        assert pointcloud.sniff_format(_velodyne(kitti_root, frame_id).read_bytes()) is None


def test_no_real_kitti_frame_starts_with_a_signature(kitti_real_root):
    frames = sorted((kitti_real_root / "training" / "velodyne").glob("*.bin"))
    assert len(frames) >= 50
    for f in frames:
        with open(f, "rb") as fp:
            assert pointcloud.sniff_format(fp.read(16)) is None, f.name


def test_formats_by_suffix_and_media_type():
    assert pointcloud.format_of_path("a/b/Frame.PCD") == "pcd"
    assert pointcloud.format_of_path("x.ply") == "ply" and pointcloud.format_of_path("x") is None
    assert {pointcloud.FORMAT_OF_MEDIA_TYPE[m] for m in pointcloud.MEDIA_TYPES.values()} == \
        set(pointcloud.FORMATS)
    with pytest.raises(CloudFileError, match="unknown point cloud format 'las'"):
        read_cloud(b"", "las")


def test_a_missing_reader_library_says_how_to_install_it(small, tmp_path, monkeypatch):
    data = _bytes(small, "pcd-binary", tmp_path)
    monkeypatch.setitem(sys.modules, "pypcd4", None)  # `import pypcd4` fails now
    with pytest.raises(ImportError, match=r"reading \.pcd files needs pypcd4.*pip install"):
        read_cloud(data, "pcd")
    # A .bin needs neither library.
    assert read_cloud(small.tobytes())[0].shape == small.shape


def test_a_big_endian_ply(frame, tmp_path):
    from plyfile import PlyData, PlyElement

    path = tmp_path / "big.ply"
    PlyData([PlyElement.describe(structured(xyzi(on_255(frame))), "vertex")],
            byte_order=">").write(str(path))
    got, info = read_cloud(path)
    assert info.encoding == "binary_big_endian" and np.array_equal(got, frame)
