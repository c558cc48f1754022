"""The served detector, in-process: points -> voxels -> vfe.onnx -> 3dnet.onnx -> boxes.

`Pipeline(bundle)` builds the two onnxruntime sessions once; `pipeline.detect(points)` runs one
cloud through the NumPy voxelizer, both graphs (the BEV scatter happens inside 3dnet.onnx), the
NumPy decoding and the rotated NMS, and says how long each stage took. The HTTP service,
`yolo3d predict` and the benchmarks all call this, so what is evaluated is what is served.
Torch-free: onnxruntime and the NumPy core only.

Runtimes (`provider`):
    "cuda"      onnxruntime's CUDA EP; precision fp16 when the bundle has it, else fp32
    "openvino"  the OpenVINO EP (package onnxruntime-openvino) on the CPU, bf16 by default;
                the VFE graph runs on the CPU EP of the same package (Pipeline._open)
    "cpu"       the default CPU EP, fp32 (or the bundle's int8 graphs)
    "auto"      the first of those that this onnxruntime build offers
"""
from __future__ import annotations

import json
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from yolo3d.model import kitti
from yolo3d.model.coding import decode_candidates, make_anchors
from yolo3d.model.config import Config
from yolo3d.model.ground import Plane, level_points, restore_boxes
from yolo3d.model.nms import Detections, select_detections
from yolo3d.model.results import detections_to_labels
from yolo3d.model.voxelize import Voxels, voxelize
from yolo3d.server.bundle import Bundle, BundleError, load_bundle

# The Literals type the service's settings (a bad YOLO3D_PROVIDER fails there); the tuples are
# the same values for the checks of runtime_candidates.
Provider = Literal["auto", "cuda", "openvino", "cpu"]
Precision = Literal["auto", "fp32", "fp16", "bf16", "int8"]
PROVIDERS: tuple[str, ...] = get_args(Provider)
PRECISIONS: tuple[str, ...] = get_args(Precision)
STAGES = ("voxelize", "vfe", "3dnet", "decode_nms")
# The VFE graph runs as one onnxruntime run per part of the voxels, side by side; a part smaller
# than this costs more in its thread hop (~0.1 ms) than it saves (a KITTI frame: 6k-15k voxels).
VFE_MIN_VOXELS_PER_PART = 2048
log = logging.getLogger("yolo3d.pipeline")
_ORT_NAME = {"cuda": "CUDAExecutionProvider", "openvino": "OpenVINOExecutionProvider",
             "cpu": "CPUExecutionProvider"}


class RuntimeUnavailable(ValueError):
    """The requested execution provider or precision cannot run here."""


@dataclass(frozen=True, eq=False)
class DetectOptions:
    """What one run keeps, checked against the bundle and resolved: the thresholds (the
    config's where none was given), the classes as indices (K',) int64 into config.classes
    (None: all), at most max_detections (None: no limit)."""

    score_threshold: float
    nms_iou: float
    classes: np.ndarray | None
    max_detections: int | None


@dataclass(frozen=True, eq=False)
class Prepared:
    """A cloud ready for the graphs (Pipeline.prepare): its voxels, the road plane it was
    levelled by (the flat road when config.level_ground is off) and the time it took."""

    voxels: Voxels
    plane: Plane
    voxelize_ms: float


@dataclass
class PipelineResult:
    """One cloud's detections and what it took: voxels holds the point and voxel counts,
    timings_ms the stages' wall times (voxelize, vfe, 3dnet, decode_nms, total). labels: the
    detections in KITTI's camera-2 frame (detections_to_labels), when a calib was given."""

    detections: Detections
    voxels: Voxels
    timings_ms: dict[str, float] = field(default_factory=dict)
    labels: kitti.Labels | None = None


