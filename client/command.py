"""`yolo3d detect INPUT ... (--url URL | --model BUNDLE)`: point clouds and recorded drives
through the detector, the answers where people look at them.

INPUT is a point cloud file (a KITTI .bin, a .pcd, .ply, .npy or .npz: the suffix says which;
--input-format overrides it), a folder of them (taken in name order), or one ROS 2 recording
(a .mcap or .db3 bag, or a bag's folder) whose `sensor_msgs/PointCloud2` messages of --topic
are taken in order, each keeping its timestamp and frame id (yolo3d.recording reads them).

Every frame goes to the detector as a cloud file's bytes, read on the other side by the server's
reader (client/payload.py says why): a server (--url, remote: requests stream out with up to
--concurrency in flight, answers come back in order) or the bundle in this process (--model,
local: client/local.py runs the server's own steps, no server needed). Both give the same
answer.

Answers go to stdout, one frame at a time (a table, one JSON document, JSON lines, or KITTI
result lines / files), and on request to --show's bird's-eye pictures, --out's MCAP (Foxglove:
the clouds and the boxes as SceneUpdates, on the messages' clocks and frames) and --rerun's
recording (yolo3d.scene_log writes both). Progress and "wrote ..." lines go to stderr, so
`yolo3d detect ... --format json > out.json` stays parseable.

The yolo3d CLI registers it with `add_parser(subparsers)`; `run(args)` does the work and returns
the exit status: 0 done, 2 the user's mistake (a missing file, a request the server refuses with
a 4xx, a server that cannot be reached), 1 the server failed (5xx, an answer not in the wire
format). Either failure is one line on stderr, `yolo3d detect: error: ...`, never a traceback.

The SDK (httpx, pydantic) is imported when the command runs, not when it is registered: the
`yolo3d` CLI builds every subcommand's parser, and a base install has neither package.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from yolo3d import drawing, pointcloud, recording, sensor_frame

if TYPE_CHECKING:
    from yolo3d.client.local import LocalDetector
    from yolo3d.client.models import Detection, DetectResponse, InputInfo
    from yolo3d.client.sdk import Yolo3DClient

FORMATS = ("table", "json", "jsonl", "kitti")


class CommandError(Exception):
    """A mistake of the user's, reported as one line with exit status 2."""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `detect` on the yolo3d CLI's subparsers; the parser runs `run` (args.func)."""
    p = subparsers.add_parser(
        "detect", help="detect objects in point clouds and recorded drives (on a yolo3d server, "
                       "or here with --model)",
        description="Run point clouds (KITTI .bin, .pcd, .ply, .npy, .npz; folders of them) or a "
                    "ROS 2 recording (.mcap, .db3) through a yolo3d server (`yolo3d serve`, "
                    "--url) or a bundle here (--model), and print the detected 3D boxes as a "
                    "table, JSON, JSON lines or KITTI result lines; --out writes an MCAP for "
                    "Foxglove, --rerun a Rerun recording, --show pictures.")
    p.add_argument("files", nargs="+", metavar="INPUT",
                   help="point cloud files: .bin (KITTI float32 rows), .pcd, .ply, .npy or .npz, "
                        "by suffix (any other suffix is read as a .bin); folders of them; or one "
                        "ROS 2 bag (.mcap, .db3, or the bag's folder)")
    p.add_argument("--topic", default=None,
                   help="the bag's sensor_msgs/PointCloud2 topic (default: its only one)")
    p.add_argument("--input-format", choices=pointcloud.FORMATS, default=None,
                   help="read every file as this format, whatever its suffix")
    p.add_argument("--url", default=None,
                   help="the server, e.g. http://localhost:8000 (default: $YOLO3D_URL)")
    p.add_argument("--model", default=None, metavar="BUNDLE",
                   help="detect here, without a server: this bundle folder (`yolo3d export` "
                        "writes them; server/bundles/default is the shipped one); needs "
                        "yolo3d[serve]")
    # server.pipeline.PROVIDERS, spelt out: registering the parser imports nothing of the server.
    p.add_argument("--provider", choices=("auto", "cuda", "openvino", "cpu"), default="auto",
                   help="with --model: the onnxruntime execution provider (default auto)")
    p.add_argument("--api-key", default=None,
                   help="the server's API key (default: $YOLO3D_API_KEY)")
    p.add_argument("--format", choices=FORMATS, default="table",
                   help="table (default), json (the answers, with their file or message, as one "
                        "document), jsonl (one line per frame, as it comes), or kitti (KITTI "
                        "result lines; needs --calib)")
    p.add_argument("--out", default=None, metavar="OUT.mcap",
                   help="write the clouds and the boxes (Foxglove SceneUpdate: cubes in class "
                        "colours with labels) to an MCAP file, on the frames' timestamps and "
                        "frame ids")
    p.add_argument("--rerun", default=None, metavar="OUT.rrd",
                   help="log the clouds and the boxes to a Rerun recording (needs rerun-sdk)")
    p.add_argument("--overwrite", action="store_true",
                   help="let --out and --rerun replace existing files")
    p.add_argument("--calib", default=None,
                   help="a KITTI calib file for every frame, or a folder of <frame>.txt calib "
                        "files (KITTI's training/calib): adds camera-frame boxes")
    p.add_argument("--out-dir", default=None,
                   help="with --format kitti: write <frame>.txt result files here (a folder "
                        "`yolo3d eval --pred` reads) instead of printing the lines")
    p.add_argument("--show", default=None, metavar="OUT.png",
                   help="draw a bird's-eye view with the boxes; several frames write "
                        "OUT_<frame>.png each")
    p.add_argument("--theme", choices=("light", "dark"), default="light",
                   help="--show's ground: light (default) or dark")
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
    p.add_argument("--concurrency", type=int, default=4,
                   help="with --url: requests in flight (default 4)")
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
    except Yolo3DConnectionError as e:  # the server's, not a frame's: no frame named
        return _fail(str(e), 2)
    except (CommandError, OSError, ValueError, ImportError) as e:
        # OSError: a file that cannot be read or written (a missing --show folder's parent
        # is created, an unwritable one is the user's to fix). ValueError: also a file --show
        # cannot read, a bad --extrinsic, a bundle --model cannot run, what --model's detector
        # refuses as the server would. ImportError: --show of a .pcd without pypcd4, a bag
        # without rosbags, --model without onnxruntime.
        return _fail(_where(e) + str(e), 2)
    except Yolo3DHTTPError as e:
        where = _where(e)
        if e.is_client_error:
            return _fail(f"{where}the server refused the request (HTTP {e.status}): {e.detail}", 2)
        return _fail(f"{where}the server failed (HTTP {e.status}): {e.detail}", 1)
    except Yolo3DError as e:
        return _fail(str(e), 1)


def _where(e: Exception) -> str:
    """'FRAME: ' for an error of one frame (_detect_in_order marks them), else ''."""
    where = getattr(e, "where", None)
    return f"{where}: " if where else ""


def _fail(message: str, status: int) -> int:
    print(f"yolo3d detect: error: {message}", file=sys.stderr)
    return status


def _run(args: argparse.Namespace) -> int:
    local = args.model is not None
    url = args.url or (None if local else os.environ.get("YOLO3D_URL"))
    if local and args.url:
        raise CommandError("give --url (a server) or --model (a bundle, here), not both")
    if not local and not url:
        raise CommandError("no server given: pass --url URL (or set YOLO3D_URL), or --model "
                           "BUNDLE to detect here without a server")
    api_key = args.api_key or os.environ.get("YOLO3D_API_KEY") or None
    if args.format == "kitti" and not args.calib:
        raise CommandError("--format kitti needs --calib: KITTI result lines are boxes in the "
                           "camera frame, which only the calib relates to the LiDAR's")
    if args.out_dir and args.format != "kitti":
        raise CommandError("--out-dir writes KITTI result files: use it with --format kitti")
    if args.concurrency < 1:
        raise CommandError(f"--concurrency must be >= 1, got {args.concurrency}")
    for option, path in (("--out", args.out), ("--rerun", args.rerun)):
        if path and Path(path).exists() and not args.overwrite:
            raise CommandError(f"{option} {path} already exists: pass --overwrite to replace it")
    extrinsic = sensor_frame.load_extrinsic(args.extrinsic) if args.extrinsic else None
    if extrinsic is not None and args.sensor_height is not None:
        raise CommandError("give --sensor-height or --extrinsic, not both: the extrinsic's "
                           "translation holds the sensor's height")
    try:
        source = recording.open_source([Path(f) for f in args.files], args.topic,
                                       args.input_format)
    except recording.RecordingError as e:
        raise CommandError(str(e)) from None
    with source:
        if source.kind == "files":
            _check_names(args, source.files)
        calib_of = _calib_lookup(args.calib, source)
        options = dict(score_threshold=args.score_threshold, nms_iou=args.nms_iou,
                       classes=args.classes, max_detections=args.max_detections,
                       point_dims=args.point_dims, reflectance_scale=args.reflectance_scale,
                       corners=args.corners, sensor_height=args.sensor_height,
                       extrinsic=extrinsic)
        if args.image_size:
            options.update(image_width=args.image_size[0], image_height=args.image_size[1])
        if local:
            from yolo3d.client.local import LocalDetector

            detector = LocalDetector(args.model, provider=args.provider)
        else:
            from yolo3d.client.sdk import Yolo3DClient

            detector = Yolo3DClient(url, timeout=args.timeout, retries=args.retries,
                                    api_key=api_key)
        with detector, Outputs(args, source, detector) as outputs:
            progress = _progress_bar(source.total)
            try:
                for frame, result in _detect_in_order(detector, source, calib_of, options,
                                                      1 if local else args.concurrency):
                    outputs.add(frame, result)
                    progress.update()
            finally:
                progress.close()
    return 0


def _check_names(args: argparse.Namespace, files: list[Path]) -> None:
    """Outputs named by the frame (--show's pictures, --out-dir's files) need unique names."""
    if not (args.show or args.out_dir):
        return
    stems = [f.stem for f in files]
    repeated = sorted({s for s in stems if stems.count(s) > 1})
    if repeated:
        raise CommandError(f"several files are named {repeated[0]}: their "
                           f"{'pictures' if args.show else 'result files'} would "
                           "overwrite each other")


def frame_label(frame: recording.Frame) -> str:
    """How messages name a frame: its file, or its topic and message index."""
    return str(frame.path) if frame.path is not None else f"{frame.topic} message {frame.index}"


def frame_meta(frame: recording.Frame) -> dict:
    """The keys that say which frame a JSON answer is of: the file, or the message's topic,
    index, header stamp, receive time and frame id."""
    if frame.path is not None:
        return {"file": str(frame.path)}
    return {"topic": frame.topic, "index": frame.index, "stamp_ns": frame.stamp_ns,
            "log_time_ns": frame.log_time_ns, "frame_id": frame.frame_id}


def _detect_in_order(detector, source: recording.Source, calib_of, options: dict,
                     concurrency: int):
    """-> (frame, DetectResponse) for each frame of the source, in its order, with up to
    `concurrency` requests in flight; the frames are read as they are needed, so a long drive
    is never held in memory whole. A failure names its frame (the exception's `where`)."""
    def one(frame: recording.Frame):
        return detector.detect(frame.data, input_format=frame.format, calib=calib_of(frame),
                               **options)

    def result(frame, future):
        try:
            return frame, future.result()
        except Exception as e:
            e.where = frame_label(frame)
            raise

    pool = ThreadPoolExecutor(max_workers=concurrency, thread_name_prefix="yolo3d-detect")
    pending: deque = deque()
    try:
        for frame in source:
            pending.append((frame, pool.submit(one, frame)))
            if len(pending) >= concurrency:
                yield result(*pending.popleft())
        while pending:
            yield result(*pending.popleft())
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


class Outputs:
    """Where each frame's answer goes, as it comes: stdout (a table block, JSON collected into
    one document, a JSON line, KITTI lines or result files), --show's pictures, --out's MCAP
    and --rerun's recording. A context manager: the JSON document is printed and the
    recordings closed when it ends."""

    def __init__(self, args: argparse.Namespace, source: recording.Source, detector):
        self.args, self.total = args, source.total
        self.out_dir = Path(args.out_dir) if args.out_dir else None
        self.json: list[dict] = []
        self.warned: set[str] = set()
        self.count = 0
        self.ranges = _model_ranges(detector) if args.show else None
        self.scenes = []
        for path, make in ((args.out, _mcap_writer), (args.rerun, _rerun_writer)):
            if path:
                self.scenes.append(make(Path(path), args.overwrite))
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)

    def __enter__(self) -> Outputs:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        for scene in self.scenes:
            scene.close()
        if exc_type is None:
            if self.args.format == "json":
                print(json.dumps(self.json[0] if len(self.json) == 1 else self.json, indent=2))
            for path in (self.args.out, self.args.rerun):
                if path:
                    print(f"wrote {path} ({self.count} frames)", file=sys.stderr)

    def add(self, frame: recording.Frame, r: DetectResponse) -> None:
        args, label, i = self.args, frame_label(frame), self.count
        self.count += 1
        for note in (r.input.warnings if r.input else []):
            if note not in self.warned:  # a drive's thousand frames warn once, not a thousand
                self.warned.add(note)
                print(f"yolo3d detect: warning: {label}: {note}", file=sys.stderr)
        if args.format == "table":
            print(("\n" if i else "") + format_table(label, r))
        elif args.format in ("json", "jsonl"):
            obj = {**frame_meta(frame), **r.model_dump(mode="json", by_alias=True)}
            if args.format == "json":
                self.json.append(obj)
            else:
                print(json.dumps(obj), flush=True)
        else:
            self._kitti(frame, label, r, i)
        if self.scenes or args.show:
            raw = _sensor_points(frame, r.input, args.point_dims)
        for scene in self.scenes:
            scene.write(frame.log_time_ns, frame.stamp_ns, frame.frame_id, raw,
                        _scene_boxes(r))
        if args.show:
            out = _show_path(args.show, frame.name, self.total)
            transform = r.input.transform if r.input else None
            points = sensor_frame.apply_transform(raw, np.array(transform) if transform else None)
            render_bev(points, r.detections, out, self.ranges,
                       title=f"{Path(label).name}: {len(points)} points, "
                             f"{len(r.detections)} detections", theme=args.theme)
            print(f"wrote {out}", file=sys.stderr)

    def _kitti(self, frame: recording.Frame, label: str, r: DetectResponse, i: int) -> None:
        lines = kitti_lines(r)
        if self.out_dir is not None:
            target = self.out_dir / f"{frame.name}.txt"
            target.write_text("".join(line + "\n" for line in lines))
            print(f"wrote {target} ({len(lines)} objects)", file=sys.stderr)
            return
        if self.total > 1:  # as `head` separates files, so the blocks can be split again
            print(f"{'' if i == 0 else chr(10)}==> {label} <==")
        for line in lines:
            print(line)


