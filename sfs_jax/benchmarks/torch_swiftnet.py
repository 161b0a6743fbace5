"""SwiftNet (single scale) in PyTorch, module for module the network of
:mod:`sfs_jax.models.swiftnet`.

Written from the published design (Oršić et al., CVPR 2019) in the layout of the authors' PyTorch
code: ``SemsegModel`` = ``backbone`` (a torchvision-named ResNet holding ``spp``, a
:class:`SpatialPyramidPooling` whose ``spp`` Sequential has ``spp_bn``, ``spp0…``, ``spp_fuse``, and
``upsample``, three :class:`_Upsample` blocks with ``skip_conv`` / ``blend_conv``) and ``logits``
(a 1×1 :class:`_BNReluConv` with bias). Every :class:`_BNReluConv` is ``norm`` → ReLU → ``conv``.
Skips are the last residual sums before the stage's ReLU; the SPP grids keep the aspect ratio
(``(g, max(1, round(g·W/H)))``, PyTorch ``adaptive_avg_pool2d``); all upsampling is bilinear with
``align_corners=False``.

Use::

    net = build_swiftnet(num_classes=11)
    load_flax_variables(net, variables)
    logits = net(x_nchw_normalised)        # at 1/4, like our net's native logits

One difference from the authors' code, to match ours: every BatchNorm uses PyTorch's default
momentum (0.1); the authors' SPP uses 0.005. It changes only how running statistics are updated.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from sfs_jax.benchmarks.torch_bisenet import (
    KeyMap,
    ResNet,
    bn_keys,
    conv_keys,
    load_mapped,
    parameter_count,
    resnet_keys,
)
from sfs_jax.models.resnet import WIDTHS, resnet_depth

__all__ = ["SemsegModel", "build_swiftnet", "load_flax_variables", "parameter_count",
           "swiftnet_key_map"]


def upsample(x, size):
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)


class _BNReluConv(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int = 3, bias: bool = False):
        super().__init__()
        self.add_module("norm", nn.BatchNorm2d(cin))
        self.add_module("relu", nn.ReLU())
        self.add_module("conv", nn.Conv2d(cin, cout, k, padding=k // 2, bias=bias))


class SpatialPyramidPooling(nn.Module):
    def __init__(self, cin: int, num_levels: int = 3, bt_size: int = 128, level_size: int = 42,
                 out_size: int = 128, grids: tuple[int, ...] = (8, 4, 2)):
        super().__init__()
        self.grids = grids
        self.spp = nn.Sequential()
        self.spp.add_module("spp_bn", _BNReluConv(cin, bt_size, k=1))
        for i in range(num_levels):
            self.spp.add_module(f"spp{i}", _BNReluConv(bt_size, level_size, k=1))
        self.spp.add_module("spp_fuse",
                            _BNReluConv(bt_size + num_levels * level_size, out_size, k=1))

    def forward(self, x):
        target = x.shape[2:4]
        ar = target[1] / target[0]
        x = self.spp[0](x)
        levels = [x]
        for i in range(1, len(self.spp) - 1):
            grid = (self.grids[i - 1], max(1, round(ar * self.grids[i - 1])))
            levels.append(upsample(self.spp[i](F.adaptive_avg_pool2d(x, grid)), target))
        return self.spp[-1](torch.cat(levels, 1))


class _Upsample(nn.Module):
    def __init__(self, num_maps_in: int, skip_maps_in: int, num_maps_out: int, k: int = 3):
        super().__init__()
        self.skip_conv = _BNReluConv(skip_maps_in, num_maps_in, k=1)
        self.blend_conv = _BNReluConv(num_maps_in, num_maps_out, k=k)

    def forward(self, x, skip):
        skip = self.skip_conv(skip)
        return self.blend_conv(upsample(x, skip.shape[2:4]) + skip)


class SwiftResNet(ResNet):
    """The ResNet with the SwiftNet decoder inside it (as in the authors' code)."""

    def __init__(self, depth: int = 18, num_features: int = 128):
        super().__init__(depth)
        self.num_features = num_features
        self.spp = SpatialPyramidPooling(WIDTHS[3], 3, num_features, max(1, num_features // 3),
                                         num_features)
        # upsample[0] joins the 1/16 skip, [1] the 1/8, [2] the 1/4.
        self.upsample = nn.ModuleList(
            [_Upsample(num_features, WIDTHS[i], num_features) for i in (2, 1, 0)])

    def forward(self, x):
        feats = super().forward(x)
        y = self.spp(feats["pre_s32"])
        for up, stride in zip(self.upsample, (16, 8, 4), strict=True):
            y = up(y, feats[f"pre_s{stride}"])
        return y


class SemsegModel(nn.Module):
    """``forward(x) -> logits at 1/4`` (or, ``output='full'``, upsampled to the input size)."""

    def __init__(self, num_classes: int, backbone: str | int = "resnet18", width: int = 128,
                 output: str = "native"):
        super().__init__()
        if output not in ("native", "full"):
            raise ValueError(f"output must be 'native' or 'full', got '{output}'")
        self.depth = resnet_depth(backbone)
        self.output = output
        self.backbone = SwiftResNet(self.depth, width)
        self.logits = _BNReluConv(width, num_classes, k=1, bias=True)

    def forward(self, x):
        logits = self.logits(self.backbone(x))
        return upsample(logits, x.shape[2:4]) if self.output == "full" else logits


def build_swiftnet(num_classes: int, backbone: str | int = "resnet18", width: int = 128,
                   output: str = "native") -> SemsegModel:
    """A randomly initialised :class:`SemsegModel` in eval mode."""
    return SemsegModel(num_classes, backbone, width, output).eval()


def _bnreluconv_keys(torch_name: str, flax_path: tuple[str, ...], bias: bool = False) -> KeyMap:
    return {**bn_keys(f"{torch_name}.norm", (*flax_path, "bn")),
            **conv_keys(f"{torch_name}.conv", (*flax_path, "conv"), bias=bias)}


def swiftnet_key_map(depth: int = 18, levels: int = 3) -> KeyMap:
    """Every tensor of :class:`SemsegModel`'s state_dict with its place in our SwiftNet."""
    m: KeyMap = resnet_keys("backbone", ("backbone",), depth)
    m |= _bnreluconv_keys("backbone.spp.spp.spp_bn", ("spp", "bottleneck"))
    for i in range(levels):
        m |= _bnreluconv_keys(f"backbone.spp.spp.spp{i}", ("spp", f"level_{i}"))
    m |= _bnreluconv_keys("backbone.spp.spp.spp_fuse", ("spp", "fuse"))
    for i, stride in enumerate((16, 8, 4)):
        m |= _bnreluconv_keys(f"backbone.upsample.{i}.skip_conv", (f"up{stride}", "lateral"))
        m |= _bnreluconv_keys(f"backbone.upsample.{i}.blend_conv", (f"up{stride}", "blend"))
    m |= _bnreluconv_keys("logits", ("logits",), bias=True)
    return m


def load_flax_variables(torch_module: SemsegModel, variables: Mapping[str, Any]) -> SemsegModel:
    """Copy our SwiftNet's variables (the net's, or a whole model's ``'net'`` part) into
    ``torch_module`` in place, and return it."""
    load_mapped(torch_module, variables,
                swiftnet_key_map(torch_module.depth, len(torch_module.backbone.spp.grids)))
    return torch_module
