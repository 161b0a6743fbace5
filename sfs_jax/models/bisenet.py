"""BiSeNet V1 on a ResNet-18/34 context path (Yu et al., ECCV 2018).

Spatial path (three 64-ch ConvBNReLU/2: 7×7, 3×3, 3×3, then 1×1 to ``width``) keeps detail at 1/8;
the context path refines the backbone's 1/32 and 1/16 stages with attention-refinement modules
(ARM), adds a global-average context to the 1/32 branch and brings it down to 1/8 by nearest ×2
upsampling and a 3×3 ConvBNReLU after each merge. The feature-fusion module (FFM) joins both paths;
the main head predicts at 1/8 and two auxiliary heads supervise the 1/8 and 1/16 context features.
``ffm`` picks the FFM's channel attention (:data:`FFMS`): the paper's (default) or conv + BN.
Value parity with a PyTorch BiSeNet V1: ``tests/test_bisenet_parity.py``.

Any input size works: where a stage is not exactly twice the next one (e.g. 250×330 input), the
coarse map is resized (nearest) to the skip's exact shape instead of repeated ×2.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfs_jax.models import register
from sfs_jax.models.layers import ConvBNReLU, Dtype, batch_norm, conv, resize, upsample_nearest
from sfs_jax.models.resnet import ResNet, resnet_depth


def upsample_to(x: jax.Array, like: jax.Array, method: str = "nearest") -> jax.Array:
    """Resize ``x`` to ``like``'s H×W: exact repetition when it is ×2, else ``layers.resize``."""
    h, w = like.shape[1], like.shape[2]
    if method == "nearest" and (h, w) == (2 * x.shape[1], 2 * x.shape[2]):
        return upsample_nearest(x, 2)
    return resize(x, (h, w), method)


def _global_avg(x: jax.Array) -> jax.Array:
    return jnp.mean(x, axis=(1, 2), keepdims=True)


class AttentionRefinement(nn.Module):
    """ARM: 3×3 ConvBNReLU, then re-weight channels by sigmoid(BN(1×1 conv(global average)))."""

    features: int
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        x = ConvBNReLU(self.features, 3, axis_name=self.axis_name, dtype=self.dtype,
                       name="conv")(x, train)
        a = conv(self.features, 1, dtype=self.dtype, name="att_conv")(_global_avg(x))
        a = batch_norm(train, self.axis_name, self.dtype, name="att_bn")(a)
        return x * nn.sigmoid(a)


#: FFM channel attentions: ``'v1'`` the BiSeNet V1 paper's (global average → 1×1 conv to C/4 →
#: ReLU → 1×1 conv → sigmoid, no BatchNorm; the default: the published design, and what every
#: recorded run used), ``'bn'`` the conv + BatchNorm attention the widely used PyTorch
#: implementation later moved to (global average → 1×1 conv → BN → sigmoid).
FFMS = ("v1", "bn")


class FeatureFusion(nn.Module):
    """FFM: concat → 1×1 ConvBNReLU, channel attention ``a`` (see :data:`FFMS`), ``out = x·a + x``.
    With ``ffm='v1'`` the attention's bottleneck is ``features // 4`` wide."""

    features: int
    ffm: str = "v1"
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, spatial: jax.Array, context: jax.Array, train: bool = False) -> jax.Array:
        x = jnp.concatenate([spatial, context], axis=-1)
        x = ConvBNReLU(self.features, 1, axis_name=self.axis_name, dtype=self.dtype,
                       name="conv")(x, train)
        if self.ffm == "v1":
            a = conv(self.features // 4, 1, dtype=self.dtype, name="att_conv1")(_global_avg(x))
            a = conv(self.features, 1, dtype=self.dtype, name="att_conv2")(nn.relu(a))
        elif self.ffm == "bn":
            a = conv(self.features, 1, dtype=self.dtype, name="att_conv")(_global_avg(x))
            a = batch_norm(train, self.axis_name, self.dtype, name="att_bn")(a)
        else:
            raise ValueError(f"model.ffm must be one of {FFMS}, got '{self.ffm}'")
        return x * nn.sigmoid(a) + x


class SegHead(nn.Module):
    """3×3 ConvBNReLU to ``mid`` channels → 1×1 conv (with bias) to the class scores."""

    num_classes: int
    mid: int
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        x = ConvBNReLU(self.mid, 3, axis_name=self.axis_name, dtype=self.dtype,
                       name="conv")(x, train)
        return conv(self.num_classes, 1, use_bias=True, dtype=self.dtype, name="cls")(x)


class BiSeNet(nn.Module):
    """``BiSeNet(num_classes)(x_normalised, train) -> (logits at 1/8, (aux at 1/8, aux at 1/16))``.

    ``width`` is the spatial/context width (128 in the paper); FFM and the main head use
    ``2·width``; the auxiliary heads use 64 mid channels. ``ffm`` picks the FFM's attention
    (:data:`FFMS`).
    """

    num_classes: int
    backbone: str = "resnet18"
    width: int = 128
    ffm: str = "v1"
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False
                 ) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
        kw = dict(axis_name=self.axis_name, dtype=self.dtype)
        x = x.astype(self.dtype)
        feats = ResNet(resnet_depth(self.backbone), name="backbone", **kw)(x, train)

        sp = x
        for i, k in enumerate((7, 3, 3)):
            sp = ConvBNReLU(64, k, 2, name=f"spatial_{i}", **kw)(sp, train)
        sp = ConvBNReLU(self.width, 1, name="spatial_out", **kw)(sp, train)

        s16, s32 = feats["s16"], feats["s32"]
        context = ConvBNReLU(self.width, 1, name="global_context", **kw)(_global_avg(s32), train)
        c32 = AttentionRefinement(self.width, name="arm32", **kw)(s32, train) + context
        c16 = ConvBNReLU(self.width, 3, name="refine32", **kw)(upsample_to(c32, s16), train)
        c16_sum = AttentionRefinement(self.width, name="arm16", **kw)(s16, train) + c16
        c8 = ConvBNReLU(self.width, 3, name="refine16", **kw)(upsample_to(c16_sum, sp), train)

        fused = FeatureFusion(2 * self.width, self.ffm, name="ffm", **kw)(sp, c8, train)
        logits = SegHead(self.num_classes, 2 * self.width, name="head", **kw)(fused, train)
        aux8 = SegHead(self.num_classes, 64, name="aux8", **kw)(c8, train)
        aux16 = SegHead(self.num_classes, 64, name="aux16", **kw)(c16, train)
        return logits, (aux8, aux16)


@register("bisenet")
def _bisenet(num_classes: int, backbone: str = "resnet18", width: int = 128,
             axis_name: str | None = None, dtype: Dtype = jnp.float32,
             ffm: str = "v1") -> BiSeNet:
    if ffm not in FFMS:
        raise ValueError(f"model.ffm must be one of {FFMS}, got '{ffm}'")
    return BiSeNet(num_classes=num_classes, backbone=backbone, width=width, ffm=ffm,
                   axis_name=axis_name, dtype=dtype)