def _calib_lookup(calib: str | None, source: recording.Source):
    """--calib -> frame -> its calib path (or None): one file for every frame, or a folder of
    <frame>.txt (KITTI's training/calib), checked for every file before anything is sent."""
    if calib is None:
        return lambda frame: None
    path = Path(calib)
    if path.is_file():
        return lambda frame: path
    if not path.is_dir():
        raise CommandError(f"no such calib file or folder: {path}")
    if source.kind != "files":
        raise CommandError(f"--calib {path} is a folder of calibs by file name; a recording's "
                           "frames share one: give a calib file")
    stems = [Path(f).stem for f in source.files]
    missing = [str(path / f"{s}.txt") for s in stems if not (path / f"{s}.txt").is_file()]
    if missing:
        raise CommandError(f"--calib folder {path} has no calib for "
                           f"{', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}")
    return lambda frame: path / f"{frame.name}.txt"


def _show_path(show: str, name: str, total: int) -> Path:
    """--show OUT.png -> a frame's PNG: OUT.png for one frame, OUT_<name>.png for several."""
    out = Path(show)
    if total == 1:
        return out
    return out.with_name(f"{out.stem}_{name}{out.suffix or '.png'}")


class _NoBar:
    def update(self) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(total: int):
    """A tqdm bar on stderr for several frames (update() per frame, close()), shown only on a
    terminal so that logs and captured output stay clean."""
    if total < 2:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc="detect", unit="frame", file=sys.stderr, disable=None,
                leave=False)


