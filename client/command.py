"""`yolo3d detect FILE [FILE ...] --url URL`: point clouds to a running yolo3d server.

FILE is a KITTI .bin, a .pcd, .ply, .npy or .npz (the suffix says which; --input-format
overrides it). Each file is sent as it is, with its format's media type, and the server reads
it (client/payload.py says why); --show reads it here too, with the same reader
(yolo3d.pointcloud), to draw it.

The yolo3d CLI registers it with `add_parser(subparsers)`; `run(args)` does the work and returns
the exit status: 0 done, 2 the user's mistake (a missing file, a request the server refuses with
a 4xx, a server that cannot be reached), 1 the server failed (5xx, an answer not in the wire
format). Either failure is one line on stderr, `yolo3d detect: error: ...`, never a traceback.

Output goes to stdout (table, JSON or KITTI result lines); progress and "wrote ..." lines go to
stderr, so `yolo3d detect ... --format json > out.json` stays parseable.

The SDK (httpx, pydantic) is imported when the command runs, not when it is registered: the
`yolo3d` CLI builds every subcommand's parser, and a base install has neither package.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from yolo3d import drawing, pointcloud, sensor_frame

if TYPE_CHECKING:
    from yolo3d.client.sdk import Yolo3DClient
    from yolo3d.client.models import Detection, DetectResponse, InputInfo

FORMATS = ("table", "json", "kitti")
CLASS_COLOURS = {"Car": "#e6194b", "Pedestrian": "#4363d8", "Cyclist": "#f58231"}
OTHER_COLOUR = "#911eb4"


class CommandError(Exception):
    """A mistake of the user's, reported as one line with exit status 2."""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `detect` on the yolo3d CLI's subparsers; the parser runs `run` (args.func)."""
    p = subparsers.add_parser(
        "detect", help="send point clouds to a running yolo3d server and print the detections",
        description="Send point clouds (KITTI .bin, .pcd, .ply, .npy, .npz) to a yolo3d server "
                    "(`yolo3d serve`) and print the detected 3D boxes as a table, JSON or KITTI "
                    "result lines.")
    p.add_argument("files", nargs="+", metavar="FILE",
                   help="point cloud files: .bin (KITTI float32 rows), .pcd, .ply, .npy or .npz, "
                        "by suffix (any other suffix is read as a .bin)")
    p.add_argument("--input-format", choices=pointcloud.FORMATS, default=None,
                   help="read every FILE as this format, whatever its suffix")
    p.add_argument("--url", default=None,
                   help="the server, e.g. http://localhost:8000 (default: $YOLO3D_URL)")
    p.add_argument("--api-key", default=None,
                   help="the server's API key (default: $YOLO3D_API_KEY)")
    p.add_argument("--format", choices=FORMATS, default="table",
                   help="table (default), json (the server's answer, with the file), or kitti "
                        "(KITTI result lines; needs --calib)")
    p.add_argument("--calib", default=None,
                   help="a KITTI calib file for every frame, or a folder of <frame>.txt calib "
                        "files (KITTI's training/calib): adds camera-frame boxes")
    p.add_argument("--out-dir", default=None,
                   help="with --format kitti: write <frame>.txt result files here (a folder "
                        "`yolo3d eval --pred` reads) instead of printing the lines")
    p.add_argument("--show", default=None, metavar="OUT.png",
                   help="draw a bird's-eye view with the boxes; several files write "
                        "OUT_<frame>.png each")
    p.add_argument("--score-threshold", type=float, default=None,
                   help="keep boxes scoring at least this, 0..1 (default: the model's)")
    p.add_argument("--nms-iou", type=float, default=None,
                   help="NMS overlap, (0, 1] (default: the model's)")
    p.add_argument("--classes", default=None, help="only these classes, e.g. Car,Cyclist")
    p.add_argument("--max-detections", type=int, default=None,
                   help="at most this many boxes per frame")
    p.add_argument("--point-dims", type=int, default=None,
                   help="float32 columns per point in .bin files (default 4, KITTI's)")
    p.add_argument("--reflectance-scale", type=_reflectance_scale, default=None, metavar="S",
                   help="divide the reflectance by S: 'auto' (the default: 255 when the largest "
                        "is above 1, else 1), 255 for a 0..255 sensor, 1 to keep it")
    p.add_argument("--sensor-height", type=float, default=None, metavar="M",
                   help="the sensor is level, M metres above the road (the model's: 1.73); the "
                        "points move up by M - 1.73")
    p.add_argument("--extrinsic", default=None, metavar="FILE",
                   help="a 4x4 rigid transform sensor -> KITTI LiDAR frame, as text (4 rows of "
                        "4 numbers) or .npy; not with --sensor-height")
    p.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                   help="camera image size for the 2D boxes of --calib (default 1242 375)")
    p.add_argument("--corners", action="store_true",
                   help="with --format json: each box's 8 corners")
    p.add_argument("--concurrency", type=int, default=4, help="requests in flight (default 4)")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds per attempt (default 30)")
    p.add_argument("--retries", type=int, default=3,
                   help="extra attempts when the server is unreachable or busy (default 3)")
    p.set_defaults(func=run)
    return p


def _reflectance_scale(text: str) -> str | float:
    try:
        return pointcloud.reflectance_option(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def run(args: argparse.Namespace) -> int:
    """The `detect` command -> exit status (see the module's docstring)."""
    try:
        # Loaded first for its httpx and pydantic: a base install lacks them, said in one line.
        importlib.import_module("yolo3d.client.sdk")
    except ImportError as e:
        return _fail(f"the client needs httpx and pydantic ({e.name} is missing): "
                     "pip install httpx pydantic", 2)
    from yolo3d.client.errors import Yolo3DConnectionError, Yolo3DError, Yolo3DHTTPError
    try:
        return _run(args)
    except BrokenPipeError:
        # The output was piped into `head` and the reader left: nobody's mistake.
        sys.stderr.close()
        return 0
    except (CommandError, OSError, ValueError, ImportError, Yolo3DConnectionError) as e:
        # OSError: a file that cannot be read or written (a missing --show folder's parent
        # is created, an unwritable one is the user's to fix). ValueError: also a file --show
        # cannot read, a bad --extrinsic. ImportError: --show of a .pcd without pypcd4.
        return _fail(str(e), 2)
    except Yolo3DHTTPError as e:
        where = f"{args.files[e.item]}: " if e.item is not None else (
            f"{args.files[0]}: " if len(args.files) == 1 else "")
        if e.is_client_error:
            return _fail(f"{where}the server refused the request (HTTP {e.status}): {e.detail}", 2)
        return _fail(f"{where}the server failed (HTTP {e.status}): {e.detail}", 1)
    except Yolo3DError as e:
        return _fail(str(e), 1)


def _fail(message: str, status: int) -> int:
    print(f"yolo3d detect: error: {message}", file=sys.stderr)
    return status


def _run(args: argparse.Namespace) -> int:
    url = args.url or os.environ.get("YOLO3D_URL")
    if not url:
        raise CommandError("no server given: pass --url URL (or set YOLO3D_URL)")
    api_key = args.api_key or os.environ.get("YOLO3D_API_KEY") or None
    files = [Path(f) for f in args.files]
    for f in files:
        if not f.is_file():
            raise CommandError(f"no such file: {f}")
    if args.format == "kitti" and not args.calib:
        raise CommandError("--format kitti needs --calib: KITTI result lines are boxes in the "
                           "camera frame, which only the calib relates to the LiDAR's")
    if args.out_dir and args.format != "kitti":
        raise CommandError("--out-dir writes KITTI result files: use it with --format kitti")
    if args.concurrency < 1:
        raise CommandError(f"--concurrency must be >= 1, got {args.concurrency}")
    if (args.show or args.out_dir) and len(files) > 1:
        stems = [f.stem for f in files]
        repeated = sorted({s for s in stems if stems.count(s) > 1})
        if repeated:
            raise CommandError(f"several files are named {repeated[0]}: their "
                               f"{'pictures' if args.show else 'result files'} would "
                               "overwrite each other")
    calibs = _calibs(args.calib, files)
    shows = _show_paths(args.show, files)
    extrinsic = sensor_frame.load_extrinsic(args.extrinsic) if args.extrinsic else None
    if extrinsic is not None and args.sensor_height is not None:
        raise CommandError("give --sensor-height or --extrinsic, not both: the extrinsic's "
                           "translation holds the sensor's height")

    options = dict(score_threshold=args.score_threshold, nms_iou=args.nms_iou,
                   classes=args.classes, max_detections=args.max_detections,
                   point_dims=args.point_dims, reflectance_scale=args.reflectance_scale,
                   corners=args.corners, input_format=args.input_format,
                   sensor_height=args.sensor_height, extrinsic=extrinsic)
    if args.image_size:
        options.update(image_width=args.image_size[0], image_height=args.image_size[1])

    from yolo3d.client.sdk import Yolo3DClient

    with Yolo3DClient(url, timeout=args.timeout, retries=args.retries, api_key=api_key) as client:
        progress, close_bar = _progress_bar(len(files))
        try:
            results = client.detect_many(files, concurrency=args.concurrency, calib=calibs,
                                         progress=progress, **options)
        finally:
            close_bar()
        ranges = _model_ranges(client) if shows else None

    for f, r in zip(files, results):
        for note in (r.input.warnings if r.input else []):
            print(f"yolo3d detect: warning: {f}: {note}", file=sys.stderr)
    if args.format == "table":
        print("\n\n".join(format_table(f, r) for f, r in zip(files, results)))
    elif args.format == "json":
        objs = [{"file": str(f), **r.model_dump(mode="json", by_alias=True)}
                for f, r in zip(files, results)]
        print(json.dumps(objs[0] if len(objs) == 1 else objs, indent=2))
    else:
        _write_kitti(files, results, Path(args.out_dir) if args.out_dir else None)

    for f, r, out in zip(files, results, shows):
        points = _read_points(f, args.input_format, args.point_dims, r.input)
        render_bev(points, r.detections, out, ranges, title=f"{f.name}: {len(points)} points, "
                                                            f"{len(r.detections)} detections")
        print(f"wrote {out}", file=sys.stderr)
    return 0


def _calibs(calib: str | None, files: list[Path]) -> list[Path | None]:
    """--calib (a file for all, or a folder of <stem>.txt) -> one calib path (or None) per file."""
    if calib is None:
        return [None] * len(files)
    path = Path(calib)
    if path.is_dir():
        per_file = [path / f"{f.stem}.txt" for f in files]
        missing = [str(c) for c in per_file if not c.is_file()]
        if missing:
            raise CommandError(f"--calib folder {path} has no calib for "
                               f"{', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}")
        return per_file
    if not path.is_file():
        raise CommandError(f"no such calib file or folder: {path}")
    return [path] * len(files)


def _show_paths(show: str | None, files: list[Path]) -> list[Path]:
    """--show OUT.png -> the PNG of each file: OUT.png for one, OUT_<stem>.png for several."""
    if show is None:
        return []
    out = Path(show)
    if len(files) == 1:
        return [out]
    return [out.with_name(f"{out.stem}_{f.stem}{out.suffix or '.png'}") for f in files]


def _progress_bar(total: int):
    """-> (detect_many's progress callback or False, closer): a tqdm bar on stderr for several
    files, shown only on a terminal so that logs and captured output stay clean."""
    if total < 2:
        return False, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=total, desc="detect", unit="frame", file=sys.stderr, disable=None,
               leave=False)
    return (lambda done, _total: bar.update(done - bar.n)), bar.close


