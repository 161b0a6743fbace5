"""BiSeNet V1 in PyTorch, module for module the network of :mod:`sfs_jax.models.bisenet`.

A reference for the tests (value parity with our Flax net) and for speed comparisons. Written from
the published design (Yu et al., ECCV 2018) in the layout of the widely used PyTorch
implementation: ``BiSeNetV1`` = ``cp`` (:class:`ContextPath` with its ``resnet``, ``arm16``,
``arm32``, ``conv_head32``, ``conv_head16``, ``conv_avg``), ``sp`` (:class:`SpatialPath`), ``ffm``
(:class:`FeatureFusionModule`) and three :class:`BiSeNetOutput` heads: ``conv_out`` (main, 1/8),
``conv_out16`` (on the 1/8 context feature, upsampled ×8 there) and ``conv_out32`` (on the 1/16
context feature). The ResNet keeps torchvision's key names, so a torchvision checkpoint loads into
``cp.resnet`` as is.

Use::

    net = build_bisenet(num_classes=11)              # random weights, eval mode
    load_flax_variables(net, variables)              # our Flax variables → the same network
    logits, (aux8, aux16) = net(x_nchw_normalised)   # native strides, like our net

``output='full'`` makes ``forward`` return only the main logits, bilinearly upsampled to the input
size (what :class:`sfs_jax.models.SegmentationModel` without DCRM returns at inference).

Differences from the widely used implementation, all to match ours: ``ffm='v1'`` (our default) is
the FFM attention of the published BiSeNet V1 (1×1 conv to C/4 → ReLU → 1×1 conv → sigmoid, no
BatchNorm); ``ffm='bn'`` is the implementation's later conv + BatchNorm attention. Coarse maps are
resized to the skip's exact size ('nearest-exact', JAX's half-pixel nearest) instead of ×2, which
is the same wherever the sizes are exactly twice each other.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sfs_jax.models.resnet import STAGES, WIDTHS, resnet_depth
from sfs_jax.models.weights import torchvision_key_map

FFMS = ("v1", "bn")

# (collection, path in the Flax tree, OIHW → HWIO?) for each torch state_dict key.
KeyMap = dict[str, tuple[str, tuple[str, ...], bool]]


# ------------------------------------------------------------------------------- building blocks
class ConvBNReLU(nn.Module):
    def __init__(self, cin: int, cout: int, ks: int = 3, stride: int = 1, relu: bool = True):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, ks, stride, (ks - 1) // 2, bias=False)
        self.bn = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU() if relu else nn.Identity()

    def forward(self, x):
        return self.relu(self.bn(self.conv(x)))


class BasicBlock(nn.Module):
    """torchvision's BasicBlock; also keeps the residual sum before the last ReLU (``pre``)."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU()
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                            nn.BatchNorm2d(cout))

    def forward(self, x):
        y = self.bn2(self.conv2(self.relu(self.bn1(self.conv1(x)))))
        pre = y + (x if self.downsample is None else self.downsample(x))
        return self.relu(pre), pre


class ResNet(nn.Module):
    """torchvision ResNet-18/34 without ``avgpool``/``fc``; ``forward`` → ``{'s4'…'s32',
    'pre_s4'…'pre_s32'}`` (stage outputs and their last residual sums before the ReLU)."""

    def __init__(self, depth: int = 18):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU()
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = 64
        for i, (blocks, cout) in enumerate(zip(STAGES[depth], WIDTHS, strict=True), start=1):
            layers = [BasicBlock(cin, cout, 1 if i == 1 else 2)]
            layers += [BasicBlock(cout, cout, 1) for _ in range(blocks - 1)]
            setattr(self, f"layer{i}", nn.Sequential(*layers))
            cin = cout

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        out = {}
        for i, stride in enumerate((4, 8, 16, 32), start=1):
            pre = None
            for block in getattr(self, f"layer{i}"):
                x, pre = block(x)
            out[f"s{stride}"], out[f"pre_s{stride}"] = x, pre
        return out


def _resize_to(x, like, mode: str = "nearest"):
    size = tuple(like.shape[2:])
    if tuple(x.shape[2:]) == size:
        return x
    if mode == "nearest":
        return F.interpolate(x, size=size, mode="nearest-exact")
    return F.interpolate(x, size=size, mode=mode, align_corners=False)