def _sensor_points(frame: recording.Frame, info: InputInfo | None,
                   point_dims: int | None) -> np.ndarray:
    """A frame's points (N, 4) float32 in its sensor's frame, read as the detector read them
    (format, reflectance scale), before any --sensor-height / --extrinsic move."""
    fmt = info.format if info is not None else frame.format
    scale = info.reflectance_scale if info is not None else pointcloud.AUTO
    points, _ = pointcloud.read_cloud(frame.data, fmt, reflectance_scale=scale,
                                      point_dims=point_dims or pointcloud.KITTI_BIN_COLUMNS)
    return points


def _boxes(detections: list[Detection]) -> np.ndarray:
    """An answer's detections -> boxes (M, 7) x, y, z, l, w, h, yaw float64."""
    return np.array([[d.x, d.y, d.z, d.l, d.w, d.h, d.yaw] for d in detections],
                    dtype=np.float64).reshape(-1, 7)


def _scene_boxes(r: DetectResponse):
    """An answer's detections -> scene_log.SceneBoxes in the sensor's frame (the answer's boxes
    are in the model's; input.transform took the points there)."""
    from yolo3d.scene_log import boxes_from_yaw

    transform = r.input.transform if r.input is not None else None
    return boxes_from_yaw(_boxes(r.detections), [d.cls for d in r.detections],
                          np.array([d.score for d in r.detections], dtype=np.float64),
                          np.array(transform) if transform is not None else None)


