"""The bundle `yolo3d export` writes: self-describing, exactly the trained model, and what the
service's pipeline runs gives the detections PyTorch gives."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import onnx
import pytest
import torch

from tests.conftest import REPO, SAMPLE_IDS
from yolo3d.cli import main
from yolo3d.export.bundle import export_bundle
from yolo3d.model import kitti
from yolo3d.model.checkpoint import load_checkpoint, model_from_checkpoint
from yolo3d.model.coding import make_anchors
from yolo3d.model.config import Config
from yolo3d.model.predict import predict_points
from yolo3d.server.bundle import load_bundle, sha256
from yolo3d.server.pipeline import Pipeline

CHECKPOINT = REPO / "checkpoints" / "fast_synth_1h.pt"


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory, kitti_root):
    out = tmp_path_factory.mktemp("bundle") / "fast-test"
    export_bundle(CHECKPOINT, out, precisions=("fp32", "fp16", "int8"),
                  calibration_data=kitti_root)
    return out


@pytest.fixture(scope="module")
def clouds(kitti_root):
    return [kitti.read_velodyne(kitti.FramePaths(kitti_root, f).velodyne) for f in SAMPLE_IDS]


def test_manifest_describes_the_model(bundle_dir):
    manifest = json.loads((bundle_dir / "model.json").read_text())
    state = load_checkpoint(CHECKPOINT)
    assert manifest["name"] == "fast-test" and manifest["preset"] == "fast"
    assert Config.from_dict(manifest["config"]) == Config.from_dict(state["config"])
    cfg = manifest["config"]
    for key in ("x_range", "voxel_size", "max_points_per_voxel", "max_voxels", "classes",
                "anchors", "score_threshold", "nms_iou"):
        assert key in cfg
    contract = manifest["input"]
    assert contract["point_dims"] == 4 and contract["reflectance_range"] == [0.0, 1.0]
    assert "x forward" in contract["frame"] and contract["sensor_height_m"] == 1.73
    assert manifest["versions"]["torch"] == str(torch.__version__)
    assert manifest["versions"]["onnx"] == onnx.__version__ and manifest["versions"]["opset"] >= 17
    assert manifest["training"]["epochs"] == state["epoch"]
    assert manifest["training"]["validation"]["ap"]["3d_R40_moderate"] == pytest.approx(
        state["history"][-1]["3d_R40_moderate"], abs=1e-4)
    assert manifest["checkpoint_sha256"] == sha256(CHECKPOINT)
    for precision, graphs in manifest["graphs"].items():
        for graph, entry in graphs.items():
            assert sha256(bundle_dir / entry["file"]) == entry["sha256"]


def test_every_graph_carries_the_config(bundle_dir):
    manifest = json.loads((bundle_dir / "model.json").read_text())
    files = {e["file"]: (g, p) for p, gs in manifest["graphs"].items() for g, e in gs.items()}
    assert set(files) == {"vfe.onnx", "3dnet.onnx", "3dnet.openvino.onnx", "vfe.fp16.onnx",
                          "3dnet.fp16.onnx", "3dnet.int8.onnx"}
    assert files["3dnet.openvino.onnx"] == ("3dnet_openvino", "fp32")
    for file, (graph, _) in files.items():
        m = onnx.load(str(bundle_dir / file))
        meta = {p.key: p.value for p in m.metadata_props}
        assert json.loads(meta["yolo3d.config"]) == manifest["config"]
        assert meta["yolo3d.graph"] == {"3dnet_openvino": "3dnet"}.get(graph, graph)
        onnx.checker.check_model(m, full_check=True)
        # one default-domain opset import (two would make onnxruntime's quantiser refuse it)
        assert sum(o.domain in ("", "ai.onnx") for o in m.opset_import) == 1
    # The dense grid is built at run time in every variant, never stored (fast grid: 90 MB).
    assert all((bundle_dir / f).stat().st_size < 3_000_000 for f in files)


def test_served_pipeline_gives_pytorchs_detections(bundle_dir, clouds):
    """Parity after decode and NMS: same count, boxes within 1e-3 m / rad, scores within 1e-4,
    on the real frames, at the serving threshold and at the evaluation threshold."""
    model, config, _ = model_from_checkpoint(CHECKPOINT)
    pipeline = Pipeline(bundle_dir, provider="cpu", precision="fp32")
    anchors = make_anchors(config)
    total = 0
    for pts in clouds:
        for thr in (config.score_threshold, config.eval_score_threshold):
            ref = predict_points(model, pts, anchors, config, torch.device("cpu"), thr)
            got = pipeline.detect(pts, score_threshold=thr).detections
            assert len(got) == len(ref)
            np.testing.assert_array_equal(got.classes, ref.classes)
            np.testing.assert_allclose(got.boxes, ref.boxes, atol=1e-3, rtol=0)
            np.testing.assert_allclose(got.scores, ref.scores, atol=1e-4, rtol=0)
            total += len(got)
    assert total > 30  # the comparison covered real detections, not empty lists


def test_head_parity(bundle_dir, clouds):
    from yolo3d.model.networks import with_batch_index
    from yolo3d.model.voxelize import voxelize

    model, config, _ = model_from_checkpoint(CHECKPOINT)
    pipeline = Pipeline(bundle_dir, provider="cpu", precision="fp32")
    for pts in clouds:
        v = voxelize(pts, config)
        with torch.no_grad():
            ref = model(torch.from_numpy(v.point_features),
                        torch.from_numpy(v.num_points.astype(np.int64)),
                        torch.from_numpy(with_batch_index(v.coords, 0)), 1).numpy()
        out = pipeline.head(pts)
        assert np.linalg.norm(out - ref) / np.linalg.norm(ref) <= 1e-4


def test_direction_bins_are_served_as_pytorch_decodes_them(tmp_path, clouds):
    """A head with direction bins (the shipped weights, two more channels per anchor) exports,
    serves, and turns the boxes it says face the other way: the same detections as PyTorch's,
    and some of them turned by pi from the head without bins."""
    from yolo3d.model.checkpoint import save_checkpoint
    from yolo3d.model.geometry import wrap_angle
    from yolo3d.model.networks import Yolo3D

    plain, config, _ = model_from_checkpoint(CHECKPOINT)
    binned = config.replace(direction_bins=2)
    model = Yolo3D(binned)
    weights = {k: v for k, v in plain.state_dict().items() if not k.startswith("net.head.")}
    assert model.load_state_dict(weights, strict=False).missing_keys == ["net.head.weight",
                                                                         "net.head.bias"]
    a, old, new = config.num_anchors_per_cell, config.anchor_channels, binned.anchor_channels
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name in ("weight", "bias"):
            src = getattr(plain.net.head, name).view(a, old, *getattr(plain.net.head, name).shape[1:])
            dst = getattr(model.net.head, name).view(a, new, *src.shape[2:])
            dst[:, :old] = src
            dst[:, old:] = torch.randn(dst[:, old:].shape, generator=gen) * 0.05
    model.eval()
    ckpt = tmp_path / "binned.pt"
    save_checkpoint(ckpt, model, torch.optim.SGD(model.parameters(), lr=0.0),
                    torch.amp.GradScaler("cpu", enabled=False), binned, 1, 1, -1.0, [], "test")
    export_bundle(ckpt, tmp_path / "bundle", precisions=("fp32",))
    pipeline = Pipeline(tmp_path / "bundle", provider="cpu", precision="fp32")
    anchors = make_anchors(binned)
    thr = config.eval_score_threshold
    turned = kept = 0
    for pts in clouds:
        ref = predict_points(model, pts, anchors, binned, torch.device("cpu"), thr)
        got = pipeline.detect(pts, score_threshold=thr).detections
        assert len(got) == len(ref) > 0
        np.testing.assert_allclose(got.boxes, ref.boxes, atol=1e-3, rtol=0)
        without = predict_points(plain, pts, anchors, config, torch.device("cpu"), thr)
        assert len(without) == len(ref)  # the bins change headings, never scores or boxes
        np.testing.assert_allclose(without.boxes[:, :6], ref.boxes[:, :6], atol=1e-5)
        gap = np.abs(wrap_angle(ref.boxes[:, 6] - without.boxes[:, 6]))
        assert np.all(np.isclose(gap, 0, atol=1e-5) | np.isclose(gap, np.pi, atol=1e-5))
        turned += int(np.isclose(gap, np.pi, atol=1e-5).sum())
        kept += int(np.isclose(gap, 0, atol=1e-5).sum())
    assert turned > 0 and kept > 0


def test_reduced_precision_variants_run(bundle_dir, clouds):
    """fp16 stays close to fp32 (its speed is a GPU matter); int8 runs and keeps the output's
    shape. How good int8's detections are is measured by AP in benchmarks/bench_precision.py."""
    fp32 = Pipeline(bundle_dir, provider="cpu", precision="fp32")
    fp16 = Pipeline(bundle_dir, provider="cpu", precision="fp16")
    int8 = Pipeline(bundle_dir, provider="cpu", precision="int8")
    assert int8.graph_files["vfe"].name == "vfe.onnx"
    assert int8.graph_files["3dnet"].name == "3dnet.int8.onnx"
    for pts in clouds[:1]:
        ref = fp32.head(pts)
        h16 = fp16.head(pts)
        assert h16.dtype == np.float32 and h16.shape == ref.shape
        assert np.linalg.norm(h16 - ref) / np.linalg.norm(ref) < 1e-2
        h8 = int8.head(pts)
        assert h8.shape == ref.shape and np.isfinite(h8).all()
        assert not np.allclose(h8, ref)  # it really is another graph


