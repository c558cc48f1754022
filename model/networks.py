"""The two networks of 3D YOLO (docs/design.md §2), in PyTorch: the Feature Learning Network (a VFE
stack) and 3DNet (a YOLOv2-style CNN over the bird's-eye view), plus the scatter between them.

    voxels (N, T, 7), num_points (N,)  --FLN-->  features (N, C)
    features (N, C), coords (N, 4) b,z,y,x  --scatter-->  grid (B, C*D, H, W)
    grid  --3DNet-->  head (B, B_a*(8+K+D), H/s, W/s)
"""
from __future__ import annotations

import contextlib
import math

import numpy as np
import torch
from torch import nn

from yolo3d.model.config import Config


def with_batch_index(coords: np.ndarray, b: int) -> np.ndarray:
    """Voxel coords (V, 3) z, y, x -> (V, 4) int64 batch index b, z, y, x: the coords
    `Yolo3D.forward` takes, the frames of a batch told apart by their first column."""
    return np.concatenate([np.full((len(coords), 1), b, dtype=np.int64),
                           coords.astype(np.int64)], axis=1)


def full_precision(device_type: str) -> contextlib.AbstractContextManager:
    """Autocast off, for the layers that need float32 under mixed precision (a no-op outside
    autocast, so exported graphs are unchanged). The FLN reads absolute coordinates: bfloat16
    keeps 8 significant bits, which at 35 to 70 m is 0.25 to 0.5 m, more than a voxel."""
    try:
        on = torch.is_autocast_enabled(device_type)
    except RuntimeError:  # a device autocast does not know (meta, for shape inference)
        on = False
    return torch.autocast(device_type, enabled=False) if on else contextlib.nullcontext()


def point_mask(num_points: torch.Tensor, t: int) -> torch.Tensor:
    """num_points (N,) -> (N, T) bool: slot j of voxel i holds a real point."""
    return torch.arange(t, device=num_points.device)[None, :] < num_points[:, None]


class MaskedLinearBN(nn.Module):
    """Per-point Linear(a, b) + BatchNorm + ReLU whose batch statistics see real points only,
    so padded slots change nothing, in training as in eval."""

    def __init__(self, a: int, b: int):
        super().__init__()
        self.linear = nn.Linear(a, b, bias=False)
        self.bn = nn.BatchNorm1d(b, eps=1e-3, momentum=0.1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor,
                pooled: torch.Tensor | None = None) -> torch.Tensor:
        """x (N, T, a) -> (N, T, b). With pooled (N, a2) the input is the concatenation of x
        (N, T, a - a2) with pooled repeated over the T slots (a VFE's output), applied without
        ever building it: W [x, pooled] = W_x x + W_p pooled, the second term once per voxel.

        Padded slots hold arbitrary values in eval mode (zero in training): every consumer
        masks them, and skipping the zeroing saves a pass over (N, T, b)."""
        if pooled is None:
            y = self.linear(x)
        else:
            k = x.shape[-1]
            w = self.linear.weight
            y = x @ w[:, :k].t() + (pooled @ w[:, k:].t())[:, None, :]
        if self.training:
            out = torch.zeros_like(y)
            out[mask] = torch.relu(self.bn(y[mask]))
            return out
        return torch.relu(self.bn(y.reshape(-1, y.shape[-1])).reshape(y.shape))