# ---------------------------------------------------------------------------------- BiSeNet V1
class SpatialPath(nn.Module):
    def __init__(self, width: int = 128):
        super().__init__()
        self.conv1 = ConvBNReLU(3, 64, 7, 2)
        self.conv2 = ConvBNReLU(64, 64, 3, 2)
        self.conv3 = ConvBNReLU(64, 64, 3, 2)
        self.conv_out = ConvBNReLU(64, width, 1, 1)

    def forward(self, x):
        return self.conv_out(self.conv3(self.conv2(self.conv1(x))))


class AttentionRefinementModule(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = ConvBNReLU(cin, cout, 3, 1)
        self.conv_atten = nn.Conv2d(cout, cout, 1, bias=False)
        self.bn_atten = nn.BatchNorm2d(cout)
        self.sigmoid_atten = nn.Sigmoid()

    def forward(self, x):
        feat = self.conv(x)
        atten = torch.mean(feat, dim=(2, 3), keepdim=True)
        atten = self.sigmoid_atten(self.bn_atten(self.conv_atten(atten)))
        return feat * atten


class ContextPath(nn.Module):
    def __init__(self, depth: int = 18, width: int = 128):
        super().__init__()
        self.resnet = ResNet(depth)
        self.arm16 = AttentionRefinementModule(256, width)
        self.arm32 = AttentionRefinementModule(512, width)
        self.conv_head32 = ConvBNReLU(width, width, 3, 1)
        self.conv_head16 = ConvBNReLU(width, width, 3, 1)
        self.conv_avg = ConvBNReLU(512, width, 1, 1)

    def forward(self, x, size8):
        feats = self.resnet(x)
        feat16, feat32 = feats["s16"], feats["s32"]
        avg = self.conv_avg(torch.mean(feat32, dim=(2, 3), keepdim=True))
        feat32_sum = self.arm32(feat32) + avg
        feat32_up = self.conv_head32(_resize_to(feat32_sum, feat16))
        feat16_sum = self.arm16(feat16) + feat32_up
        feat16_up = self.conv_head16(_resize_to(feat16_sum, size8))
        return feat16_up, feat32_up  # the context at 1/8 and at 1/16


class FeatureFusionModule(nn.Module):
    """concat → 1×1 ConvBNReLU (``convblk``); channel attention ``ffm``='v1': ``conv1`` (to C/4)
    → ReLU → ``conv2`` → sigmoid; ``'bn'``: ``conv`` → ``bn`` → sigmoid; ``out = x·a + x``."""

    def __init__(self, cin: int, cout: int, ffm: str = "v1"):
        super().__init__()
        if ffm not in FFMS:
            raise ValueError(f"ffm must be one of {FFMS}, got '{ffm}'")
        self.ffm = ffm
        self.convblk = ConvBNReLU(cin, cout, 1, 1)
        if ffm == "v1":
            self.conv1 = nn.Conv2d(cout, cout // 4, 1, bias=False)
            self.conv2 = nn.Conv2d(cout // 4, cout, 1, bias=False)
            self.relu = nn.ReLU()
        else:
            self.conv = nn.Conv2d(cout, cout, 1, bias=False)
            self.bn = nn.BatchNorm2d(cout)
        self.sigmoid = nn.Sigmoid()

    def forward(self, fsp, fcp):
        feat = self.convblk(torch.cat([fsp, fcp], dim=1))
        atten = torch.mean(feat, dim=(2, 3), keepdim=True)
        if self.ffm == "v1":
            atten = self.conv2(self.relu(self.conv1(atten)))
        else:
            atten = self.bn(self.conv(atten))
        return feat * self.sigmoid(atten) + feat


class BiSeNetOutput(nn.Module):
    def __init__(self, cin: int, mid: int, num_classes: int):
        super().__init__()
        self.conv = ConvBNReLU(cin, mid, 3, 1)
        self.conv_out = nn.Conv2d(mid, num_classes, 1, bias=True)

    def forward(self, x):
        return self.conv_out(self.conv(x))


class BiSeNetV1(nn.Module):
    """``forward(x) -> (logits at 1/8, (aux on the 1/8 context, aux on the 1/16 context))``
    (``output='native'``) or the main logits upsampled to the input size (``output='full'``)."""

    def __init__(self, num_classes: int, backbone: str | int = "resnet18", width: int = 128,
                 ffm: str = "v1", output: str = "native"):
        super().__init__()
        if output not in ("native", "full"):
            raise ValueError(f"output must be 'native' or 'full', got '{output}'")
        self.depth = resnet_depth(backbone)
        self.output = output
        self.cp = ContextPath(self.depth, width)
        self.sp = SpatialPath(width)
        self.ffm = FeatureFusionModule(2 * width, 2 * width, ffm)
        self.conv_out = BiSeNetOutput(2 * width, 2 * width, num_classes)
        self.conv_out16 = BiSeNetOutput(width, 64, num_classes)
        self.conv_out32 = BiSeNetOutput(width, 64, num_classes)

    def forward(self, x):
        feat_sp = self.sp(x)
        feat_cp8, feat_cp16 = self.cp(x, feat_sp)
        logits = self.conv_out(self.ffm(feat_sp, feat_cp8))
        if self.output == "full":
            return F.interpolate(logits, size=tuple(x.shape[2:]), mode="bilinear",
                                 align_corners=False)
        return logits, (self.conv_out16(feat_cp8), self.conv_out32(feat_cp16))


def build_bisenet(num_classes: int, backbone: str | int = "resnet18", width: int = 128,
                  ffm: str = "v1", output: str = "native") -> BiSeNetV1:
    """A randomly initialised :class:`BiSeNetV1` in eval mode."""
    return BiSeNetV1(num_classes, backbone, width, ffm, output).eval()


# ------------------------------------------------------------------- Flax variables → torch
def conv_keys(torch_name: str, flax_path: tuple[str, ...], bias: bool = False) -> KeyMap:
    out: KeyMap = {f"{torch_name}.weight": ("params", (*flax_path, "kernel"), True)}
    if bias:
        out[f"{torch_name}.bias"] = ("params", (*flax_path, "bias"), False)
    return out


def bn_keys(torch_name: str, flax_path: tuple[str, ...]) -> KeyMap:
    return {f"{torch_name}.weight": ("params", (*flax_path, "scale"), False),
            f"{torch_name}.bias": ("params", (*flax_path, "bias"), False),
            f"{torch_name}.running_mean": ("batch_stats", (*flax_path, "mean"), False),
            f"{torch_name}.running_var": ("batch_stats", (*flax_path, "var"), False)}


def convbnrelu_keys(torch_name: str, flax_path: tuple[str, ...]) -> KeyMap:
    """Our ``layers.ConvBNReLU`` (unnamed ``Conv_0`` / ``BatchNorm_0``) ↔ ``conv`` / ``bn``."""
    return {**conv_keys(f"{torch_name}.conv", (*flax_path, "Conv_0")),
            **bn_keys(f"{torch_name}.bn", (*flax_path, "BatchNorm_0"))}


def resnet_keys(torch_prefix: str, flax_path: tuple[str, ...], depth: int) -> KeyMap:
    return {f"{torch_prefix}.{k}": (coll, (*flax_path, *path), t)
            for k, (coll, path, t) in torchvision_key_map(depth).items()}


def bisenet_key_map(depth: int = 18, ffm: str = "v1") -> KeyMap:
    """Every tensor of :class:`BiSeNetV1`'s state_dict with its place in our BiSeNet's variables."""
    m: KeyMap = resnet_keys("cp.resnet", ("backbone",), depth)
    for i in range(3):
        m |= convbnrelu_keys(f"sp.conv{i + 1}", (f"spatial_{i}",))
    m |= convbnrelu_keys("sp.conv_out", ("spatial_out",))
    m |= convbnrelu_keys("cp.conv_avg", ("global_context",))
    for s in ("16", "32"):
        m |= convbnrelu_keys(f"cp.arm{s}.conv", (f"arm{s}", "conv"))
        m |= conv_keys(f"cp.arm{s}.conv_atten", (f"arm{s}", "att_conv"))
        m |= bn_keys(f"cp.arm{s}.bn_atten", (f"arm{s}", "att_bn"))
    m |= convbnrelu_keys("cp.conv_head32", ("refine32",))
    m |= convbnrelu_keys("cp.conv_head16", ("refine16",))
    m |= convbnrelu_keys("ffm.convblk", ("ffm", "conv"))
    if ffm == "v1":
        m |= conv_keys("ffm.conv1", ("ffm", "att_conv1"))
        m |= conv_keys("ffm.conv2", ("ffm", "att_conv2"))
    else:
        m |= conv_keys("ffm.conv", ("ffm", "att_conv"))
        m |= bn_keys("ffm.bn", ("ffm", "att_bn"))
    for torch_name, flax_name in (("conv_out", "head"), ("conv_out16", "aux8"),
                                  ("conv_out32", "aux16")):
        m |= convbnrelu_keys(f"{torch_name}.conv", (flax_name, "conv"))
        m |= conv_keys(f"{torch_name}.conv_out", (flax_name, "cls"), bias=True)
    return m


def net_variables(variables: Mapping[str, Any]) -> dict[str, Any]:
    """The network's own variables: ``variables`` itself, or its ``'net'`` sub-tree when these are
    a whole :class:`~sfs_jax.models.SegmentationModel`'s (any DCRM is left out)."""
    if "net" in variables.get("params", {}):
        return {c: variables[c]["net"] for c in ("params", "batch_stats") if c in variables}
    return dict(variables)


def _flax_leaves(tree: Mapping[str, Any], prefix: tuple[str, ...] = ()):
    for key, sub in tree.items():
        if isinstance(sub, Mapping):
            yield from _flax_leaves(sub, (*prefix, key))
        else:
            yield (*prefix, key), sub


def load_mapped(torch_module: nn.Module, variables: Mapping[str, Any], key_map: KeyMap) -> None:
    """Copy Flax ``variables`` into ``torch_module`` by ``key_map`` (values take the torch tensors'
    dtypes, so a ``.double()`` module gets float64 leaves exactly); every torch tensor and every
    Flax leaf must be used exactly once (else a ``ValueError`` listing the difference)."""
    variables = net_variables(variables)
    flat = {(coll, *path): leaf for coll in ("params", "batch_stats")
            for path, leaf in _flax_leaves(variables.get(coll, {}))}
    state = {k: v for k, v in torch_module.state_dict().items()
             if not k.endswith("num_batches_tracked")}
    problems = []
    if set(state) != set(key_map):
        problems += [f"torch keys without a Flax source: {sorted(set(state) - set(key_map))}",
                     f"mapped keys not in the torch module: {sorted(set(key_map) - set(state))}"]
    used = {(coll, *path) for coll, path, _ in key_map.values()}
    if used != set(flat):
        problems.append(f"Flax leaves not mapped: {sorted('/'.join(p) for p in set(flat) - used)}; "
                        f"mapped but absent: {sorted('/'.join(p) for p in used - set(flat))}")
    if problems:
        raise ValueError("Flax variables do not match the torch module: " + " | ".join(problems))
    new = {}
    for key, (coll, path, transpose) in key_map.items():
        value = np.array(flat[(coll, *path)])  # a writable copy, in the leaf's dtype
        if transpose:
            value = value.transpose(3, 2, 0, 1)  # HWIO → OIHW
        if tuple(value.shape) != tuple(state[key].shape):
            raise ValueError(f"{key}: torch {tuple(state[key].shape)} vs Flax "
                             f"{'/'.join((coll, *path))} {tuple(value.shape)}")
        new[key] = torch.from_numpy(np.ascontiguousarray(value)).to(state[key].dtype)
    torch_module.load_state_dict(new, strict=False)


def load_flax_variables(torch_module: BiSeNetV1, variables: Mapping[str, Any]) -> BiSeNetV1:
    """Copy our BiSeNet's variables (the net's, or a whole model's ``'net'`` part) into
    ``torch_module`` in place, and return it."""
    load_mapped(torch_module, variables, bisenet_key_map(torch_module.depth, torch_module.ffm.ffm))
    return torch_module


def parameter_count(torch_module: nn.Module) -> int:
    return sum(p.numel() for p in torch_module.parameters())
