"""A trained checkpoint -> a self-describing model bundle, the folder the service runs.

    bundles/NAME/
        model.json          manifest: config, input contract, graphs with SHA-256, versions,
                            training summary (server/bundle.py reads and verifies it)
        vfe.onnx            fp32   points (P, 7), voxel_of (P,), num_points (N,) -> features (N, C)
        3dnet.onnx          fp32   features (N, C), coords (N, 3) -> head (1, A*(8+K+D), H', W')
        3dnet.openvino.onnx fp32   the same function, its sparse front in the form OpenVINO
                            runs faster (listed as the fp32 variant's "3dnet_openvino")
        vfe.fp16.onnx       fp16 weights and arithmetic, float32 inputs and outputs (for CUDA)
        3dnet.fp16.onnx
        3dnet.int8.onnx     static QDQ int8, calibrated on synthetic frames (the int8 variant
                            keeps the fp32 VFE: it is a few per cent of the time and its
                            max-pool over points is where quantisation error would pile up)

Every graph also carries the config in its metadata (`yolo3d.config`), so a graph that leaves its
bundle still says what it expects.
"""
from __future__ import annotations

import datetime as _dt
import json
from importlib import metadata
from pathlib import Path

import onnx

from yolo3d.export.onnx_export import OPSET, export_graphs
from yolo3d.model.config import Config
from yolo3d.model.manifest import BUNDLE_FORMAT, MANIFEST, RUNTIME_GRAPHS, sha256

PRECISIONS = ("fp32", "fp16", "int8")
# Frames of the calibration set for int8: enough to see every kind of scene the generator makes.
CALIBRATION_FRAMES = 24


def input_contract(config: Config) -> dict:
    """What a client's points must be: the part of the manifest a user reads first."""
    return {
        "point_dims": 4,
        "columns": ["x", "y", "z", "reflectance"],
        "dtype": "float32, little-endian, row-major (the KITTI velodyne .bin layout)",
        "frame": "LiDAR: x forward, y left, z up, metres",
        "reflectance_range": list(config.reflectance_range),
        "sensor_height_m": config.sensor_height,
        "range": {"x": list(config.x_range), "y": list(config.y_range), "z": list(config.z_range)},
    }


def _set_metadata(path: Path, config: Config, graph: str, precision: str) -> None:
    m = onnx.load(str(path))
    del m.metadata_props[:]
    for key, value in (("yolo3d.format", BUNDLE_FORMAT), ("yolo3d.graph", graph),
                       ("yolo3d.precision", precision),
                       ("yolo3d.config", json.dumps(config.to_dict(), sort_keys=True))):
        m.metadata_props.add(key=key, value=value)
    m.doc_string = f"yolo3d {graph} ({config.preset} preset, {precision})"
    onnx.save(m, str(path))


def _to_fp16(src: Path, dst: Path) -> None:
    """fp16 weights and arithmetic, float32 at the graph's edges so callers do not change."""
    from onnxruntime.transformers.float16 import DEFAULT_OP_BLOCK_LIST, convert_float_to_float16

    # The scatters of the sparse first convolution stay fp32: onnxruntime's CPU EP has no fp16
    # ScatterND with reduction, and sums of many patches are where fp16 would round worst.
    m = convert_float_to_float16(onnx.load(str(src)), keep_io_types=True,
                                 op_block_list=list(DEFAULT_OP_BLOCK_LIST) + ["ScatterND"])
    _sort_nodes(m.graph)  # the converter appends its input casts after their consumers
    onnx.save(m, str(dst))


def _sort_nodes(graph: onnx.GraphProto) -> None:
    """Reorder a graph's nodes topologically (ONNX requires it; order is otherwise kept)."""
    ready = {i.name for i in graph.input} | {t.name for t in graph.initializer} | {""}
    pending, ordered = list(graph.node), []
    while pending:
        rest = []
        for node in pending:
            if all(name in ready for name in node.input):
                ordered.append(node)
                ready.update(node.output)
            else:
                rest.append(node)
        if len(rest) == len(pending):
            raise ValueError(f"graph {graph.name} has a cycle or a dangling input")
        pending = rest
    del graph.node[:]
    graph.node.extend(ordered)