def max_over_points(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """x (N, T, c) after a ReLU, mask (N, T) -> (N, c): the max over each voxel's real points.

    x >= 0 and every voxel holds a point, so zeroing the padded slots is enough to keep them
    out of the max (one multiply, no -inf fill)."""
    return (x * mask[..., None]).amax(dim=1)


class VFE(nn.Module):
    """VFE(a, b): per-point FC a -> b/2, max over the voxel, concatenated back -> b.

    The concatenation is kept implicit: the layer returns (pointwise (N, T, b/2), pooled
    (N, b/2)), and the next layer's linear takes the pair (see MaskedLinearBN)."""

    def __init__(self, a: int, b: int):
        super().__init__()
        if b % 2:
            raise ValueError(f"VFE output width must be even, got {b}")
        self.fc = MaskedLinearBN(a, b // 2)

    def forward(self, x: torch.Tensor, mask: torch.Tensor, pooled: torch.Tensor | None = None):
        """(x (N, T, .), pooled (N, .) or None), mask (N, T) -> (pointwise, pooled) of width b/2."""
        pointwise = self.fc(x, mask, pooled)
        return pointwise, max_over_points(pointwise, mask)


class FeatureLearningNetwork(nn.Module):
    """VFE-1..n, then FC(C) + BN + ReLU and a max over points: one C-vector per voxel."""

    def __init__(self, config: Config):
        super().__init__()
        widths = (config.point_features, *config.vfe_widths)
        self.vfes = nn.ModuleList(VFE(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.fc = MaskedLinearBN(widths[-1], config.fln_out)

    def forward(self, voxels: torch.Tensor, num_points: torch.Tensor) -> torch.Tensor:
        """voxels (N, T, 7) float32, num_points (N,) int -> features (N, C) float32, under
        autocast too (full_precision says why)."""
        with full_precision(voxels.device.type):
            mask = point_mask(num_points, voxels.shape[1])
            x, pooled = voxels, None
            for vfe in self.vfes:
                x, pooled = vfe(x, mask, pooled)
            return max_over_points(self.fc(x, mask, pooled), mask)


def scatter_to_bev(features: torch.Tensor, coords: torch.Tensor, batch_size: int,
                   config: Config) -> torch.Tensor:
    """features (N, C), coords (N, 4) int (batch, z, y, x) -> grid (B, C*D, H, W).

    Channel c*D + z holds feature c of the voxel at height z: the 3D feature volume is folded
    into BEV channels."""
    w, h, d = config.grid_size
    c = features.shape[1]
    coords = coords.long()
    flat = torch.zeros(batch_size, h * w, c * d, dtype=features.dtype, device=features.device)
    # Each voxel writes its C values at channels c*D + z of its (y, x) cell.
    cell = coords[:, 2] * w + coords[:, 3]
    chan = torch.arange(c, device=features.device)[None, :] * d + coords[:, 1:2]  # (N, C)
    flat[coords[:, 0:1].expand(-1, c), cell[:, None].expand(-1, c), chan] = features
    # (B, H, W, C*D) viewed as (B, C*D, H, W): channels-last memory, which the CPU convolutions
    # run about twice as fast on, and no transpose is paid for it.
    return flat.view(batch_size, h, w, c * d).permute(0, 3, 1, 2)


class Up(nn.Module):
    """A neck step ("up", F): a 2x2 stride-2 transposed conv + BN + LeakyReLU to F channels,
    concatenated with the body's map at that finer stride (the skip)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.deconv = nn.ConvTranspose2d(cin, cout, 2, stride=2, bias=False)
        self.bn = nn.BatchNorm2d(cout, eps=1e-3, momentum=0.1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        """x (B, cin, H, W), skip (B, S, 2H, 2W) -> (B, cout + S, 2H, 2W)."""
        up = nn.functional.leaky_relu(self.bn(self.deconv(x)), 0.1)
        return torch.cat([up, skip], dim=1)


# The modules each kind of layer adds to ThreeDNet.body (a conv: Conv2d, BatchNorm2d, LeakyReLU),
# for what must find a layer's weights by their index there (--init's renumbering).
BODY_MODULES = {"conv": 3, "pool": 1, "up": 1}


def body_index(layers) -> list[int]:
    """config.net_layers -> the index in ThreeDNet.body of each layer's first module."""
    out, index = [], 0
    for layer in layers:
        out.append(index)
        index += BODY_MODULES[layer[0]]
    return out


class ThreeDNet(nn.Module):
    """YOLOv2-style CNN: thesis Table 4.1 layers from config.net_layers, then a 1x1 head."""

    def __init__(self, config: Config):
        super().__init__()
        layers: list[nn.Module] = []
        cin = config.bev_channels  # the head's input where there are no layers at all
        for spec, cin, cout in config.net_channels():
            if spec[0] == "pool":
                layers.append(nn.MaxPool2d(2, 2))
            elif spec[0] == "up":
                layers.append(Up(cin, spec[1]))
            else:
                k = spec[1]
                layers += [nn.Conv2d(cin, cout, k, padding=k // 2, bias=False),
                           nn.BatchNorm2d(cout, eps=1e-3, momentum=0.1),
                           nn.LeakyReLU(0.1, inplace=True)]
            cin = cout
        # A Sequential, so checkpoints name the layers body.<index> whatever the kinds.
        self.body = nn.Sequential(*layers)
        self.head = nn.Conv2d(cin, config.head_channels, 1)
        # Start every objectness at 1 %: with thousands of empty predictors per object, an
        # initial 50 % would make the no-object term swamp the first steps (as in RetinaNet).
        with torch.no_grad():
            self.head.bias[7::config.anchor_channels].fill_(-math.log(9.0))

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        """grid (B, C*D, H, W) -> head (B, B_a*(8+K+D), H/s, W/s) float32."""
        x, skips = grid, []
        for layer in self.body:
            if isinstance(layer, nn.MaxPool2d):
                skips.append(x)  # the map an 'up' returns to
            x = layer(x, skips.pop()) if isinstance(layer, Up) else layer(x)
        # The 1x1 head is a sliver of the cost, and box offsets and logits keep float32 there.
        with full_precision(x.device.type):
            return self.head(x if x.dtype == torch.float32 else x.float())  # no Cast in ONNX


class Yolo3D(nn.Module):
    """The whole detector from voxels to the raw head output."""

    def __init__(self, config: Config):
        super().__init__()
        self.config = config
        self.fln = FeatureLearningNetwork(config)
        self.net = ThreeDNet(config).to(memory_format=torch.channels_last)

    def forward(self, voxels: torch.Tensor, num_points: torch.Tensor, coords: torch.Tensor,
                batch_size: int) -> torch.Tensor:
        """voxels (N, T, 7), num_points (N,), coords (N, 4) b,z,y,x -> head (B, ., H/s, W/s)."""
        features = self.fln(voxels, num_points)
        return self.net(scatter_to_bev(features, coords, batch_size, self.config))