def format_table(file: Path, r: DetectResponse) -> str:
    """One file's block: a header, a row per detection, a summary line."""
    n = len(r.detections)
    lines = [f"{file}: {n} detection{'s' if n != 1 else ''}"]
    if n:
        lines.append(f"  {'class':<11}{'score':>6}{'x':>9}{'y':>8}{'z':>7}"
                     f"{'l':>7}{'w':>6}{'h':>6}{'yaw':>8}")
        for d in r.detections:
            lines.append(f"  {d.cls:<11}{d.score:>6.3f}{d.x:>9.2f}{d.y:>8.2f}{d.z:>7.2f}"
                         f"{d.l:>7.2f}{d.w:>6.2f}{d.h:>6.2f}{d.yaw:>8.3f}")
    p = r.points
    lines.append(f"  points {p.received} received, {p.kept} kept, {p.dropped_invalid} dropped "
                 f"(NaN/Inf), {p.received - p.kept - p.dropped_invalid} out of range; "
                 f"{r.voxels} voxels; {r.timings_ms.total:.1f} ms "
                 f"({r.model.name}, {r.model.runtime})")
    if r.input is not None and _worth_a_line(r.input):
        lines.append(format_input(r.input))
    return "\n".join(lines)


def _worth_a_line(info: InputInfo) -> bool:
    """Whether the read was more than a KITTI .bin taken as it is (that needs no line)."""
    return (info.format != pointcloud.BIN or info.reflectance_scale != 1.0
            or info.transform is not None or info.points_dropped > 0)


