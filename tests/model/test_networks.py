"""FLN and 3DNet (docs/design.md §2): masking, order invariance, scatter, shapes, layer counts."""
from __future__ import annotations

import pytest
import torch

from yolo3d.model.config import get_config
from yolo3d.model.model_info import layer_table
from yolo3d.model.networks import (FeatureLearningNetwork, ThreeDNet, Up, Yolo3D, body_index,
                                   scatter_to_bev)


def _voxels(n=50, t=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    num = torch.randint(1, t + 1, (n,), generator=g)
    vox = torch.randn(n, t, 7, generator=g)
    mask = torch.arange(t)[None] < num[:, None]
    return vox * mask[..., None], num, mask


@pytest.mark.parametrize("train", [True, False])
def test_fln_invariant_to_point_order_and_padding(train):
    cfg = get_config("paper")
    torch.manual_seed(0)
    fln = FeatureLearningNetwork(cfg).train(train)
    vox, num, mask = _voxels(t=cfg.max_points_per_voxel)
    with torch.no_grad():
        ref = fln(vox, num)
        # Shuffle the real points inside every voxel (padding stays at the end).
        perm = vox.clone()
        for i in range(len(vox)):
            k = int(num[i])
            perm[i, :k] = vox[i, torch.randperm(k)]
        shuffled = fln(perm, num)
        # Garbage in the padded slots must change nothing, BN statistics included.
        garbage = torch.where(mask[..., None], vox, torch.randn_like(vox) * 100)
        padded = fln(garbage, num)
    assert ref.shape == (50, cfg.fln_out)
    assert torch.allclose(shuffled, ref, atol=1e-5)
    assert torch.allclose(padded, ref, atol=1e-5)


def _reference_fln(fln, vox, num):
    """The FLN of docs/design.md §2 written literally (explicit concatenation, -inf masked
    max), eval mode, with the weights of `fln`."""
    mask = (torch.arange(vox.shape[1])[None] < num[:, None])[..., None]

    def fc_bn_relu(m, x):
        return torch.relu(m.bn(m.linear(x).reshape(-1, m.linear.out_features)).reshape(
            *x.shape[:2], -1))

    x = vox
    for vfe in fln.vfes:
        p = fc_bn_relu(vfe.fc, x)
        pooled = p.masked_fill(~mask, float("-inf")).amax(1, keepdim=True)
        x = torch.cat([p, pooled.expand_as(p)], dim=-1)
    return fc_bn_relu(fln.fc, x).masked_fill(~mask, float("-inf")).amax(1)


def test_fln_is_the_spec_vfe_stack():
    cfg = get_config("fast")
    torch.manual_seed(3)
    fln = FeatureLearningNetwork(cfg)
    vox, num, _ = _voxels(n=40, t=cfg.max_points_per_voxel, seed=4)
    fln.train()
    with torch.no_grad():
        fln(vox, num)  # move the BN statistics off their defaults
    fln.eval()
    with torch.no_grad():
        assert torch.allclose(fln(vox, num), _reference_fln(fln, vox, num), atol=1e-5)


def test_fln_gradients_flow_only_from_real_points():
    cfg = get_config("fast")
    fln = FeatureLearningNetwork(cfg).train()
    vox, num, mask = _voxels(t=cfg.max_points_per_voxel, seed=1)
    vox.requires_grad_(True)
    fln(vox, num).sum().backward()
    assert (vox.grad[~mask] == 0).all() and (vox.grad[mask] != 0).any()


def test_scatter_places_each_feature():
    cfg = get_config("fast")
    w, h, d = cfg.grid_size
    feats = torch.arange(2 * 16, dtype=torch.float32).reshape(2, 16) + 1
    coords = torch.tensor([[0, 3, 100, 7], [1, 9, 399, 351]])  # b, z, y, x
    grid = scatter_to_bev(feats, coords, 2, cfg)
    assert grid.shape == (2, 16 * d, h, w)
    assert grid[0, 5 * d + 3, 100, 7] == feats[0, 5]
    assert grid[1, 15 * d + 9, 399, 351] == feats[1, 15]
    assert int((grid != 0).sum()) == 32


@pytest.mark.parametrize("preset", ["paper", "fast"])
def test_shapes_of_every_stage(preset):
    cfg = get_config(preset)
    w, h, d = cfg.grid_size
    out_h, out_w = cfg.output_grid
    # A full 3DNet pass of `paper` is too slow for the suite: the meta device infers the shapes.
    with torch.device("meta"):
        net = ThreeDNet(cfg)
        out = net(torch.empty(1, cfg.bev_channels, h, w))
    assert out.shape == (1, cfg.head_channels, out_h, out_w)
    # A real pass of the whole model on a small cloud and a cropped grid: convs are local, so a
    # crop only changes the spatial size.
    small = cfg.replace(x_range=(0.0, 64 * cfg.voxel_size[0]), y_range=(0.0, 64 * cfg.voxel_size[1]))
    model = Yolo3D(small).eval()
    vox, num, _ = _voxels(n=30, t=cfg.max_points_per_voxel)
    coords = torch.stack([torch.zeros(30, dtype=torch.long), torch.randint(0, d, (30,)),
                          torch.randint(0, 64, (30,)), torch.randint(0, 64, (30,))], dim=1)
    with torch.no_grad():
        head = model(vox, num, coords, batch_size=1)
    assert head.shape == (1, cfg.head_channels, 64 // cfg.output_stride, 64 // cfg.output_stride)
    assert torch.isfinite(head).all()


NECK = get_config("fast").net_layers + (("up", 64),)


@pytest.mark.parametrize("preset,layers", [("paper", None), ("fast", None), ("fast", NECK)])
def test_body_index_finds_each_layer_in_the_body(preset, layers):
    # --init renumbers a checkpoint's body by these indices: they must be where ThreeDNet put
    # each layer's first module.
    cfg = get_config(preset)
    cfg = cfg.replace(net_layers=layers) if layers else cfg
    with torch.device("meta"):
        body = ThreeDNet(cfg).body
    kinds = {"conv": torch.nn.Conv2d, "pool": torch.nn.MaxPool2d, "up": Up}
    index = body_index(cfg.net_layers)
    assert all(isinstance(body[i], kinds[layer[0]]) for i, layer in zip(index, cfg.net_layers))
    assert len(body) == index[-1] + (3 if cfg.net_layers[-1][0] == "conv" else 1)


@pytest.mark.parametrize("preset,layers", [("paper", None), ("fast", None), ("fast", NECK)])
def test_parameter_counts_match_model_info(preset, layers):
    cfg = get_config(preset)
    cfg = cfg.replace(net_layers=layers) if layers else cfg
    with torch.device("meta"):
        model = Yolo3D(cfg)
    assert sum(p.numel() for p in model.parameters()) == sum(r.params for r in layer_table(cfg))


def test_mixed_precision_runs_3dnet_in_bfloat16_and_keeps_fln_and_head_in_float32():
    """Under CPU autocast the convolutions of 3DNet's body run in bfloat16, while the FLN (which
    reads absolute coordinates) and the 1x1 head stay float32: the FLN's output is the very one
    of a float32 pass, whoever calls it."""
    cfg = get_config("fast")
    small = cfg.replace(x_range=(0.0, 64 * cfg.voxel_size[0]), y_range=(0.0, 64 * cfg.voxel_size[1]))
    torch.manual_seed(0)
    model = Yolo3D(small).eval()
    w, h, d = small.grid_size
    vox, num, _ = _voxels(n=30, t=cfg.max_points_per_voxel)
    vox[..., :3] *= 30.0  # coordinates as far out as the range: bfloat16 would round them
    coords = torch.stack([torch.zeros(30, dtype=torch.long), torch.randint(0, d, (30,)),
                          torch.randint(0, h, (30,)), torch.randint(0, w, (30,))], dim=1)
    seen = {}

    def record(name):
        def hook(module, inputs, output):
            seen.setdefault(name, output.dtype)
        return hook

    hooks = [m.register_forward_hook(record(name))
             for name, m in (("fln", model.fln), ("body_conv", model.net.body[0]),
                             ("head", model.net.head))]
    with torch.no_grad():
        ref_features = model.fln(vox, num)
        ref_head = model(vox, num, coords, batch_size=1)
        seen.clear()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            head = model(vox, num, coords, batch_size=1)
            features = model.fln(vox, num)  # called alone as well
    for hk in hooks:
        hk.remove()
    assert seen == {"fln": torch.float32, "body_conv": torch.bfloat16, "head": torch.float32}
    assert head.dtype == torch.float32 and torch.isfinite(head).all()
    assert features.dtype == torch.float32 and torch.equal(features, ref_features)
    # bfloat16 keeps about 3 significant digits: close to the float32 pass, not equal to it.
    assert not torch.equal(head, ref_head)
    torch.testing.assert_close(head, ref_head, atol=0.1, rtol=0.05)


def test_an_up_layer_returns_to_the_finer_stride_and_meets_the_skip():
    """('up', F) after the fast body: a stride-4 head whose input is the transposed conv's F
    channels followed by the body's stride-4 map (the input of the pool the 'up' undoes)."""
    neck = get_config("fast").replace(net_layers=NECK)
    assert neck.output_stride == 4 and neck.output_grid == (100, 88)
    torch.manual_seed(0)
    net = ThreeDNet(neck).eval()
    grid = torch.randn(1, neck.bev_channels, 64, 48)
    seen = {}
    modules = list(net.body)
    up = modules.index(next(m for m in modules if isinstance(m, Up)))
    last_pool = max(i for i, m in enumerate(modules) if isinstance(m, torch.nn.MaxPool2d))
    net.body[up].register_forward_hook(lambda m, args, out: seen.update(args=args, out=out))
    with torch.no_grad():
        head = net(grid)
        coarse, fine = net.body[:up](grid), net.body[:last_pool](grid)
    assert head.shape == (1, neck.head_channels, 16, 12)
    x, skip = seen["args"]
    assert x.shape == (1, 128, 8, 6) and torch.equal(x, coarse)
    assert skip.shape == (1, 64, 16, 12) and torch.equal(skip, fine)
    out = seen["out"]
    assert out.shape == (1, 128, 16, 12) and torch.equal(out[:, 64:], skip)
    assert not torch.equal(out[:, :64], torch.zeros_like(out[:, :64]))
