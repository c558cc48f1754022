"""The exported graphs compute what the PyTorch model computes (onnxruntime CPU EP)."""
from __future__ import annotations

import dataclasses

import numpy as np
import onnx
import pytest
import torch

from tests.conftest import SAMPLE_IDS
from yolo3d.export.onnx_export import OPSET, export_graphs
from yolo3d.model import kitti
from yolo3d.model.config import get_config
from yolo3d.model.networks import Yolo3D, with_batch_index
from yolo3d.model.voxelize import voxelize
from yolo3d.server.pipeline import graph_session, vfe_inputs


def _torch_head(model, v):
    coords = with_batch_index(v.coords, 0)
    with torch.no_grad():
        return model(torch.from_numpy(v.point_features),
                     torch.from_numpy(v.num_points.astype(np.int64)),
                     torch.from_numpy(coords), 1).numpy()


@pytest.fixture(scope="module")
def exported(kitti_root, tmp_path_factory):
    cfg = get_config("fast")
    torch.manual_seed(0)
    model = Yolo3D(cfg).train()
    clouds = [kitti.read_velodyne(kitti.FramePaths(kitti_root, f).velodyne) for f in SAMPLE_IDS]
    for pts in clouds:  # train-mode passes move BatchNorm's statistics off their defaults
        _torch_head(model, voxelize(pts, cfg))
    model.eval()
    vfe, net, net_openvino = export_graphs(model, tmp_path_factory.mktemp("bundle"))
    sessions = [graph_session(vfe, "vfe"), graph_session(net, "3dnet"),
                graph_session(net_openvino, "3dnet")]  # OpenVINO's form, here on the CPU EP
    return model, cfg, clouds, (vfe, net, net_openvino), sessions


def _ort_head(sessions, v, net=1):
    """The head through vfe.onnx and 3dnet.onnx (net 2: 3dnet.openvino.onnx)."""
    features = sessions[0].run(None, vfe_inputs(v))[0]
    return sessions[net].run(None, {"features": features, "coords": v.coords})[0]


def test_graphs_are_plain_onnx(exported):
    *_, paths, _ = exported
    for p in paths:
        m = onnx.load(str(p))
        onnx.checker.check_model(m, full_check=True)
        assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) >= OPSET
        assert all(node.domain in ("", "ai.onnx") for node in m.graph.node)  # no custom ops
    # The zero grid is built at run time, not stored: the fast graph stays about 1.3 MB.
    assert all(p.stat().st_size < 3_000_000 for p in paths[1:])
    ops = [[n.op_type for n in onnx.load(str(p)).graph.node] for p in paths[1:]]
    # 3dnet.onnx: the taps gathered for the cells the columns reach, one scatter of their sums;
    # OpenVINO's: one read-add-write scatter per tap (3 x 3 for the fast preset's first conv)
    assert {"NonZero", "MaxPool", "Sum"} <= set(ops[0]) and "GatherND" not in ops[0]
    assert ops[1].count("GatherND") == 9 and "NonZero" not in ops[1]
    assert ops[0].count("ScatterND") == 4 and ops[1].count("ScatterND") == 10


def _reductions(path) -> set[tuple[str, str]]:
    """(op, reduction) of every scatter in a graph."""
    return {(n.op_type, next((onnx.helper.get_attribute_value(a).decode() for a in n.attribute
                              if a.name == "reduction"), "none"))
            for n in onnx.load(str(path)).graph.node if n.op_type.startswith("Scatter")}


def test_the_vfe_takes_its_max_in_row_wise_scatters(exported):
    *_, (vfe, net, net_openvino), _ = exported
    # onnxruntime's CPU EP: row-wise ScatterND max, ~5x faster than ScatterElements' (docs)
    assert _reductions(vfe) == {("ScatterND", "max")}
    for path in (net, net_openvino):  # OpenVINO reads ScatterND without a reduction only
        assert all(r == "none" for op, r in _reductions(path) if op == "ScatterND")
    # nothing in it runs over the padded slots: its inputs are the real points
    inputs = {i.name: i for i in onnx.load(str(vfe)).graph.input}
    assert list(inputs) == ["points", "voxel_of", "num_points"]


def test_the_vfe_graph_computes_the_torch_features(exported):
    model, cfg, clouds, _, sessions = exported
    for pts in clouds:
        v = voxelize(pts, cfg)
        with torch.no_grad():
            ref = model.fln(torch.from_numpy(v.point_features),
                            torch.from_numpy(v.num_points.astype(np.int64))).numpy()
        out = sessions[0].run(None, vfe_inputs(v))[0]
        assert out.shape == ref.shape == (len(v.coords), cfg.fln_out)
        np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("net", [1, 2], ids=["3dnet", "3dnet_openvino"])
def test_head_parity_on_real_frames(exported, net):
    model, cfg, clouds, _, sessions = exported
    for pts in clouds:
        v = voxelize(pts, cfg)
        ref, out = _torch_head(model, v), _ort_head(sessions, v, net)
        assert out.shape == ref.shape == (1, cfg.head_channels, *cfg.output_grid)
        assert np.linalg.norm(out - ref) / np.linalg.norm(ref) <= 1e-4


@pytest.mark.parametrize("net", [1, 2], ids=["3dnet", "3dnet_openvino"])
@pytest.mark.parametrize("n", [0, 1, "cap"])
def test_edge_sizes(exported, n, net):
    model, cfg, clouds, _, sessions = exported
    v = voxelize(clouds[1], cfg)
    if n == "cap":
        # A cloud dense enough to fill every voxel slot the config allows.
        rng = np.random.default_rng(0)
        pts = np.c_[rng.uniform([0, -40, -3], [70.4, 40, 1], (400_000, 3)),
                    rng.uniform(0, 1, 400_000)].astype(np.float32)
        v = voxelize(pts, cfg)
        assert len(v.coords) == cfg.max_voxels
    else:
        p = int(v.num_points[:n].sum())  # the points of the first n voxels
        v = dataclasses.replace(v, points=v.points[:p], voxel_of=v.voxel_of[:p],
                                num_points=v.num_points[:n], coords=v.coords[:n])
    ref = _torch_head(model, v)
    out = _ort_head(sessions, v, net)
    assert out.shape == (1, cfg.head_channels, *cfg.output_grid) and np.isfinite(out).all()
    assert np.allclose(out, ref, rtol=1e-4, atol=1e-4)


def test_a_neck_exports_and_keeps_parity(kitti_root, tmp_path):
    """A 3DNet with an 'up' layer (a transposed conv and a concatenation with the body's
    stride-4 map) exports behind the same sparse front and computes the torch head."""
    cfg = get_config("fast")
    cfg = cfg.replace(net_layers=cfg.net_layers + (("up", 64),))
    torch.manual_seed(1)
    model = Yolo3D(cfg).train()
    clouds = [kitti.read_velodyne(kitti.FramePaths(kitti_root, f).velodyne) for f in SAMPLE_IDS]
    for pts in clouds:
        _torch_head(model, voxelize(pts, cfg))
    model.eval()
    vfe, net, net_openvino = export_graphs(model, tmp_path)
    ops = {n.op_type for n in onnx.load(str(net)).graph.node}
    assert {"ConvTranspose", "Concat"} <= ops
    sessions = [graph_session(vfe, "vfe"), graph_session(net, "3dnet")]
    for pts in clouds:
        v = voxelize(pts, cfg)
        ref, out = _torch_head(model, v), _ort_head(sessions, v)
        assert out.shape == ref.shape == (1, cfg.head_channels, 100, 88)
        assert np.linalg.norm(out - ref) / np.linalg.norm(ref) <= 1e-4
