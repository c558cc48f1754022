"""PyTorch -> the two ONNX graphs the service runs.

    vfe.onnx    points (P, 7) float32, voxel_of (P,) int64, num_points (N,) int32
                ->  features (N, C) float32
    3dnet.onnx  features (N, C) float32, coords (N, 3) int32 (z, y, x) -> head (1, A*(8+K+D), H', W')
    3dnet.openvino.onnx   the same function, for the OpenVINO runtime (its sparse front below)

N is a dynamic axis. The scatter into the bird's-eye view happens inside 3dnet.onnx, and in a
form that never builds the dense C*D x H x W grid at all: the first convolution is computed
from the voxels (`_sparse_first_conv`), which is exact and several times cheaper than filling
and convolving a grid that is 99.8 % zeros. No dense grid crosses from the host to a device and
no zero grid is folded into the model file (as exporting `torch.zeros` + `index_put` would:
a 90 MB constant for `fast`). The rest of the CNN is exported by torch, BatchNorm folded.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper

from yolo3d.model.config import Config
from yolo3d.model.networks import Yolo3D

OPSET = 18  # ScatterND 'add' (16+) and 'max' (18), Split's num_outputs (18)


def _folded(layer) -> tuple[np.ndarray, np.ndarray]:
    """A MaskedLinearBN in eval mode -> (W (in, out), b (out,)): BatchNorm folded into the
    linear map, so the layer is relu(x @ W + b)."""
    bn = layer.bn
    scale = (bn.weight / torch.sqrt(bn.running_var + bn.eps)).detach().numpy()
    w = layer.linear.weight.detach().numpy().T * scale[None, :]
    b = (bn.bias - bn.running_mean * bn.weight / torch.sqrt(bn.running_var + bn.eps))
    return w.astype(np.float32), b.detach().numpy().astype(np.float32)


def export_vfe(model: Yolo3D, path: Path) -> None:
    """The FLN as vfe.onnx: the real points (P, 7), each one's voxel (P,) int64 and num_points
    (N,) int32 (only its length is read: the voxels) -> features (N, C).

    The voxelizer hands over the points that got a slot, not the padded (N, T, 7) tensor, so
    no op runs over empty slots or first has to find the real ones (on a KITTI frame about 4
    of `fast`'s 16 slots are real). A layer is one Gemm over the points,
    relu(x @ W_x + (pooled @ W_p + b)[voxel]): BatchNorm folded into W and b, the concatenation
    [point, pooled] never built ([x, p] @ W = x @ W_x + p @ W_p, the second term once per voxel
    and gathered back to its points as the Gemm's C, so no separate Add runs over the points).
    Each max over a voxel's points is a ScatterND with reduction 'max' (whole rows) into a zero
    (N, width) map (the values are ReLU outputs, >= 0, and every voxel has a point).
    onnxruntime's CPU kernel for it is about 5x faster than ScatterElements' (element by
    element); OpenVINO's ONNX reader refuses it, so the OpenVINO runtime runs this graph on
    onnxruntime's CPU EP (server/pipeline.py; docs/performance.md measures both).

    The last layer's output is wanted only as its max over each voxel, and adding a
    per-voxel constant and ReLU both preserve order, so max_p relu(x_p @ W_x + c_v) =
    relu(max_p (x_p @ W_x) + c_v), exactly in floating point too (rounding is monotone): its
    max is taken over x @ W_x alone (into a -inf map) and c_v is added per voxel, which spares
    the gather of c_v back to the points and an Add over them."""
    cfg = model.config
    fln = model.fln.eval()
    inits = [helper.make_tensor("axis1", TensorProto.INT64, [1], [1])]
    nodes = [
        helper.make_node("Unsqueeze", ["voxel_of", "axis1"], ["voxel_col"]),  # (P, 1)
        helper.make_node("Shape", ["num_points"], ["n1"]),  # [N]
    ]

    def weights(name: str, layer, pooled: bool) -> tuple[str, str, str | None]:
        """The layer's folded (W_x, b, W_p) as initializers; W_p None for a layer whose input
        is the point alone (pooled False: the first)."""
        w, b = _folded(layer)
        if not pooled:
            inits.extend([onnx.numpy_helper.from_array(w, f"{name}_wx"),
                          onnx.numpy_helper.from_array(b, f"{name}_b")])
            return f"{name}_wx", f"{name}_b", None
        k = w.shape[0] // 2  # input = [point half, pooled half], equal widths
        inits.extend([onnx.numpy_helper.from_array(w[:k], f"{name}_wx"),
                      onnx.numpy_helper.from_array(w[k:], f"{name}_wp"),
                      onnx.numpy_helper.from_array(b, f"{name}_b")])
        return f"{name}_wx", f"{name}_b", f"{name}_wp"

    def linear(name: str, x: str, layer, pooled: str | None) -> str:
        """relu(x @ W_x + b) over the points, (P, in) -> (P, out); with pooled (N, in2), b is
        pooled @ W_p + b of the point's voxel."""
        wx, b, wp = weights(name, layer, pooled is not None)
        if wp is not None:
            nodes.extend([
                helper.make_node("Gemm", [pooled, wp, b], [f"{name}_vox"]),  # (N, out)
                helper.make_node("Gather", [f"{name}_vox", "voxel_of"], [f"{name}_back"], axis=0),
            ])
            b = f"{name}_back"
        nodes.extend([helper.make_node("Gemm", [x, wx, b], [f"{name}_pre"]),
                      helper.make_node("Relu", [f"{name}_pre"], [f"{name}_out"])])
        return f"{name}_out"

    def max_per_voxel(name: str, x: str, width: int, out: str, start: float = 0.0) -> str:
        """x (P, width) -> out (N, width), the max over each voxel's points, reduced into a map
        filled with `start` (0 for ReLU outputs, -inf otherwise)."""
        inits.append(helper.make_tensor(f"{name}_width", TensorProto.INT64, [1], [width]))
        nodes.extend([
            helper.make_node("Concat", ["n1", f"{name}_width"], [f"{name}_shape"], axis=0),
            helper.make_node("ConstantOfShape", [f"{name}_shape"], [f"{name}_start"],
                             value=helper.make_tensor("start", TensorProto.FLOAT, [1], [start])),
            helper.make_node("ScatterND", [f"{name}_start", "voxel_col", x], [out],
                             reduction="max"),
        ])
        return out

    x, pooled = "points", None
    for i, vfe in enumerate(fln.vfes):
        x = linear(f"vfe{i}", x, vfe.fc, pooled)
        pooled = max_per_voxel(f"vfe{i}", x, vfe.fc.linear.out_features, f"vfe{i}_max")
    wx, b, wp = weights("fc", fln.fc, pooled=True)
    nodes.extend([
        helper.make_node("MatMul", [x, wx], ["fc_point"]),  # (P, C)
        helper.make_node("Gemm", [pooled, wp, b], ["fc_vox"]),  # (N, C)
    ])
    max_per_voxel("fc", "fc_point", cfg.fln_out, "fc_max", start=float("-inf"))
    nodes.extend([helper.make_node("Add", ["fc_max", "fc_vox"], ["fc_pre"]),
                  helper.make_node("Relu", ["fc_pre"], ["features"])])
    for i, node in enumerate(nodes):
        node.name = f"vfe/{i:02d}_{node.op_type}"
    graph = helper.make_graph(
        nodes, "vfe",
        [helper.make_tensor_value_info("points", TensorProto.FLOAT, ["P", cfg.point_features]),
         helper.make_tensor_value_info("voxel_of", TensorProto.INT64, ["P"]),
         helper.make_tensor_value_info("num_points", TensorProto.INT32, ["N"])],
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", cfg.fln_out])],
        inits)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = 8
    onnx.save(m, str(path))


FRONTS = ("gather", "scatter")


def _sparse_first_conv(net: onnx.ModelProto, config: Config,
                       front: str = "gather") -> onnx.ModelProto:
    """The exported CNN (input grid (1, C*D, H, W)) -> the same function of features (N, C) and
    coords (N, 3) int32 (z, y, x), its first convolution computed from the voxels alone.

    The grid is zero but where a voxel sits, so the first (k x k, stride 1, 'same') convolution
    is the sum of each voxel's contribution: its C features meet the weights of its own
    channels c*D + z, giving a k x k x F patch around its cell. In ONNX: the voxels of each
    (y, x) column are stacked into one row of C*D channels, and one MatMul with the weights
    rearranged to (C*D, k*k*F) gives every column's patch. The same numbers as the dense
    convolution (up to float summation order) at a fraction of the cost: the C*D x H x W grid
    (90 MB for `fast`, 720 MB for `paper`) is never built or zero-filled, and M x C*D x k*k*F
    multiplies replace H x W x C*D x k*k*F. The patches then meet in the output in one of two
    ways, the same function with different costs on different runtimes:

    - front "gather" (3dnet.onnx): every output cell that a column reaches (the columns'
      occupancy dilated by the kernel: NonZero of a MaxPool) gathers its k*k taps' patch rows
      from a map of which column sits on each cell, sums them, and one scatter writes the
      sums into the bias-filled (H, W, F) map. onnxruntime's CPU EP runs it ~6 ms faster for
      `fast` than the other (docs/performance.md): its ScatterND copies its whole input, and
      this front scatters into the big map once, not k*k times.
    - front "scatter" (3dnet.openvino.onnx): one scatter per tap into a zero (H + 2p, W + 2p,
      F) map (within a tap distinct columns reach distinct places: read, add, write), cropped.
      OpenVINO runs this one ~3 ms faster than the gathers, whose NonZero makes its shapes
      data-dependent."""
    if front not in FRONTS:
        raise ValueError(f"front must be one of {FRONTS}, got {front!r}")
    g = net.graph
    first = [n for n in g.node if "grid" in n.input]
    if len(first) != 1 or first[0].op_type != "Conv":
        raise ValueError("expected the grid to feed exactly one Conv")
    conv = first[0]
    attrs = {a.name: helper.get_attribute_value(a) for a in conv.attribute}
    inits = {t.name: t for t in g.initializer}
    weight = onnx.numpy_helper.to_array(inits[conv.input[1]]).astype(np.float32)  # (F, CD, k, k)
    f, cd, k, _ = weight.shape
    p = k // 2
    if (attrs.get("strides", [1, 1]) != [1, 1] or attrs.get("dilations", [1, 1]) != [1, 1]
            or attrs.get("group", 1) != 1 or attrs.get("pads", [0] * 4) != [p] * 4 or k % 2 == 0):
        raise ValueError(f"the first conv must be odd-sized, stride 1, 'same': got {attrs}")
    bias = (onnx.numpy_helper.to_array(inits[conv.input[2]]).astype(np.float32)
            if len(conv.input) > 2 else np.zeros(f, np.float32))
    w, h, d = config.grid_size
    c = config.fln_out
    assert cd == c * d
    # A voxel at (y, x) reaches output (y - ky + p, x - kx + p) through tap (ky, kx).
    taps = [(ky, kx) for ky in range(k) for kx in range(k)]
    # rows: BEV channel c*D + z (the grid's layout) reordered to z*C + c (the stack's)
    wmat = np.stack([weight[:, :, ky, kx].T for ky, kx in taps], axis=1).reshape(c, d, k * k * f)
    wmat = wmat.transpose(1, 0, 2).reshape(cd, k * k * f)
    out = conv.output[0]
    nodes = [
        helper.make_node("Cast", ["coords"], ["coords64"], to=TensorProto.INT64),
        helper.make_node("Split", ["coords64"], ["z2", "y2", "x2"], axis=1, num_outputs=3),
        # The voxels of one (y, x) column, at different heights, share their patches' targets:
        # sum them per column first, so every later scatter writes each place once (threads
        # split a scatter's updates, and two updates of one place would race).
        helper.make_node("Mul", ["y2", "width"], ["row_start"]),
        helper.make_node("Add", ["row_start", "x2"], ["col2"]),
        helper.make_node("Reshape", ["col2", "flat"], ["col"]),  # (N,)
        # Number the columns without sorting: every voxel writes its index into a map of
        # the H*W cells (the largest index wins, a defined reduction); the winner of each
        # column is its representative, and representatives are numbered in order.
        helper.make_node("Shape", ["col"], ["n1"]),
        helper.make_node("Squeeze", ["n1"], ["n"]),
        helper.make_node("Range", ["zero_i", "n", "one_s"], ["ids"]),  # (N,) 0..N-1
        helper.make_node("ConstantOfShape", ["cells"], ["owner0"],
                         value=helper.make_tensor("minus1", TensorProto.INT64, [1], [-1])),
        helper.make_node("ScatterElements", ["owner0", "col", "ids"], ["owner"], axis=0,
                         reduction="max"),  # (H*W,)
        helper.make_node("Gather", ["owner", "col"], ["rep"], axis=0),  # (N,)
        helper.make_node("Equal", ["rep", "ids"], ["is_rep"]),
        helper.make_node("Cast", ["is_rep"], ["is_rep_i"], to=TensorProto.INT64),
        helper.make_node("CumSum", ["is_rep_i", "zero_i"], ["rank1"]),
        helper.make_node("Sub", ["rank1", "one_s"], ["rank"]),
        helper.make_node("Gather", ["rank", "rep"], ["column_of"], axis=0),  # (N,) in 0..M-1
    ]
    if front == "gather":
        nodes += [
            # Each column's cell, flat in the grid (y * W + x) and in the grid padded by p on every
            # side ((y + p) * (W + 2p) + x + p), in rank order (Compress keeps the voxels' order).
            helper.make_node("Compress", ["col", "is_rep"], ["col_cell"], axis=0),  # (M,)
            helper.make_node("Add", ["y2", "p_s"], ["y_pad"]),
            helper.make_node("Mul", ["y_pad", "padded_width"], ["row_pad"]),
            helper.make_node("Add", ["row_pad", "x2"], ["cell_pad2"]),
            helper.make_node("Add", ["cell_pad2", "p_s"], ["cell_pad1"]),
            helper.make_node("Reshape", ["cell_pad1", "flat"], ["cell_pad"]),  # (N,)
            helper.make_node("Compress", ["cell_pad", "is_rep"], ["col_cell_pad"], axis=0),  # (M,)
            helper.make_node("Shape", ["col_cell"], ["m"]),  # (1,): M columns
            helper.make_node("Squeeze", ["m"], ["m_s"]),
            helper.make_node("Add", ["m", "one_1"], ["m_plus"]),
            # The stack has a row M more than the columns, all zero: where a cell has no column,
            # its tap reads that row (patches of zeros, adding exactly nothing).
            helper.make_node("Concat", ["m_plus", "d_c"], ["stack_shape"], axis=0),
            helper.make_node("ConstantOfShape", ["stack_shape"], ["stack0"],
                             value=helper.make_tensor("zero", TensorProto.FLOAT, [1], [0.0])),
            # a voxel's C features go to (its column, its height): no two voxels share a place,
            # so no reduction is needed, and each update is a whole C-vector
            helper.make_node("Unsqueeze", ["column_of", "axis1"], ["row2"]),  # (N, 1)
            helper.make_node("Concat", ["row2", "z2"], ["where"], axis=1),  # (N, 2)
            helper.make_node("ScatterND", ["stack0", "where", "features"], ["stack3"]),  # (M+1, D, C)
            helper.make_node("Reshape", ["stack3", "m_by_dc"], ["stack"]),  # (M+1, D*C): z*C + c
            helper.make_node("MatMul", ["stack", "w_taps"], ["patches2d"]),  # (M+1, k*k*F)
            # row j * k*k + t: column j's patch through tap t
            helper.make_node("Reshape", ["patches2d", "rows_by_f"], ["patch_rows"]),  # ((M+1)k*k, F)
            # Which column sits on each cell of the padded grid (M: none).
            helper.make_node("Expand", ["m_s", "padded_cells"], ["column_map0"]),
            helper.make_node("Range", ["zero_i", "m_s", "one_s"], ["column_ids"]),  # (M,)
            helper.make_node("Unsqueeze", ["col_cell_pad", "axis1"], ["col_cell_pad2"]),
            helper.make_node("ScatterND", ["column_map0", "col_cell_pad2", "column_ids"],
                             ["column_map"]),  # ((H + 2p) * (W + 2p),)
            # The output cells a column reaches: its occupancy dilated by the kernel, in order.
            helper.make_node("ConstantOfShape", ["m"], ["ones_m"],
                             value=helper.make_tensor("one", TensorProto.FLOAT, [1], [1.0])),
            helper.make_node("Unsqueeze", ["col_cell", "axis1"], ["col_cell2"]),
            helper.make_node("ConstantOfShape", ["cells"], ["occupied0"],
                             value=helper.make_tensor("zero", TensorProto.FLOAT, [1], [0.0])),
            helper.make_node("ScatterND", ["occupied0", "col_cell2", "ones_m"], ["occupied1"]),
            helper.make_node("Reshape", ["occupied1", "grid_nchw"], ["occupied"]),  # (1, 1, H, W)
            helper.make_node("MaxPool", ["occupied"], ["reached"], kernel_shape=[k, k],
                             pads=[p] * 4, strides=[1, 1]),
            helper.make_node("Reshape", ["reached", "flat"], ["reached1"]),
            helper.make_node("NonZero", ["reached1"], ["out_cell2"]),  # (1, K): y * W + x
            helper.make_node("Reshape", ["out_cell2", "flat"], ["out_cell"]),  # (K,)
            # the output cell (y, x) in the padded grid's numbering, less p on both axes
            helper.make_node("Div", ["out_cell", "width_s"], ["out_y"]),
            helper.make_node("Mul", ["out_y", "two_p"], ["out_shift"]),
            helper.make_node("Add", ["out_cell", "out_shift"], ["out_base"]),  # (K,)
            # bias first: every cell holds it, and a reached one bias + its taps' sum
            helper.make_node("Expand", ["first_bias_row", "cells_by_f"], ["conv_map0"]),  # (H*W, F)
        ]
        # Through tap (ky, kx) the output cell (y, x) reads the column on (y + ky - p, x + kx - p),
        # which is padded cell out_base + ky * (W + 2p) + kx. The taps are summed in this order
        # for every cell: the values are the dense convolution's up to float summation order.
        for t, (ky, kx) in enumerate(taps):
            nodes += [
                helper.make_node("Add", ["out_base", f"tap_{t}"], [f"reads_{t}"]),
                helper.make_node("Gather", ["column_map", f"reads_{t}"], [f"column_{t}"], axis=0),
                helper.make_node("Mul", [f"column_{t}", "kk_s"], [f"column_row_{t}"]),
                helper.make_node("Add", [f"column_row_{t}", f"t_{t}"], [f"row_{t}"]),
                helper.make_node("Gather", ["patch_rows", f"row_{t}"], [f"part_{t}"], axis=0),  # (K, F)
            ]
        nodes += [
            helper.make_node("Sum", [f"part_{t}" for t in range(len(taps))], ["summed"]),  # (K, F)
            helper.make_node("Add", ["summed", "first_bias_row"], ["biased"]),
            helper.make_node("Unsqueeze", ["out_cell", "axis1"], ["out_cell_2"]),
            helper.make_node("ScatterND", ["conv_map0", "out_cell_2", "biased"], ["conv_map"]),
            helper.make_node("Reshape", ["conv_map", "hwf"], ["conv_hwf"]),
            helper.make_node("Transpose", ["conv_hwf"], ["chw"], perm=[2, 0, 1]),  # (F, H, W)
            helper.make_node("Unsqueeze", ["chw", "axis0"], [out]),
        ]
        new_inits = [
            helper.make_tensor("width", TensorProto.INT64, [1, 1], [w]),
            helper.make_tensor("width_s", TensorProto.INT64, [], [w]),
            helper.make_tensor("padded_width", TensorProto.INT64, [1, 1], [w + 2 * p]),
            helper.make_tensor("p_s", TensorProto.INT64, [], [p]),
            helper.make_tensor("two_p", TensorProto.INT64, [], [2 * p]),
            helper.make_tensor("kk_s", TensorProto.INT64, [], [k * k]),
            helper.make_tensor("zero_i", TensorProto.INT64, [], [0]),
            helper.make_tensor("one_s", TensorProto.INT64, [], [1]),
            helper.make_tensor("zero_1", TensorProto.INT64, [1], [0]),
            helper.make_tensor("one_1", TensorProto.INT64, [1], [1]),
            helper.make_tensor("cells", TensorProto.INT64, [1], [h * w]),
            helper.make_tensor("padded_cells", TensorProto.INT64, [1], [(h + 2 * p) * (w + 2 * p)]),
            helper.make_tensor("flat", TensorProto.INT64, [1], [-1]),
            helper.make_tensor("d_c", TensorProto.INT64, [2], [d, c]),
            helper.make_tensor("m_by_dc", TensorProto.INT64, [2], [-1, cd]),
            helper.make_tensor("rows_by_f", TensorProto.INT64, [2], [-1, f]),
            helper.make_tensor("grid_nchw", TensorProto.INT64, [4], [1, 1, h, w]),
            helper.make_tensor("cells_by_f", TensorProto.INT64, [2], [h * w, f]),
            helper.make_tensor("hwf", TensorProto.INT64, [3], [h, w, f]),
            helper.make_tensor("axis0", TensorProto.INT64, [1], [0]),
            helper.make_tensor("axis1", TensorProto.INT64, [1], [1]),
            onnx.numpy_helper.from_array(wmat.astype(np.float32), "w_taps"),
            onnx.numpy_helper.from_array(bias.reshape(1, f), "first_bias_row"),
        ]
        for t, (ky, kx) in enumerate(taps):
            new_inits += [helper.make_tensor(f"tap_{t}", TensorProto.INT64, [], [ky * (w + 2 * p) + kx]),
                          helper.make_tensor(f"t_{t}", TensorProto.INT64, [], [t])]
    else:
        nodes += [
            helper.make_node("Concat", ["y2", "x2"], ["yx"], axis=1),  # (N, 2)
            helper.make_node("Compress", ["yx", "is_rep"], ["col_yx"], axis=0),  # (M, 2)
            helper.make_node("Shape", ["col_yx"], ["m2"]),
            helper.make_node("Slice", ["m2", "zero_1", "one_1"], ["m"]),  # (1,): M columns
            helper.make_node("Concat", ["m", "d_c"], ["stack_shape"], axis=0),
            helper.make_node("ConstantOfShape", ["stack_shape"], ["stack0"],
                             value=helper.make_tensor("zero", TensorProto.FLOAT, [1], [0.0])),
            # a voxel's C features go to (its column, its height): no two voxels share a place,
            # so no reduction is needed, and each update is a whole C-vector
            helper.make_node("Unsqueeze", ["column_of", "axis1"], ["row2"]),  # (N, 1)
            helper.make_node("Concat", ["row2", "z2"], ["where"], axis=1),  # (N, 2)
            helper.make_node("ScatterND", ["stack0", "where", "features"], ["stack3"]),  # (M, D, C)
            helper.make_node("Reshape", ["stack3", "m_by_dc"], ["stack"]),  # (M, D*C): z*C + c
            helper.make_node("MatMul", ["stack", "w_taps"], ["patches2d"]),  # (M, k*k*F)
            helper.make_node("Reshape", ["patches2d", "m_by_kk_by_f"], ["patches"]),  # (M, k*k, F)
            helper.make_node("ConstantOfShape", ["padded_shape"], ["summed_0"],
                             value=helper.make_tensor("zero", TensorProto.FLOAT, [1], [0.0])),
        ]
        for t, (ky, kx) in enumerate(taps):
            # One scatter per tap: within a tap, distinct columns reach distinct places, so
            # "add into" is a plain read (GatherND), add and write (ScatterND without reduction),
            # which every runtime implements (OpenVINO has no ScatterND 'add').
            nodes += [
                helper.make_node("Add", ["col_yx", f"tap_{t}"], [f"where_{t}"]),  # (M, 2)
                helper.make_node("Gather", ["patches", f"t_{t}"], [f"patch_{t}"], axis=1),  # (M, F)
                helper.make_node("GatherND", [f"summed_{t}", f"where_{t}"], [f"before_{t}"]),
                helper.make_node("Add", [f"before_{t}", f"patch_{t}"], [f"after_{t}"]),
                helper.make_node("ScatterND", [f"summed_{t}", f"where_{t}", f"after_{t}"],
                                 [f"summed_{t + 1}"]),
            ]
        nodes += [
            helper.make_node("Slice", [f"summed_{len(taps)}", "crop_start", "crop_end", "crop_axes"],
                             ["cropped"]),
            helper.make_node("Transpose", ["cropped"], ["chw"], perm=[2, 0, 1]),  # (F, H, W)
            helper.make_node("Unsqueeze", ["chw", "axis0"], ["nchw"]),
            helper.make_node("Add", ["nchw", "first_bias"], [out]),
        ]
        new_inits = [
            helper.make_tensor("width", TensorProto.INT64, [1, 1], [w]),
            helper.make_tensor("zero_i", TensorProto.INT64, [], [0]),
            helper.make_tensor("one_s", TensorProto.INT64, [], [1]),
            helper.make_tensor("zero_1", TensorProto.INT64, [1], [0]),
            helper.make_tensor("one_1", TensorProto.INT64, [1], [1]),
            helper.make_tensor("cells", TensorProto.INT64, [1], [h * w]),
            helper.make_tensor("flat", TensorProto.INT64, [1], [-1]),
            helper.make_tensor("d_c", TensorProto.INT64, [2], [d, c]),
            helper.make_tensor("m_by_dc", TensorProto.INT64, [2], [-1, cd]),
            helper.make_tensor("axis0", TensorProto.INT64, [1], [0]),
            helper.make_tensor("axis1", TensorProto.INT64, [1], [1]),
            onnx.numpy_helper.from_array(wmat.astype(np.float32), "w_taps"),
            helper.make_tensor("m_by_kk_by_f", TensorProto.INT64, [3], [-1, k * k, f]),
            helper.make_tensor("padded_shape", TensorProto.INT64, [3], [h + 2 * p, w + 2 * p, f]),
            helper.make_tensor("crop_start", TensorProto.INT64, [2], [p, p]),
            helper.make_tensor("crop_end", TensorProto.INT64, [2], [p + h, p + w]),
            helper.make_tensor("crop_axes", TensorProto.INT64, [2], [0, 1]),
            onnx.numpy_helper.from_array(bias.reshape(1, f, 1, 1), "first_bias"),
        ]
        for t, (ky, kx) in enumerate(taps):
            new_inits += [onnx.numpy_helper.from_array(np.array([[2 * p - ky, 2 * p - kx]], np.int64),
                                                       f"tap_{t}"),
                          helper.make_tensor(f"t_{t}", TensorProto.INT64, [], [t])]
    for i, node in enumerate(nodes):  # named, so that profiles show what the front costs
        node.name = f"sparse_front/{i:02d}_{node.op_type}"
    body = [n for n in g.node if n is not conv]
    used = {name for n in body for name in n.input}
    kept_inits = [t for t in g.initializer if t.name in used]
    graph = helper.make_graph(
        nodes + body, g.name,
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", c]),
         helper.make_tensor_value_info("coords", TensorProto.INT32, ["N", 3])],
        list(g.output), kept_inits + new_inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = net.ir_version
    return model


def export_3dnet(model: Yolo3D, path: Path, front: str = "gather") -> None:
    """3DNet as one ONNX graph taking the voxels' features and coords, with the sparse front
    `front` (see _sparse_first_conv)."""
    import io

    cfg = model.config
    w, h, _ = cfg.grid_size
    buffer = io.BytesIO()
    grid = torch.zeros(1, cfg.bev_channels, h, w)
    torch.onnx.export(model.net.eval(), (grid,), buffer, opset_version=OPSET,
                      input_names=["grid"], output_names=["head"], dynamo=False)
    onnx.save(_sparse_first_conv(onnx.load_from_string(buffer.getvalue()), cfg, front), str(path))


class ExportedGraphs(NamedTuple):
    """The files export_graphs wrote."""

    vfe: Path
    net: Path  # 3dnet.onnx, the gather front: every runtime but OpenVINO runs it
    net_openvino: Path  # 3dnet.openvino.onnx, the same function with the scatter front


def export_graphs(model: Yolo3D, out_dir: Path) -> ExportedGraphs:
    """Write vfe.onnx, 3dnet.onnx and 3dnet.openvino.onnx into out_dir, check them fully."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    files = ExportedGraphs(out_dir / "vfe.onnx", out_dir / "3dnet.onnx",
                           out_dir / "3dnet.openvino.onnx")
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript exporter is deprecated since torch 2.9 but is the one that exports
        # these graphs with a dynamic N; its notice would bury the command's own output.
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        export_vfe(model, files.vfe)
        export_3dnet(model, files.net, "gather")
        export_3dnet(model, files.net_openvino, "scatter")
    for p in files:
        onnx.checker.check_model(str(p), full_check=True)
    return files
