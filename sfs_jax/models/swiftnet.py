"""SwiftNet, single scale, on ResNet-18/34 (Oršić et al., CVPR 2019).

A pre-activation (BN → ReLU → Conv) ladder decoder: spatial pyramid pooling on the last stage, then
three upsampling blocks that add a 1×1 lateral projection of the backbone's skip (the last block's
residual sum *before* its ReLU, as in the reference implementation) to the bilinearly upsampled
coarse map and blend them with a 3×3 unit. Logits come out at 1/4 of the input.

SPP pools the bottleneck to grids of 8, 4 and 2 rows whose column count keeps the feature map's
aspect ratio (``cols = max(1, round(rows · W / H))``, Python rounding), with PyTorch
``adaptive_avg_pool2d`` semantics (:func:`~sfs_jax.models.layers.adaptive_avg_pool`). Like the
reference, the SPP reads the last stage's pre-ReLU sum (its first op is a BN-ReLU anyway).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfs_jax.models import register
from sfs_jax.models.layers import Dtype, adaptive_avg_pool, batch_norm, conv, resize
from sfs_jax.models.resnet import ResNet, resnet_depth


def spp_grids(h: int, w: int, rows: Sequence[int] = (8, 4, 2)) -> tuple[tuple[int, int], ...]:
    """Pyramid grid sizes ``(rows, round(rows·w/h))`` for an ``h × w`` feature map."""
    return tuple((r, max(1, round(r * w / h))) for r in rows)


class BNReLUConv(nn.Module):
    """Pre-activation unit: BatchNorm → ReLU → Conv (k×k, 'same' padding)."""

    features: int
    kernel: int = 1
    use_bias: bool = False
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        x = nn.relu(batch_norm(train, self.axis_name, self.dtype, name="bn")(x))
        return conv(self.features, self.kernel, use_bias=self.use_bias, dtype=self.dtype,
                    name="conv")(x)


class SpatialPyramidPooling(nn.Module):
    """1×1 bottleneck, average pooling to a few grids, 1×1 per level, upsample, concat, 1×1 fuse."""

    features: int = 128
    level_features: int = 42
    rows: Sequence[int] = (8, 4, 2)
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        kw = dict(axis_name=self.axis_name, dtype=self.dtype)
        x = BNReLUConv(self.features, 1, name="bottleneck", **kw)(x, train)
        h, w = x.shape[1], x.shape[2]
        levels = [x]
        for i, grid in enumerate(spp_grids(h, w, self.rows)):
            y = BNReLUConv(self.level_features, 1, name=f"level_{i}", **kw)(
                adaptive_avg_pool(x, grid), train)
            levels.append(resize(y, (h, w), "bilinear"))
        return BNReLUConv(self.features, 1, name="fuse", **kw)(
            jnp.concatenate(levels, axis=-1), train)


class UpsampleBlock(nn.Module):
    """lateral 1×1 of the skip + bilinear resize of the coarse map → 3×3 blend."""

    features: int = 128
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, skip: jax.Array, train: bool = False) -> jax.Array:
        kw = dict(axis_name=self.axis_name, dtype=self.dtype)
        skip = BNReLUConv(self.features, 1, name="lateral", **kw)(skip, train)
        x = resize(x, skip.shape[1:3], "bilinear") + skip
        return BNReLUConv(self.features, 3, name="blend", **kw)(x, train)


class SwiftNet(nn.Module):
    """``SwiftNet(num_classes)(x_normalised, train) -> (logits at 1/4, ())``; ``width`` = 128."""

    num_classes: int
    backbone: str = "resnet18"
    width: int = 128
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, tuple[()]]:
        kw = dict(axis_name=self.axis_name, dtype=self.dtype)
        feats = ResNet(resnet_depth(self.backbone), name="backbone", **kw)(x, train)
        y = SpatialPyramidPooling(self.width, max(1, self.width // 3), name="spp", **kw)(
            feats["pre_s32"], train)
        for stride in (16, 8, 4):
            y = UpsampleBlock(self.width, name=f"up{stride}", **kw)(y, feats[f"pre_s{stride}"],
                                                                   train)
        logits = BNReLUConv(self.num_classes, 1, use_bias=True, name="logits", **kw)(y, train)
        return logits, ()


@register("swiftnet")
def _swiftnet(num_classes: int, backbone: str = "resnet18", width: int = 128,
              axis_name: str | None = None, dtype: Dtype = jnp.float32) -> SwiftNet:
    return SwiftNet(num_classes=num_classes, backbone=backbone, width=width,
                    axis_name=axis_name, dtype=dtype)