def _mcap_writer(path: Path, overwrite: bool):
    from yolo3d.scene_log import McapSceneWriter

    return McapSceneWriter(path, overwrite=overwrite)


def _rerun_writer(path: Path, overwrite: bool):
    from yolo3d.scene_log import RerunSceneWriter

    return RerunSceneWriter(path, overwrite=overwrite)


def format_table(label: str | Path, r: DetectResponse) -> str:
    """One frame's block: a header (its label: the file), a row per detection, a summary line."""
    n = len(r.detections)
    lines = [f"{label}: {n} detection{'s' if n != 1 else ''}"]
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


def _model_ranges(client: Yolo3DClient | LocalDetector) -> dict[str, tuple[float, float]] | None:
    """The served model's x/y/z ranges from /v1/model's manifest, or None if it has none."""
    config = client.model_info().get("manifest", {}).get("config", {})
    try:
        return {k: (float(config[k][0]), float(config[k][1]))
                for k in ("x_range", "y_range", "z_range")}
    except (KeyError, TypeError, IndexError, ValueError):
        return None


def render_bev(points: np.ndarray, detections: list[Detection], out: Path,
               ranges: dict[str, tuple[float, float]] | None = None,
               title: str | None = None, theme: str = "light") -> Path:
    """points (N, >=3) LiDAR frame + detections -> a bird's-eye-view PNG at `out` (returned):
    drawing.detections_picture (points coloured by height with its scale, each box's footprint
    and heading tick in its class's colour, labels that do not overlap, a legend, a scale bar).
    ranges: the x/y/z ranges of the view ("x_range": (lo, hi), ...), the bulk of the cloud when
    None; theme "light" or "dark"."""
    return drawing.detections_picture(points, _boxes(detections), [d.cls for d in detections],
                                      np.array([d.score for d in detections]), out,
                                      ranges=ranges, title=title, theme=theme)
