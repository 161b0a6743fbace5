"""ImageNet-style ResNet-18 / ResNet-34 (BasicBlock) backbones, laid out like torchvision.

Submodule names mirror torchvision's ``state_dict`` (``layer2.0.downsample.0`` ↦
``layer2_0/downsample_conv``) so :mod:`sfs_jax.models.weights` maps a checkpoint by name alone.
Padding follows torchvision exactly (7×7/2 stem with padding 3, 3×3/2 max-pool with padding 1,
3×3 convs with padding 1), hence the feature maps of any input size match PyTorch's.

The backbone returns every stage twice: after its final ReLU (``'s4' … 's32'``, what most heads use)
and as the last block's residual sum before that ReLU (``'pre_s4' … 'pre_s32'``, what SwiftNet's
pre-activation decoder reads).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfs_jax.models.layers import Dtype, batch_norm, conv
from sfs_jax.models.pool import max_pool

#: Blocks per stage of the BasicBlock ResNets.
STAGES: dict[int, tuple[int, int, int, int]] = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}
#: Output channels of the four stages (strides 4, 8, 16, 32).
WIDTHS: tuple[int, int, int, int] = (64, 128, 256, 512)
STRIDES: tuple[int, int, int, int] = (4, 8, 16, 32)

# torchvision initialises convolutions with kaiming_normal(mode='fan_out', nonlinearity='relu').
_KAIMING_FAN_OUT = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def resnet_depth(backbone: str | int) -> int:
    """``'resnet18'`` / ``'resnet34'`` (or the depth itself) → 18 / 34; else a ValueError."""
    text = str(backbone).lower().removeprefix("resnet")
    if not text.isdigit() or int(text) not in STAGES:
        known = ", ".join(f"resnet{d}" for d in STAGES)
        raise ValueError(f"unknown backbone '{backbone}' (known: {known})")
    return int(text)


class BasicBlock(nn.Module):
    """Two 3×3 conv-BN pairs with an identity (or 1×1/stride conv-BN) shortcut.

    Returns ``(relu(sum), sum)`` so the caller can keep the pre-activation sum.
    """

    features: int
    strides: int = 1
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, jax.Array]:
        kw = dict(dtype=self.dtype, kernel_init=_KAIMING_FAN_OUT)
        y = conv(self.features, 3, self.strides, name="conv1", **kw)(x)
        y = batch_norm(train, self.axis_name, self.dtype, name="bn1")(y)
        y = nn.relu(y)
        y = conv(self.features, 3, 1, name="conv2", **kw)(y)
        y = batch_norm(train, self.axis_name, self.dtype, name="bn2")(y)
        shortcut = x
        if self.strides != 1 or x.shape[-1] != self.features:
            shortcut = conv(self.features, 1, self.strides, name="downsample_conv", **kw)(x)
            shortcut = batch_norm(train, self.axis_name, self.dtype, name="downsample_bn")(shortcut)
        pre = y + shortcut
        return nn.relu(pre), pre


class ResNet(nn.Module):
    """ResNet-18/34 feature extractor (no pooling head, no ``fc``).

    ``__call__(x_normalised, train) -> {'s4', …, 's32', 'pre_s4', …, 'pre_s32'}``. ``dtype`` is
    the compute dtype (e.g. ``jnp.bfloat16``); parameters always stay float32.
    """

    depth: int = 18
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> dict[str, jax.Array]:
        if self.depth not in STAGES:
            raise ValueError(f"ResNet depth must be one of {sorted(STAGES)}, got {self.depth}")
        x = x.astype(self.dtype)
        x = conv(64, 7, 2, dtype=self.dtype, kernel_init=_KAIMING_FAN_OUT, name="conv1")(x)
        x = batch_norm(train, self.axis_name, self.dtype, name="bn1")(x)
        x = nn.relu(x)
        x = max_pool(x, window_shape=(3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        out: dict[str, jax.Array] = {}
        for stage, (blocks, width, stride) in enumerate(
            zip(STAGES[self.depth], WIDTHS, STRIDES, strict=True), start=1
        ):
            pre = x
            for b in range(blocks):
                first_stride = 2 if (b == 0 and stage > 1) else 1
                x, pre = BasicBlock(width, first_stride, self.axis_name, self.dtype,
                                    name=f"layer{stage}_{b}")(x, train)
            out[f"s{stride}"] = x
            out[f"pre_s{stride}"] = pre
        return out
