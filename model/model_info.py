"""Parameters and multiply-accumulates per layer, from the config alone (no torch needed).

The counts match the modules of `model.networks` (a test checks the parameters against torch).
FLN layers run on every point slot of every voxel, so their MACs are given for a full voxel
cap: max_voxels x T slots.
"""
from __future__ import annotations

from dataclasses import dataclass

from yolo3d.model.config import Config


@dataclass(frozen=True)
class Layer:
    name: str
    kind: str
    out_shape: tuple[int, ...]
    params: int
    macs: int


def layer_table(config: Config) -> list[Layer]:
    """Every layer of FLN and 3DNet, in order, with output shape, parameters and MACs."""
    rows: list[Layer] = []
    slots = config.max_voxels * config.max_points_per_voxel
    widths = (config.point_features, *config.vfe_widths)
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:]), 1):
        half = b // 2
        rows.append(Layer(f"vfe{i}", f"VFE({a},{b})", (config.max_voxels, config.max_points_per_voxel, b),
                          a * half + 2 * half, slots * a * half))
    a, c = widths[-1], config.fln_out
    rows.append(Layer("fln_fc", f"FC({a},{c})+maxpool", (config.max_voxels, c), a * c + 2 * c,
                      slots * a * c))
    w, h, _ = config.grid_size
    cin = config.bev_channels
    rows.append(Layer("scatter", "scatter to BEV", (cin, h, w), 0, 0))
    conv = pool = up = 0
    for spec, cin, cout in config.net_channels():
        if spec[0] == "pool":
            pool += 1
            h, w = h // 2, w // 2
            rows.append(Layer(f"maxpool{pool}", "maxpool 2x2/2", (cout, h, w), 0, 0))
        elif spec[0] == "up":
            up, f = up + 1, spec[1]
            h, w = h * 2, w * 2
            rows.append(Layer(f"up{up}", "deconv 2x2/2 + skip", (cout, h, w),
                              cin * f * 4 + 2 * f, h * w * cin * f))
        else:
            k = spec[1]
            conv += 1
            rows.append(Layer(f"conv{conv}", f"conv {k}x{k}", (cout, h, w),
                              cin * cout * k * k + 2 * cout, h * w * cin * cout * k * k))
        cin = cout
    conv += 1
    cout = config.head_channels
    rows.append(Layer(f"conv{conv}", "conv 1x1 head", (cout, h, w), cin * cout + cout, h * w * cin * cout))
    return rows


def format_model_info(config: Config) -> str:
    """A printed table: per layer output shape, parameters and MACs, then the totals."""
    rows = layer_table(config)
    w, h, d = config.grid_size
    out_h, out_w = config.output_grid
    lines = [
        f"preset {config.preset}: range x {config.x_range} y {config.y_range} z {config.z_range} m, "
        f"voxel {config.voxel_size} m, T = {config.max_points_per_voxel}, "
        f"max voxels {config.max_voxels}",
        f"input grid  W x H x D = {w} x {h} x {d} voxels -> 3DNet input {config.bev_channels} x {h} x {w}",
        f"output grid {out_h} x {out_w} cells of {config.voxel_size[0] * config.output_stride:.2f} m, "
        f"{config.num_anchors_per_cell} anchors per cell, {config.head_channels} head channels",
        "",
        f"{'layer':<10} {'kind':<20} {'output':>18} {'params':>11} {'MMACs':>10}",
    ]
    for r in rows:
        shape = " x ".join(str(s) for s in r.out_shape)
        lines.append(f"{r.name:<10} {r.kind:<20} {shape:>18} {r.params:>11,} {r.macs / 1e6:>10.1f}")
    fln = [r for r in rows if r.name.startswith(("vfe", "fln"))]
    net = [r for r in rows if r not in fln]
    lines += [
        "",
        f"FLN    {sum(r.params for r in fln):>11,} params {sum(r.macs for r in fln) / 1e9:>8.2f} GMACs "
        f"(at {config.max_voxels} full voxels)",
        f"3DNet  {sum(r.params for r in net):>11,} params {sum(r.macs for r in net) / 1e9:>8.2f} GMACs",
    ]
    return "\n".join(lines)