def format_input(info: InputInfo) -> str:
    """The table's line on how the server read a file, e.g. `input .pcd binary_compressed: x,
    y, z from x, y, z; reflectance intensity / 255 (auto); 12 NaN/Inf rows dropped`."""
    encoding = f" {info.encoding}" if info.encoding else ""
    reflectance = (f"{info.reflectance_field} / {info.reflectance_scale:g}"
                   if info.reflectance_field else "none (0)")
    parts = [f"  input .{info.format}{encoding}: x, y, z from {', '.join(info.fields)}",
             f"reflectance {reflectance}{' (auto)' if info.reflectance_scale_auto else ''}"]
    if info.points_dropped:
        parts.append(f"{info.points_dropped} NaN/Inf rows dropped")
    if info.transform is not None:
        parts.append(f"sensor height {info.sensor_height:g} m: z {info.transform[2][3]:+.2f} m"
                     if info.sensor_height is not None else "extrinsic applied")
    return "; ".join(parts)


def kitti_lines(r: DetectResponse) -> list[str]:
    """The KITTI result lines of a response to a request with a calib."""
    from yolo3d.client.errors import Yolo3DError

    lines = []
    for d in r.detections:
        if d.camera is None:
            raise Yolo3DError("the server's answer has no camera box for a detection although "
                              "a calib was sent")
        lines.append(d.camera.kitti_line)
    return lines