def test_export_command(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["export", "--checkpoint", str(CHECKPOINT), "--out", str(out),
                 "--precisions", "fp32"]) == 0
    text = capsys.readouterr().out
    bundle = load_bundle(out)
    assert bundle.precisions == ("fp32",) and bundle.hash in text
    # int8 without frames to calibrate on: one clear line, exit 2, nothing written
    assert main(["export", "--checkpoint", str(CHECKPOINT), "--out", str(tmp_path / "c"),
                 "--precisions", "fp32,int8"]) == 2
    assert "calibration" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
    assert main(["export", "--checkpoint", str(tmp_path / "missing.pt"), "--out",
                 str(tmp_path / "d")]) == 2


def test_an_export_over_an_earlier_one_removes_the_graphs_it_no_longer_lists(tmp_path):
    out = tmp_path / "b"
    export_bundle(CHECKPOINT, out, precisions=("fp32", "fp16"))
    # as a format-1 bundle listed its OpenVINO VFE, nested in the fp32 vfe entry
    manifest = json.loads((out / "model.json").read_text())
    manifest["graphs"]["fp32"]["vfe"]["openvino"] = {"file": "vfe.openvino.onnx", "sha256": "0"}
    (out / "model.json").write_text(json.dumps(manifest))
    (out / "vfe.openvino.onnx").write_bytes(b"old graph")
    (out / "NOTES.txt").write_text("the user's own")  # listed by no manifest: kept
    export_bundle(CHECKPOINT, out, precisions=("fp32",))
    left = {p.name for p in out.iterdir()}
    assert left == {"model.json", "vfe.onnx", "3dnet.onnx", "3dnet.openvino.onnx", "NOTES.txt"}
    assert load_bundle(out).precisions == ("fp32",)


def test_export_reads_the_checkpoint_without_the_training_loop(tmp_path):
    """export needs a checkpoint's network and config, not training: it must not load
    yolo3d.model.train.loop (and what that drags in: the dataset, the loss, the evaluation)."""
    code = ("import sys; from pathlib import Path; from yolo3d.export.bundle import export_bundle; "
            f"export_bundle(Path({str(CHECKPOINT)!r}), Path({str(tmp_path / 'b')!r}), "
            "precisions=('fp32',)); print(sorted(m for m in sys.modules if m in "
            "('yolo3d.model.train.loop', 'yolo3d.model.train.dataset', 'yolo3d.model.train.loss')))")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "[]"
    assert (tmp_path / "b" / "model.json").is_file()
