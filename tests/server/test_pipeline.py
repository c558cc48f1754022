"""The in-process served pipeline: runtimes, options, edge-sized clouds (torch-free)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from tests.conftest import SAMPLE_IDS
from yolo3d.cli import main
from yolo3d.model import kitti
from yolo3d.model.manifest import MANIFEST
from yolo3d.model.results import detections_to_labels
from yolo3d.server.bundle import DEFAULT_BUNDLE, load_bundle
from yolo3d.server.pipeline import (Pipeline, RuntimeUnavailable, resolve_runtime, runtime_candidates,
                                    split_voxels)

CPU, OV, CUDA = "CPUExecutionProvider", "OpenVINOExecutionProvider", "CUDAExecutionProvider"


@pytest.fixture(scope="module")
def pipeline():
    return Pipeline(provider="cpu", precision="fp32")


@pytest.fixture(scope="module")
def cloud(kitti_root):
    return kitti.read_velodyne(kitti.FramePaths(kitti_root, "000001").velodyne)


def test_runtime_choice():
    b = load_bundle()
    assert resolve_runtime("auto", "auto", b, [CUDA, CPU]) == ("cuda", "fp16")
    assert resolve_runtime("auto", "auto", b, [OV, CPU]) == ("openvino", "bf16")
    assert resolve_runtime("auto", "auto", b, [CPU]) == ("cpu", "fp32")
    with pytest.raises(RuntimeUnavailable, match="has no int8 graphs"):
        resolve_runtime("cpu", "int8", b, [OV, CPU])  # the shipped bundle leaves int8 out
    assert resolve_runtime("openvino", "fp32", b, [OV, CPU]) == ("openvino", "fp32")
    with pytest.raises(RuntimeUnavailable, match="CUDAExecutionProvider is not in this"):
        resolve_runtime("cuda", "auto", b, [CPU])
    with pytest.raises(RuntimeUnavailable, match="bf16 runs on the OpenVINO EP only"):
        resolve_runtime("cpu", "bf16", b, [CPU])
    with pytest.raises(ValueError, match="provider must be one of"):
        resolve_runtime("tpu", "auto", b, [CPU])
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_runtime("cpu", "fp8", b, [CPU])


def test_detects_cars_in_a_real_frame(pipeline, cloud):
    r = pipeline.detect(cloud, score_threshold=0.3)
    det = r.detections
    assert len(det) >= 3 and set(det.classes.tolist()) <= {0, 1, 2}
    assert (np.diff(det.scores) <= 0).all() and (det.scores >= 0.3).all()
    assert set(r.timings_ms) == {"voxelize", "vfe", "3dnet", "decode_nms", "total"}
    assert r.timings_ms["total"] >= r.timings_ms["vfe"] + r.timings_ms["3dnet"] > 0
    assert r.voxels.points_received == len(cloud) and 0 < r.voxels.points_kept < len(cloud)
    cfg = pipeline.config
    inside = ((det.boxes[:, 0] >= cfg.x_range[0]) & (det.boxes[:, 0] < cfg.x_range[1])
              & (det.boxes[:, 1] >= cfg.y_range[0]) & (det.boxes[:, 1] < cfg.y_range[1]))
    assert inside.all()
    cars = det.boxes[det.classes == 0]
    assert len(cars) and ((cars[:, 3] > 3.0) & (cars[:, 3] < 6.0)).all()  # car-sized lengths


def test_options(pipeline, cloud):
    base = pipeline.detect(cloud, score_threshold=0.2)
    high = pipeline.detect(cloud, score_threshold=0.6)
    assert len(high.detections) < len(base.detections)
    assert np.isin(high.detections.scores, base.detections.scores).all()
    cars = pipeline.detect(cloud, score_threshold=0.2, classes=("Car",)).detections
    assert len(cars) and (cars.classes == 0).all()
    two = pipeline.detect(cloud, score_threshold=0.2, max_detections=2).detections
    np.testing.assert_array_equal(two.scores, base.detections.scores[:2])
    for bad, msg in [(dict(score_threshold=1.5), "score_threshold"), (dict(nms_iou=0.0), "nms_iou"),
                     (dict(max_detections=0), "max_detections"),
                     (dict(classes=("Truck",)), "unknown classes")]:
        with pytest.raises(ValueError, match=msg):
            pipeline.detect(cloud, **bad)


def test_the_vfe_runs_on_one_thread_whatever_was_asked(cloud):
    # Its ScatterND 'max' is split between threads with no guard on the rows it reduces into
    # (onnxruntime's CPU kernel): on one thread it cannot lose a point; 3dnet gets what was asked.
    two = Pipeline(provider="cpu", precision="fp32", threads=2)
    assert two._vfe.get_session_options().intra_op_num_threads == 1
    assert two._net.get_session_options().intra_op_num_threads == 2
    first = two.detect(cloud).detections
    for _ in range(3):  # and so the same cloud gives the same bits, run after run
        again = two.detect(cloud).detections
        np.testing.assert_array_equal(again.boxes, first.boxes)
        np.testing.assert_array_equal(again.scores, first.scores)


def test_split_voxels_into_contiguous_runs_of_about_equal_points():
    rng = np.random.default_rng(0)
    even = rng.integers(1, 17, 15_000)
    skewed = np.r_[np.full(3_000, 16), np.ones(12_000, dtype=np.int64)]  # the dense voxels first
    # Dense in the middle: equal shares of the points would cut there twice, 300 voxels apart.
    middle = np.r_[np.ones(6_000, dtype=np.int64), np.full(300, 16), np.ones(6_000, dtype=np.int64)]
    for num in (even, skewed, middle):
        for parts in (1, 2, 3, 4, 8):
            b = split_voxels(num, parts, min_voxels=2048)
            k = len(b) - 1
            assert k == min(parts, len(num) // 2048)
            assert b[0] == 0 and b[-1] == len(num)
            if k > 1:
                assert np.diff(b).min() >= 2048  # never a sliver of a part
            if num is even:  # each part within one voxel's points of an equal share
                ends = np.r_[0, np.cumsum(num)][b]
                assert np.abs(np.diff(ends) - num.sum() / k).max() <= 16
    # The skewed cloud's equal cut would leave its first part under the minimum: it is moved.
    assert list(split_voxels(skewed, 2, min_voxels=2048)) == [0, 2048, 15_000]
    assert list(split_voxels(np.ones(3_000, dtype=np.int64), 2, min_voxels=2048)) == [0, 3_000]
    assert list(split_voxels(even, 1)) == [0, 15_000]
    for bad in (0, -1, True):
        with pytest.raises(ValueError, match="vfe_parts"):
            Pipeline(provider="cpu", precision="fp32", vfe_parts=bad)


def test_the_vfe_in_parts_gives_the_bits_of_one_run(kitti_root):
    # Each voxel's features depend on its own points alone: cut into parts run side by side,
    # the graph must give exactly what one run gives, and so the same boxes.
    one, four = (Pipeline(provider="cpu", precision="fp32", vfe_parts=k) for k in (None, 4))
    assert (one.vfe_parts, four.vfe_parts) == (1, 4)  # the CPU EP runs it whole unless asked
    for fid in SAMPLE_IDS:
        points = kitti.read_velodyne(kitti.FramePaths(kitti_root, fid).velodyne)
        vox = one.prepare(points).voxels
        assert len(split_voxels(vox.num_points, 4)) >= 3  # a KITTI frame (6k-15k voxels) is cut
        np.testing.assert_array_equal(four._features(vox), one._features(vox))
        a, b = one.detect(points).detections, four.detect(points).detections
        np.testing.assert_array_equal(a.boxes, b.boxes)
        np.testing.assert_array_equal(a.scores, b.scores)


@pytest.mark.parametrize("form", ["shipped", "without the OpenVINO form"])
def test_on_openvino_the_vfe_runs_on_the_cpu_ep(monkeypatch, pipeline, cloud, tmp_path, form):
    # OpenVINO's reader refuses the VFE's ScatterND 'max', and onnxruntime's own kernels run
    # that graph about twice as fast (docs/performance.md): only 3dnet goes to OpenVINO, in
    # the form OpenVINO runs faster (its sparse front in scatters) where the bundle has one.
    import onnxruntime as ort

    from yolo3d.server import pipeline as module

    bundle, net = DEFAULT_BUNDLE, "3dnet.openvino.onnx"
    if form != "shipped":  # a bundle exported before that form existed
        bundle, net = tmp_path / "bundle", "3dnet.onnx"
        shutil.copytree(DEFAULT_BUNDLE, bundle)
        manifest = json.loads((bundle / MANIFEST).read_text())
        del manifest["graphs"]["fp32"]["3dnet_openvino"]
        (bundle / MANIFEST).write_text(json.dumps(manifest))
    asked, real = {}, module.graph_session

    def recording(path, graph, provider="cpu", precision="fp32", threads=None):
        asked[graph] = (provider, path.name)
        return real(path, graph, "cpu", "fp32", threads)  # no OpenVINO EP on this machine

    monkeypatch.setattr(ort, "get_available_providers", lambda: [OV, CPU])
    monkeypatch.setattr(module, "graph_session", recording)
    p = Pipeline(bundle, provider="openvino", precision="bf16", threads=2)
    assert asked == {"vfe": ("cpu", "vfe.onnx"), "3dnet": ("openvino", net)}
    assert p.vfe_parts == 2  # one VFE part a thread beside OpenVINO's 3dnet
    assert p.runtime == "OpenVINOExecutionProvider bf16"
    # the two forms compute one function, up to float summation order
    ours, ref = p.head(cloud), pipeline.head(cloud)
    assert np.linalg.norm(ours - ref) / np.linalg.norm(ref) <= 1e-5


def test_prepare_then_finish_is_run(pipeline, cloud):
    options = pipeline.options()
    prepared = pipeline.prepare(cloud)
    a, b = pipeline.finish(prepared, options), pipeline.run(cloud, options)
    np.testing.assert_array_equal(a.detections.boxes, b.detections.boxes)
    np.testing.assert_array_equal(a.detections.scores, b.detections.scores)
    assert a.timings_ms["voxelize"] == prepared.voxelize_ms
    assert a.timings_ms["total"] >= sum(a.timings_ms[s] for s in ("voxelize", "vfe", "3dnet"))


def test_same_cloud_same_boxes_in_any_order(pipeline, cloud):
    a = pipeline.detect(cloud).detections
    b = pipeline.detect(cloud[np.random.default_rng(0).permutation(len(cloud))]).detections
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.scores, b.scores)


@pytest.mark.parametrize("kind", ["empty", "all_nan", "out_of_range"])
def test_clouds_without_voxels_give_no_boxes(pipeline, cloud, kind):
    pts = {"empty": np.zeros((0, 4), np.float32),
           "all_nan": np.full((100, 4), np.nan, np.float32),
           "out_of_range": cloud + np.array([500, 0, 0, 0], np.float32)}[kind]
    r = pipeline.detect(pts)
    assert len(r.detections) == 0 and len(r.voxels.coords) == 0
    assert r.timings_ms["vfe"] == r.timings_ms["3dnet"] == 0.0
    assert r.voxels.points_nonfinite == (100 if kind == "all_nan" else 0)


def test_one_voxel_and_the_cap(pipeline):
    one = pipeline.detect(np.array([[10.0, 0.0, -1.0, 0.5]], np.float32))
    assert len(one.voxels.coords) == 1 and one.timings_ms["3dnet"] > 0
    rng = np.random.default_rng(0)
    dense = np.c_[rng.uniform([0, -40, -3], [70.4, 40, 1], (400_000, 3)),
                  rng.uniform(0, 1, 400_000)].astype(np.float32)
    r = pipeline.detect(dense)
    assert len(r.voxels.coords) == pipeline.config.max_voxels
    assert np.isfinite(r.detections.boxes).all()


def test_predict_command_writes_what_the_pipeline_detects(tmp_path, kitti_root, pipeline):
    split = tmp_path / "three.txt"
    split.write_text("\n".join(SAMPLE_IDS) + "\n")
    out = tmp_path / "pred"
    assert main(["predict", "--data", str(kitti_root), "--split", str(split), "--out", str(out),
                 "--provider", "cpu", "--score-threshold", "0.3"]) == 0
    for fid in SAMPLE_IDS:
        written = kitti.read_labels(out / f"{fid}.txt")
        paths = kitti.FramePaths(kitti_root, fid)
        det = pipeline.detect(kitti.read_velodyne(paths.velodyne), score_threshold=0.3).detections
        want = detections_to_labels(det, pipeline.config, kitti.read_calib(paths.calib),
                                    paths.image_size())
        assert len(written) == len(want) > 0
        np.testing.assert_allclose(written.location, want.location, atol=0.01)
        np.testing.assert_allclose(written.score, want.score, atol=1e-4)
    assert main(["predict", "--data", str(kitti_root), "--split", "nope", "--out",
                 str(tmp_path / "x")]) == 2


def test_auto_tries_every_available_runtime_in_order():
    b = load_bundle()
    assert runtime_candidates("auto", "auto", b, [CUDA, OV, CPU]) == [
        ("cuda", "fp16"), ("openvino", "bf16"), ("cpu", "fp32")]
    # bf16 asked for: only OpenVINO can, the others are left out rather than failing
    assert runtime_candidates("auto", "bf16", b, [CUDA, OV, CPU]) == [("openvino", "bf16")]
    with pytest.raises(RuntimeUnavailable, match="bf16 runs on the OpenVINO EP only"):
        runtime_candidates("auto", "bf16", b, [CUDA, CPU])


def test_auto_falls_back_when_a_listed_provider_cannot_run(monkeypatch):
    """onnxruntime-gpu lists CUDA even on a machine without a GPU; auto must still serve."""
    import onnxruntime as ort

    monkeypatch.setattr(ort, "get_available_providers", lambda: [CUDA, CPU])
    p = Pipeline(provider="auto")
    assert (p.provider, p.precision) == ("cpu", "fp32")
    with pytest.raises(RuntimeUnavailable):
        Pipeline(provider="cuda")