def runtime_candidates(provider: str, precision: str, bundle: Bundle,
                       available: list[str] | None = None) -> list[tuple[str, str]]:
    """(provider, precision) as requested -> the concrete pairs to try, best first: one for an
    explicit provider, every available one for "auto" (so an onnxruntime-gpu build on a machine
    without a GPU still serves, on the CPU). RuntimeUnavailable when none fits."""
    import onnxruntime as ort

    if provider not in PROVIDERS:
        raise ValueError(f"provider must be one of {PROVIDERS}, got {provider!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    available = list(available if available is not None else ort.get_available_providers())
    if provider == "auto":
        providers = [p for p in ("cuda", "openvino", "cpu") if _ORT_NAME[p] in available]
    elif _ORT_NAME[provider] not in available:
        raise RuntimeUnavailable(f"{_ORT_NAME[provider]} is not in this onnxruntime build "
                                 f"(available: {', '.join(available)})")
    else:
        providers = [provider]
    pairs, refusals = [], []
    for prov in providers:
        prec = precision
        if prec == "auto":
            prec = {"cuda": "fp16" if "fp16" in bundle.precisions else "fp32",
                    "openvino": "bf16", "cpu": "fp32"}[prov]
        if prec == "bf16" and prov != "openvino":
            refusals.append("bf16 runs on the OpenVINO EP only (install onnxruntime-openvino)")
        elif prec in ("fp16", "int8") and prec not in bundle.precisions:
            refusals.append(f"bundle {bundle.name} has no {prec} graphs "
                            f"(it has {', '.join(bundle.precisions)})")
        else:
            pairs.append((prov, prec))
    if not pairs:
        raise RuntimeUnavailable(refusals[0])
    return pairs


def resolve_runtime(provider: str, precision: str, bundle: Bundle,
                    available: list[str] | None = None) -> tuple[str, str]:
    """The (provider, precision) to try first; see runtime_candidates."""
    return runtime_candidates(provider, precision, bundle, available)[0]


def _cores() -> int:
    """The CPUs this process may run on (a container's cpuset, not the host's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def vfe_inputs(vox: Voxels) -> dict[str, np.ndarray]:
    """The VFE graph's inputs, as the voxelizer hands them over: points (P, 7) float32,
    voxel_of (P,) int64, num_points (V,) int32."""
    return {"points": vox.points, "voxel_of": vox.voxel_of, "num_points": vox.num_points}


def split_voxels(num_points: np.ndarray, parts: int,
                 min_voxels: int = VFE_MIN_VOXELS_PER_PART) -> np.ndarray:
    """num_points (V,) -> voxel bounds (k + 1,) int64, 0 = b_0 < ... < b_k = V: k <= parts
    contiguous runs of voxels holding about equal numbers of points, none of fewer than
    min_voxels voxels (k = 1, the whole, for a small cloud or parts = 1)."""
    v, m = len(num_points), max(int(min_voxels), 1)
    k = max(1, min(int(parts), v // m))
    if k == 1:
        return np.array([0, v], dtype=np.int64)
    ends = np.cumsum(num_points, dtype=np.int64)
    # The first voxel whose points reach each k-th of the total starts the next part. Taken
    # less i * m, the i-th cut may only grow and stays in 0..v - k m: put back, every part
    # then holds at least m voxels, however skewed the cloud.
    i = np.arange(1, k)
    cuts = np.searchsorted(ends, ends[-1] * i / k, side="right") - i * m
    cuts = np.clip(np.maximum.accumulate(cuts), 0, v - k * m) + i * m
    return np.concatenate([[0], cuts, [v]]).astype(np.int64)


def vfe_part_inputs(vox: Voxels, a: int, b: int) -> dict[str, np.ndarray]:
    """The VFE graph's inputs for voxels a..b-1 alone (their points are one run of rows, since
    voxel_of is non-decreasing), renumbered from 0."""
    p0 = int(np.searchsorted(vox.voxel_of, a))
    p1 = int(np.searchsorted(vox.voxel_of, b))
    return {"points": vox.points[p0:p1], "voxel_of": vox.voxel_of[p0:p1] - a,
            "num_points": vox.num_points[a:b]}


def graph_session(path, graph: str, provider: str = "cpu", precision: str = "fp32",
                  threads: int | None = None):
    """An onnxruntime session of one of a bundle's graphs ("vfe" or "3dnet") on `provider`
    (threads: intra-op threads, None = onnxruntime's default, all cores).

    The VFE's onnxruntime kernels always run on one thread: its per-voxel max is a ScatterND
    'max', which onnxruntime's CPU kernel splits between threads with no guard on the rows it
    reduces into, so two threads would now and then lose a point of a voxel cut by their
    split (seen: a score off by 3e-4); and its small ops ran slower on two threads than on
    one (docs/performance.md)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 3  # onnxruntime's own warnings would go to stderr for every session
    if graph == "vfe":
        so.intra_op_num_threads = 1
    elif threads:
        so.intra_op_num_threads = threads
    if provider == "openvino":
        options = {"device_type": "CPU"}
        if precision == "bf16":
            options["load_config"] = json.dumps({"CPU": {"INFERENCE_PRECISION_HINT": "bf16"}})
        if threads:
            options["num_of_threads"] = str(threads)
        providers = [("OpenVINOExecutionProvider", options), "CPUExecutionProvider"]
    elif provider == "cuda":
        providers = ["CUDAExecutionProvider", "CPUExecutionProvider"]
    else:
        providers = ["CPUExecutionProvider"]
    try:
        sess = ort.InferenceSession(str(path), so, providers=providers)
    except Exception as e:  # onnxruntime raises its own types for a malformed graph
        raise BundleError(f"{path} could not be loaded by onnxruntime: {e}") from None
    # A provider that rejects an option or a graph silently falls back to the CPU EP.
    if sess.get_providers()[0] != _ORT_NAME[provider]:
        raise RuntimeUnavailable(f"{_ORT_NAME[provider]} did not take {path.name} (onnxruntime "
                                 f"fell back to {sess.get_providers()[0]})")
    return sess


class Pipeline:
    """The two graphs of a bundle on one runtime, plus the NumPy steps around them."""

    def __init__(self, bundle: Bundle | str | os.PathLike | None = None, provider: str = "auto",
                 precision: str = "auto", threads: int | None = None,
                 vfe_parts: int | None = None):
        """threads: onnxruntime / OpenVINO threads of 3dnet (None: all cores); vfe_parts: the
        VFE graph's runs side by side (_features; None: one per thread on the OpenVINO
        runtime, one elsewhere)."""
        if vfe_parts is not None and (isinstance(vfe_parts, bool) or int(vfe_parts) < 1):
            raise ValueError(f"vfe_parts must be an integer >= 1, got {vfe_parts!r}")
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
        self.config: Config = self.bundle.config
        candidates = runtime_candidates(provider, precision, self.bundle)
        for i, (prov, prec) in enumerate(candidates):
            try:
                self._open(prov, prec, threads, vfe_parts)
                break
            except RuntimeUnavailable as e:
                if i == len(candidates) - 1:
                    raise
                log.warning("%s; trying %s next", e, _ORT_NAME[candidates[i + 1][0]])
        self._check_metadata()
        self.anchors = make_anchors(self.config)

    def _open(self, provider: str, precision: str, threads: int | None,
              vfe_parts: int | None) -> None:
        graph_precision = "fp32" if precision == "bf16" else precision
        files = {g: self.bundle.graph(graph_precision, g) for g in ("vfe", "3dnet")}
        # 3dnet's sparse front in the form OpenVINO runs faster, where the bundle has it
        # (export/onnx_export.py: _sparse_first_conv); a bundle of before has one form only.
        if provider == "openvino" and self.bundle.has_graph(graph_precision, "3dnet_openvino"):
            files["3dnet"] = self.bundle.graph(graph_precision, "3dnet_openvino")
        # OpenVINO's ONNX reader refuses the VFE's ScatterND 'max', and that graph is a few
        # small scatters and gathers, which onnxruntime's own CPU kernels run about twice as
        # fast as OpenVINO runs the same function in ops it reads (docs/performance.md): on
        # the OpenVINO runtime the VFE runs on the CPU EP beside it, 3dnet on OpenVINO.
        vfe_provider = "cpu" if provider == "openvino" else provider
        vfe = graph_session(files["vfe"], "vfe", vfe_provider, precision, threads)
        net = graph_session(files["3dnet"], "3dnet", provider, precision, threads)
        self.provider, self.precision, self.graph_files = provider, precision, files
        self._vfe, self._net = vfe, net
        # The VFE's runs are single-threaded (graph_session), so on the OpenVINO runtime the
        # cores it would leave idle each take a part of the voxels (_features): served, its
        # stage fell 4.3-4.5 -> 2.8-2.9 ms. Not on the CPU EP: 3dnet's onnxruntime workers spin
        # on after each run (3dnet needs that spinning: 1.5x slower without it here), and a
        # second VFE part, competing with them for a core, was 0.5 ms slower than one run
        # (docs/performance.md). A GPU runs it whole.
        if vfe_parts is None:
            vfe_parts = max(1, threads or _cores()) if provider == "openvino" else 1
        self.vfe_parts = int(vfe_parts)
        self._vfe_pool = (ThreadPoolExecutor(self.vfe_parts - 1, thread_name_prefix="yolo3d-vfe")
                          if self.vfe_parts > 1 else None)

    def _check_metadata(self) -> None:
        """The config inside each graph must be the manifest's: a graph from another export
        copied into the folder (with a fixed-up hash) is still refused."""
        want = self.bundle.manifest["config"]
        for graph, sess in (("vfe", self._vfe), ("3dnet", self._net)):
            meta = sess.get_modelmeta().custom_metadata_map
            try:
                got = json.loads(meta["yolo3d.config"])
            except (KeyError, json.JSONDecodeError):
                raise BundleError(f"{self.graph_files[graph]} carries no yolo3d config in its "
                                  "metadata: not a graph yolo3d export wrote") from None
            if got != json.loads(json.dumps(want)):
                raise BundleError(f"{self.graph_files[graph]} was exported with another config "
                                  "than the manifest's")
            # The other graph of the same export in this one's place (hash fixed up) has the
            # right config; only its role says so (else it fails on the first run, or serves 500s).
            if meta.get("yolo3d.graph") != graph:
                raise BundleError(f"{self.graph_files[graph]} is the {meta.get('yolo3d.graph')!r} "
                                  f"graph, not the {graph} graph the manifest lists it as")
            # bf16 runs the fp32 graphs; the int8 variant keeps the fp32 VFE.
            want_precision = {"bf16": "fp32", "int8": "fp32" if graph == "vfe" else "int8"}.get(
                self.precision, self.precision)
            if meta.get("yolo3d.precision") != want_precision:
                raise BundleError(f"{self.graph_files[graph]} is a {meta.get('yolo3d.precision')} "
                                  f"graph, listed as {want_precision}")

    @property
    def runtime(self) -> str:
        """E.g. 'OpenVINOExecutionProvider bf16'."""
        return f"{_ORT_NAME[self.provider]} {self.precision}"

    def detect(self, points: np.ndarray, score_threshold: float | None = None,
               nms_iou: float | None = None, classes: tuple[str, ...] | None = None,
               max_detections: int | None = None, calib: kitti.Calib | None = None,
               image_size: tuple[int, int] = kitti.DEFAULT_IMAGE_SIZE) -> PipelineResult:
        """points (N, >=4) float32 LiDAR frame (x, y, z, reflectance 0..1; extra columns and
        rows with NaN/Inf are dropped and counted) -> PipelineResult. Thresholds default to the
        bundle's config; `classes` restricts the output to those class names; with a calib the
        result carries the camera-frame labels too (image_size: width, height in pixels)."""
        options = self.options(score_threshold, nms_iou, classes, max_detections)
        return self.run(points, options, calib, image_size)

    def options(self, score_threshold: float | None = None, nms_iou: float | None = None,
                classes: tuple[str, ...] | None = None,
                max_detections: int | None = None) -> DetectOptions:
        """A run's options, checked and resolved; ValueError for one out of range or a class
        name this model does not have. Apart from `run` so that the service can refuse a
        request before it reads the upload."""
        cfg = self.config
        score_threshold = cfg.score_threshold if score_threshold is None else float(score_threshold)
        nms_iou = cfg.nms_iou if nms_iou is None else float(nms_iou)
        if not 0.0 <= score_threshold <= 1.0:
            raise ValueError(f"score_threshold must be in [0, 1], got {score_threshold}")
        if not 0.0 < nms_iou <= 1.0:
            raise ValueError(f"nms_iou must be in (0, 1], got {nms_iou}")
        if max_detections is not None and max_detections < 1:
            raise ValueError(f"max_detections must be >= 1, got {max_detections}")
        class_idx = None
        if classes is not None:
            unknown = [c for c in classes if c not in cfg.classes]
            if unknown:
                raise ValueError(f"unknown classes {unknown}; this model detects "
                                 f"{', '.join(cfg.classes)}")
            class_idx = np.array([cfg.classes.index(c) for c in classes], dtype=np.int64)
        return DetectOptions(score_threshold, nms_iou, class_idx, max_detections)

    def run(self, points: np.ndarray, options: DetectOptions, calib: kitti.Calib | None = None,
            image_size: tuple[int, int] = kitti.DEFAULT_IMAGE_SIZE) -> PipelineResult:
        """points (N, >=4) float32 -> PipelineResult, as detect does, with options that
        Pipeline.options resolved."""
        return self.finish(self.prepare(points), options, calib, image_size)

    def prepare(self, points: np.ndarray) -> Prepared:
        """The NumPy steps before the graphs: points (N, >=4) float32 -> Prepared (levelled to
        the road where config.level_ground says so, voxelized). Apart from `finish` for what
        needs the voxels alone (head, the benchmarks that time a graph); the service runs both
        in one go: preparing the next request beside the current one's graphs did not pay on
        2 cores (docs/performance.md)."""
        t0 = time.perf_counter()
        points, plane = level_points(points, self.config)  # timed as voxelize
        vox = voxelize(points, self.config)
        return Prepared(vox, plane, (time.perf_counter() - t0) * 1e3)

    def finish(self, prepared: Prepared, options: DetectOptions,
               calib: kitti.Calib | None = None,
               image_size: tuple[int, int] = kitti.DEFAULT_IMAGE_SIZE) -> PipelineResult:
        """The graphs, decoding, NMS and the camera frame of a prepared cloud -> PipelineResult;
        timings_ms["total"] counts prepare's time and this one's, not a wait between them."""
        cfg = self.config
        vox = prepared.voxels
        t1 = time.perf_counter()
        if len(vox.coords) == 0:  # nothing in range: no boxes, by definition, and no graph run
            det = Detections(np.zeros((0, 7)), np.zeros(0), np.zeros(0, dtype=np.int64))
            ms = {"vfe": 0.0, "3dnet": 0.0, "decode_nms": 0.0}
        else:
            features = self._features(vox)
            t2 = time.perf_counter()
            head = self._head(vox, features)
            t3 = time.perf_counter()
            boxes, objectness, probs = decode_candidates(head[0], self.anchors, cfg,
                                                         options.score_threshold)
            det = select_detections(boxes, objectness, probs, options.score_threshold,
                                    options.nms_iou, max_detections=options.max_detections,
                                    classes=options.classes)
            det.boxes = restore_boxes(det.boxes, prepared.plane, cfg)
            t4 = time.perf_counter()
            ms = {k: float(v) for k, v in zip(STAGES[1:], np.diff([t1, t2, t3, t4]) * 1e3)}
        labels = None if calib is None else detections_to_labels(det, cfg, calib, image_size)
        total = prepared.voxelize_ms + (time.perf_counter() - t1) * 1e3
        return PipelineResult(det, vox, {"voxelize": prepared.voxelize_ms, **ms, "total": total},
                              labels)

    def _features(self, vox: Voxels) -> np.ndarray:
        """vfe.onnx: the voxels' points (P, 7) -> voxel features (V, C).

        With vfe_parts > 1 the voxels are cut into up to that many runs (`split_voxels`) and the
        graph runs once per part, side by side (onnxruntime lets go of the GIL while it runs). A
        voxel's features depend on its own points alone and each row's arithmetic does not
        depend on the batch, so the result is bit for bit that of one run (tests), and each run
        keeps the one thread that the graph's ScatterND 'max' needs (graph_session)."""
        bounds = split_voxels(vox.num_points, self.vfe_parts)
        if len(bounds) == 2:
            return self._vfe.run(None, vfe_inputs(vox))[0]
        rest = [self._vfe_pool.submit(self._vfe.run, None, vfe_part_inputs(vox, a, b))
                for a, b in zip(bounds[1:-1], bounds[2:])]
        first = self._vfe.run(None, vfe_part_inputs(vox, 0, int(bounds[1])))[0]
        return np.concatenate([first, *(f.result()[0] for f in rest)])

    def _head(self, vox: Voxels, features: np.ndarray) -> np.ndarray:
        """3dnet.onnx: voxel features (V, C) + coords (V, 3) -> head (1, A*(8+K+D), H', W')."""
        return self._net.run(None, {"features": features, "coords": vox.coords})[0]

    def head(self, points: np.ndarray) -> np.ndarray:
        """The raw head output (1, A*(8+K+D), H', W') of one cloud, for parity checks."""
        vox = self.prepare(points).voxels
        return self._head(vox, self._features(vox))

    def warmup(self, rounds: int = 2) -> None:
        """Run a synthetic cloud through so the first request does not pay for lazy set-up."""
        rng = np.random.default_rng(0)
        lo = [self.config.x_range[0], self.config.y_range[0], self.config.z_range[0]]
        hi = [self.config.x_range[1], self.config.y_range[1], self.config.z_range[1]]
        pts = np.c_[rng.uniform(lo, hi, (20000, 3)), rng.uniform(0, 1, 20000)].astype(np.float32)
        for _ in range(rounds):
            self.detect(pts)