def _write_kitti(files: list[Path], results: list[DetectResponse], out_dir: Path | None) -> None:
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        for f, r in zip(files, results):
            lines = kitti_lines(r)
            target = out_dir / f"{f.stem}.txt"
            target.write_text("".join(line + "\n" for line in lines))
            print(f"wrote {target} ({len(lines)} objects)", file=sys.stderr)
        return
    for i, (f, r) in enumerate(zip(files, results)):
        if len(files) > 1:  # as `head` separates files, so the blocks can be split again
            print(f"{'' if i == 0 else chr(10)}==> {f} <==")
        for line in kitti_lines(r):
            print(line)


def _read_points(path: Path, input_format: str | None, point_dims: int | None,
                 info: InputInfo | None) -> np.ndarray:
    """A file --show draws -> points (N, 4) float32 in the frame of the boxes: read as the
    server read it (info.format), moved by the 4x4 it applied."""
    fmt = info.format if info is not None else input_format
    points, _ = pointcloud.read_cloud(path, fmt, point_dims=point_dims or
                                      pointcloud.KITTI_BIN_COLUMNS)
    transform = info.transform if info is not None else None
    return sensor_frame.apply_transform(points, np.array(transform) if transform else None)


def _model_ranges(client: Yolo3DClient) -> dict[str, tuple[float, float]] | None:
    """The served model's x/y/z ranges from /v1/model's manifest, or None if it has none."""
    config = client.model_info().get("manifest", {}).get("config", {})
    try:
        return {k: (float(config[k][0]), float(config[k][1]))
                for k in ("x_range", "y_range", "z_range")}
    except (KeyError, TypeError, IndexError, ValueError):
        return None


def _ranges_from_points(points: np.ndarray) -> dict[str, tuple[float, float]]:
    """A view around the bulk of the cloud (2nd..98th percentile), for a model without ranges."""
    xyz = points[np.isfinite(points[:, :3]).all(axis=1), :3]
    if len(xyz) == 0:
        return {"x_range": (0.0, 70.0), "y_range": (-40.0, 40.0), "z_range": (-3.0, 1.0)}
    lo, hi = np.percentile(xyz, 2, axis=0), np.percentile(xyz, 98, axis=0)
    return {k: (float(lo[i]), float(max(hi[i], lo[i] + 1.0)))
            for i, k in enumerate(("x_range", "y_range", "z_range"))}


def render_bev(points: np.ndarray, detections: list[Detection], out: Path,
               ranges: dict[str, tuple[float, float]] | None = None,
               title: str | None = None) -> Path:
    """points (N, >=3) LiDAR frame + detections -> a bird's-eye-view PNG at `out` (returned).

    ranges: the x/y/z ranges of the view ("x_range": (lo, hi), ...), the bulk of the cloud when
    None. x (forward) points up, y (left) to the left, as seen from above. Points are grey,
    darker the higher (the highest point of each 0.1 m pixel); each box is its rotated footprint
    in its class's colour with a tick from the centre to the front, so a box facing the wrong
    way shows."""
    plt = drawing.pyplot()
    ranges = ranges or _ranges_from_points(points)
    fig, ax = plt.subplots(figsize=(7, 6.6), dpi=130)
    # vmin below 0 keeps the lowest points a visible light grey rather than white.
    drawing.draw_bev_points(ax, points, ranges["x_range"], ranges["y_range"], ranges["z_range"],
                            cmap="Greys", vmin=-0.35, vmax=1.0, background="white", title=title)
    if detections:
        x, y, l, w, yaw = np.array([[d.x, d.y, d.l, d.w, d.yaw] for d in detections]).T
        drawing.draw_footprints(ax, x, y, l, w, yaw,
                                [CLASS_COLOURS.get(d.cls, OTHER_COLOUR) for d in detections],
                                [f"{d.cls} {d.score:.2f}" for d in detections])
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