def calibration_inputs(vfe_path: Path, data: Path, config: Config, frames: int) -> list[dict]:
    """3dnet.onnx inputs of `frames` frames of a KITTI-layout root (its train split, else all
    velodyne files), featurised by the fp32 VFE."""
    from yolo3d.model import kitti
    from yolo3d.model.ground import level_points
    from yolo3d.model.voxelize import voxelize
    from yolo3d.server.pipeline import graph_session, vfe_inputs

    data = Path(data)
    split = data / "ImageSets" / "train.txt"
    ids = (kitti.read_image_set(split) if split.exists()
           else sorted(p.stem for p in (data / "training" / "velodyne").glob("*.bin")))
    if not ids:
        raise FileNotFoundError(f"no frames for int8 calibration in {data}")
    ids = ids[:: max(1, len(ids) // frames)][:frames]
    vfe = graph_session(vfe_path, "vfe")
    feeds = []
    for fid in ids:
        points = kitti.read_velodyne(kitti.FramePaths(data, fid).velodyne)
        v = voxelize(level_points(points, config)[0], config)
        features = vfe.run(None, vfe_inputs(v))[0]
        feeds.append({"features": features, "coords": v.coords})
    return feeds


def _to_int8(src: Path, dst: Path, feeds: list[dict]) -> None:
    """Static QDQ int8 (per-channel weights, int8 activations), calibrated on `feeds`."""
    import tempfile

    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                          QuantType, quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self):
            self._it = iter(feeds)

        def get_next(self):
            return next(self._it, None)

    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        # No optimisation pass: it would constant-fold the zero grid into a 90 MB initializer.
        quant_pre_process(str(src), str(pre), skip_optimization=True, skip_symbolic_shape=True)
        quantize_static(str(pre), str(dst), Reader(), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QInt8,
                        weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax,
                        # Only the CNN is quantised: the scatter front moves values, it does
                        # not compute with them.
                        op_types_to_quantize=["Conv", "MaxPool", "LeakyRelu", "Add", "Mul"])


def training_summary(state: dict) -> dict:
    """What a checkpoint says about how it was made, for the manifest."""
    history = state.get("history") or []
    validated = [row for row in history if "3d_R40_moderate" in row]
    last = validated[-1] if validated else {}
    return {
        "data": state.get("data"),
        "epochs": state.get("epoch"),
        "steps": state.get("step"),
        "planned_epochs": state.get("config", {}).get("train", {}).get("epochs"),
        "torch": state.get("torch"),
        "validation": {
            "classes": ["Car"],
            "epoch": last.get("epoch"),
            "ap": {k: round(float(v), 4) for k, v in last.items()
                   if k.startswith(("bev_", "3d_"))},
        },
        "best_3d_R40_moderate": state.get("best"),
    }


def export_bundle(checkpoint: Path, out: Path, name: str | None = None,
                  precisions: tuple[str, ...] = ("fp32", "fp16"), calibration_data: Path | None = None,
                  progress: bool = False) -> Path:
    """Write the bundle of `checkpoint` into the folder `out`; -> the manifest's path.

    int8 needs `calibration_data` (a KITTI-layout root of synthetic or real frames)."""
    import torch

    from yolo3d.model.checkpoint import model_from_checkpoint

    bad = set(precisions) - set(PRECISIONS)
    if bad or "fp32" not in precisions:
        raise ValueError(f"precisions must include fp32 and be among {PRECISIONS}, got {precisions}")
    if "int8" in precisions and calibration_data is None:
        raise ValueError("int8 needs calibration frames: pass a KITTI-layout root (--calibration-data)")
    model, config, state = model_from_checkpoint(Path(checkpoint))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    earlier = _listed_files(out / MANIFEST)  # an export into the folder of an earlier one
    steps = ["fp32 graphs"] + [p for p in precisions if p != "fp32"]
    say = print if progress else (lambda *a, **k: None)

    say(f"[1/{len(steps)}] exporting the fp32 graphs")
    vfe, net, net_openvino = export_graphs(model, out)
    files = {"fp32": {"vfe": vfe, "3dnet": net, "3dnet_openvino": net_openvino}}
    for i, precision in enumerate(steps[1:], start=2):
        say(f"[{i}/{len(steps)}] {precision}")
        if precision == "fp16":
            files["fp16"] = {"vfe": out / "vfe.fp16.onnx", "3dnet": out / "3dnet.fp16.onnx"}
            _to_fp16(vfe, files["fp16"]["vfe"])
            _to_fp16(net, files["fp16"]["3dnet"])
        else:
            feeds = calibration_inputs(vfe, Path(calibration_data), config, CALIBRATION_FRAMES)
            files["int8"] = {"vfe": vfe, "3dnet": out / "3dnet.int8.onnx"}
            _to_int8(net, files["int8"]["3dnet"], feeds)
    written = {}  # the int8 variant shares the fp32 VFE: tag each file once, by what made it
    for precision, graphs in files.items():
        for graph, path in graphs.items():
            written.setdefault(path, (graph, precision))
    for path, (graph, precision) in written.items():
        _set_metadata(path, config, RUNTIME_GRAPHS.get(graph, graph), precision)
        onnx.checker.check_model(str(path), full_check=True)

    w, h, _ = config.grid_size
    manifest = {
        "format": BUNDLE_FORMAT,
        "name": name or out.name,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "preset": config.preset,
        "config": config.to_dict(),
        "input": input_contract(config),
        "graphs": {
            precision: {graph: {"file": path.name, "sha256": sha256(path)}
                        for graph, path in graphs.items()}
            for precision, graphs in files.items()
        },
        "io": {
            "vfe": {"inputs": {"points": ["P", config.point_features], "voxel_of": ["P"],
                               "num_points": ["N"]},
                    "outputs": {"features": ["N", config.fln_out]}},
            "3dnet": {"inputs": {"features": ["N", config.fln_out], "coords": ["N", 3]},
                      "outputs": {"head": [1, config.head_channels, *config.output_grid]}},
            "grid": {"W": w, "H": h, "D": config.grid_size[2]},
        },
        "versions": {"yolo3d": metadata.version("yolo3d"), "torch": str(torch.__version__),
                     "onnx": onnx.__version__, "opset": OPSET,
                     "onnxruntime": _ort_version()},
        "training": training_summary(state),
        "checkpoint_sha256": sha256(Path(checkpoint)),
    }
    path = out / MANIFEST
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    say(f"wrote {path}")
    # The earlier export's graphs that this one does not list (an int8 variant not asked for
    # again, a graph an older format had) would otherwise lie in the folder, and in every image
    # built from it, unread; files the earlier manifest did not list are never touched.
    for stale in sorted(earlier - {f.name for graphs in files.values() for f in graphs.values()}):
        (out / stale).unlink(missing_ok=True)
        say(f"removed {out / stale}: the earlier export's, not part of this bundle")
    return path


def _listed_files(manifest: Path) -> set[str]:
    """Every graph file a manifest lists (any format: entries are searched for "file" keys
    at any depth); empty when there is none or it does not parse."""
    try:
        graphs = json.loads(manifest.read_text()).get("graphs", {})
    except (OSError, ValueError, AttributeError):
        return set()
    found, todo = set(), [graphs]
    while todo:
        item = todo.pop()
        if isinstance(item, dict):
            if isinstance(item.get("file"), str) and Path(item["file"]).name == item["file"]:
                found.add(item["file"])
            todo.extend(item.values())
    return found


def _ort_version() -> str | None:
    try:
        import onnxruntime

        return onnxruntime.__version__
    except ImportError:
        return None

