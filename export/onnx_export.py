"""PyTorch -> the two ONNX graphs the service runs.

    vfe.onnx    voxels (N, T, 7) float32, num_points (N,) int32  ->  features (N, C) float32
    3dnet.onnx  features (N, C) float32, coords (N, 3) int32 (z, y, x)  ->  head (1, A*(8+K), H', W')

N is a dynamic axis. The BEV grid is built inside 3dnet.onnx: ConstantOfShape zeros, one
ScatterND of the N x C feature values straight into their NCHW positions, a Reshape. So no dense
grid ever crosses from the host to a device, the zeros are not folded into the model file (as
exporting `torch.zeros` + `index_put` would do: a 90 MB constant for `fast`), and no transpose
is paid. The CNN after the scatter is exported by torch; the front is written with onnx.helper
and the two are joined with onnx.compose.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper

from model.config import Config
from model.networks import Yolo3D

OPSET = 17


class _VFEGraph(torch.nn.Module):
    def __init__(self, model: Yolo3D):
        super().__init__()
        self.fln = model.fln

    def forward(self, voxels: torch.Tensor, num_points: torch.Tensor) -> torch.Tensor:
        return self.fln(voxels, num_points)


def export_vfe(model: Yolo3D, path: Path) -> None:
    """The FLN as vfe.onnx (eval mode, BatchNorm folded by the exporter)."""
    cfg = model.config
    voxels = torch.zeros(4, cfg.max_points_per_voxel, cfg.point_features)
    num_points = torch.ones(4, dtype=torch.int32)
    torch.onnx.export(_VFEGraph(model).eval(), (voxels, num_points), str(path),
                      opset_version=OPSET, input_names=["voxels", "num_points"],
                      output_names=["features"],
                      dynamic_axes={"voxels": {0: "N"}, "num_points": {0: "N"},
                                    "features": {0: "N"}},
                      dynamo=False)


def _scatter_front(config: Config) -> onnx.ModelProto:
    """features (N, C), coords (N, 3) int32 -> grid (1, C*D, H, W): element (n, c) goes to
    channel c*D + z (the layout of `networks.scatter_to_bev`) at row y, column x."""
    w, h, d = config.grid_size
    c = config.fln_out
    plane = h * w
    nodes = [
        helper.make_node("Cast", ["coords"], ["coords64"], to=TensorProto.INT64),
        # flat NCHW offset of (channel z, y, x): z*H*W + y*W + x, as a dot with (H*W, W, 1)
        helper.make_node("Mul", ["coords64", "strides"], ["scaled"]),
        helper.make_node("ReduceSum", ["scaled", "axis1"], ["base"], keepdims=1),  # (N, 1)
        # feature c of every voxel sits D planes further per c: + c*D*H*W
        helper.make_node("Add", ["base", "channel_offsets"], ["index2d"]),  # (N, C)
        helper.make_node("Reshape", ["index2d", "col"], ["indices"]),  # (N*C, 1)
        helper.make_node("Reshape", ["features", "flat"], ["updates"]),  # (N*C,)
        helper.make_node("ConstantOfShape", ["grid_len"], ["zeros"],
                         value=helper.make_tensor("zero", TensorProto.FLOAT, [1], [0.0])),
        helper.make_node("ScatterND", ["zeros", "indices", "updates"], ["scattered"]),
        helper.make_node("Reshape", ["scattered", "grid_shape"], ["grid"]),
    ]
    inits = [
        helper.make_tensor("strides", TensorProto.INT64, [1, 3], [plane, w, 1]),
        helper.make_tensor("axis1", TensorProto.INT64, [1], [1]),
        helper.make_tensor("channel_offsets", TensorProto.INT64, [1, c],
                           (np.arange(c) * d * plane).tolist()),
        helper.make_tensor("col", TensorProto.INT64, [2], [-1, 1]),
        helper.make_tensor("flat", TensorProto.INT64, [1], [-1]),
        helper.make_tensor("grid_len", TensorProto.INT64, [1], [c * d * plane]),
        helper.make_tensor("grid_shape", TensorProto.INT64, [4], [1, c * d, h, w]),
    ]
    graph = helper.make_graph(
        nodes, "scatter_to_bev",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", c]),
         helper.make_tensor_value_info("coords", TensorProto.INT32, ["N", 3])],
        [helper.make_tensor_value_info("grid", TensorProto.FLOAT, [1, c * d, h, w])],
        inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])


def export_3dnet(model: Yolo3D, path: Path) -> None:
    """The in-graph scatter + 3DNet as 3dnet.onnx."""
    import io

    cfg = model.config
    w, h, _ = cfg.grid_size
    buffer = io.BytesIO()
    grid = torch.zeros(1, cfg.bev_channels, h, w)
    torch.onnx.export(model.net.eval(), (grid,), buffer, opset_version=OPSET,
                      input_names=["grid"], output_names=["head"], dynamo=False)
    net = onnx.load_from_string(buffer.getvalue())
    front = _scatter_front(cfg)
    front.ir_version = net.ir_version
    merged = onnx.compose.merge_models(front, net, io_map=[("grid", "grid")])
    # merge_models lists the default domain once per input model; tools that look for exactly
    # one (onnxruntime's quantiser) refuse a model that names it twice.
    opsets = {o.domain: max(o.version, 0) for o in merged.opset_import}
    for o in merged.opset_import:
        opsets[o.domain] = max(opsets[o.domain], o.version)
    del merged.opset_import[:]
    merged.opset_import.extend(helper.make_opsetid(d, v) for d, v in opsets.items())
    onnx.save(merged, str(path))


def export_graphs(model: Yolo3D, out_dir: Path) -> tuple[Path, Path]:
    """Write vfe.onnx and 3dnet.onnx into out_dir, check them fully; -> their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    vfe, net = out_dir / "vfe.onnx", out_dir / "3dnet.onnx"
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript exporter is deprecated since torch 2.9 but is the one that exports
        # these graphs with a dynamic N; its notice would bury the command's own output.
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        export_vfe(model, vfe)
        export_3dnet(model, net)
    for p in (vfe, net):
        onnx.checker.check_model(str(p), full_check=True)
    return vfe, net
