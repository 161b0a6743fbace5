"""AFPNet (Hyun et al., "Adjacent Feature Propagation Network (AFPNet) for Real-Time Semantic
Segmentation", IEEE TSMC 2022), reconstructed: the paper has no public code.

What is known (from the paper's abstract): a local memory module (LMM) "improves the upsampling
accuracy by propagating the high-level features to the adjacent grids", a cascaded pyramid pooling
module (CPPM) "reduces computational time by changing the structure of the pyramid pooling
module", a real-time ResNet-18-class encoder, 76.4% mIoU on Cityscapes test. The same authors'
earlier memory work restricts a key/value memory read to a local window.

What is reconstructed here (our choices, consistent with the above, not the authors' code):

* Encoder: :class:`~sfs_jax.models.resnet.ResNet` (18 by default), features at 1/8, 1/16, 1/32.
* CPPM on the 1/32 features: the pooling levels form a cascade, each computed from the previous
  one instead of from the full input (level 1 = 2×2 average pool of the input, level k+1 = 2×2
  average pool of level k, the last level the global mean of the one before; see
  :func:`cascade_pool`), so each pooling reads a map 4× smaller than the last (at 640×1280 the
  20×40 map gives levels of 10×20, 5×10, 3×5 and 1×1). Every level gets a 1×1 ConvBNReLU
  (``width // 2`` ch), is upsampled bilinearly, concatenated with the input and the whole fused by
  a 3×3 ConvBNReLU to ``width``.
* LMM at each ×2 decoder step (1/32→1/16→1/8): every high-resolution position (query: a 1×1
  projection, ``key_dim`` = 32 ch, of the skip feature) reads the keys (1×1 projection) and the
  values (the low-resolution features themselves) of the 3×3 low-resolution cells around its own
  cell, softmax over the 9 (:func:`sfs_jax.models.ops.local_window_read`; neighbours outside the
  grid are masked out of the softmax, not attended as zeros). The read is concatenated with the
  skip feature and fused by a 3×3 ConvBNReLU. This is "propagating high-level features to the
  adjacent grids": a position near a boundary can take its feature from the neighbouring cell that
  matches it rather than from a fixed bilinear blend.
* Head: 3×3 ConvBNReLU + 1×1 classifier at 1/8; auxiliary heads of the same form on the 1/16
  decoder feature and on the CPPM output, returned as ``(aux_1/16, aux_1/32)``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfs_jax.models import register
from sfs_jax.models.layers import ConvBNReLU, Dtype, conv, resize
from sfs_jax.models.ops import avg_pool_2x2, local_window_read
from sfs_jax.models.resnet import ResNet, resnet_depth


def cascade_pool(x: jax.Array, levels: int = 4, global_last: bool = True) -> list[jax.Array]:
    """CPPM's pooling cascade: ``[pool(x), pool(pool(x)), …]`` with ``pool`` = ceil-mode 2×2 mean.

    With ``global_last`` the final level is the spatial mean of the level before it (a 1×1 map)
    instead of one more 2×2 pool, giving the pyramid its global-context cell as PSPNet's has (at
    odd sizes a slightly re-weighted mean of ``x``, since edge cells average fewer pixels).
    """
    if levels < 1:
        raise ValueError(f"cascade_pool: levels must be >= 1, got {levels}")
    out, y = [], x
    for k in range(levels):
        if global_last and k == levels - 1:
            y = jnp.mean(y, axis=(1, 2), keepdims=True)
        else:
            y = avg_pool_2x2(y)
        out.append(y)
    return out


class CPPM(nn.Module):
    """Cascaded pyramid pooling: :func:`cascade_pool` → 1×1 ConvBNReLU → upsample → 3×3 fuse."""

    width: int = 128
    levels: int = 4
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        kw = dict(axis_name=self.axis_name, dtype=self.dtype)
        size = x.shape[1:3]
        feats = [x]
        for k, level in enumerate(cascade_pool(x, self.levels), start=1):
            y = ConvBNReLU(max(self.width // 2, 1), 1, name=f"level{k}", **kw)(level, train)
            feats.append(resize(y, size, "bilinear"))
        return ConvBNReLU(self.width, 3, name="fuse", **kw)(jnp.concatenate(feats, -1), train)


class LMM(nn.Module):
    """Local memory module: ``(low [B,h,w,width], skip [B,H,W,c]) -> [B,H,W,width]``."""

    width: int = 128
    key_dim: int = 32
    window: int = 3
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, low: jax.Array, skip: jax.Array, train: bool = False) -> jax.Array:
        kw = dict(axis_name=self.axis_name, dtype=self.dtype)
        skip = ConvBNReLU(self.width, 1, name="skip", **kw)(skip, train)
        q = conv(self.key_dim, 1, use_bias=True, dtype=self.dtype, name="query")(skip)
        # No key bias: q·b_k is the same for all 9 neighbours, so softmax ignores it.
        k = conv(self.key_dim, 1, dtype=self.dtype, name="key")(low)
        read = local_window_read(q, k, low.astype(q.dtype), window=self.window)
        return ConvBNReLU(self.width, 3, name="fuse", **kw)(jnp.concatenate([read, skip], -1),
                                                            train)


class Head(nn.Module):
    """3×3 ConvBNReLU → 1×1 conv to class scores."""

    num_classes: int
    width: int = 128
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        x = ConvBNReLU(self.width, 3, axis_name=self.axis_name, dtype=self.dtype, name="conv")(
            x, train)
        return conv(self.num_classes, 1, use_bias=True, dtype=self.dtype, name="classifier")(x)


class AFPNet(nn.Module):
    """``AFPNet(num_classes)(x_normalised, train) -> (logits 1/8, (aux 1/16, aux 1/32))``."""

    num_classes: int
    depth: int = 18
    width: int = 128
    key_dim: int = 32
    window: int = 3
    levels: int = 4
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, tuple]:
        kw = dict(axis_name=self.axis_name, dtype=self.dtype)
        f = ResNet(self.depth, name="backbone", **kw)(x, train)
        c32 = CPPM(self.width, self.levels, name="cppm", **kw)(f["s32"], train)
        lmm = dict(width=self.width, key_dim=self.key_dim, window=self.window, **kw)
        d16 = LMM(name="lmm16", **lmm)(c32, f["s16"], train)
        d8 = LMM(name="lmm8", **lmm)(d16, f["s8"], train)
        logits = Head(self.num_classes, self.width, name="head", **kw)(d8, train)
        aux_width = max(self.width // 2, 1)
        aux16 = Head(self.num_classes, aux_width, name="aux16", **kw)(d16, train)
        aux32 = Head(self.num_classes, aux_width, name="aux32", **kw)(c32, train)
        return logits, (aux16, aux32)


@register("afpnet")
def _afpnet(num_classes: int, backbone: str = "resnet18", width: int = 128,
            axis_name: str | None = None, dtype: Dtype = jnp.float32) -> AFPNet:
    return AFPNet(num_classes=num_classes, depth=resnet_depth(backbone), width=width,
                  axis_name=axis_name, dtype=dtype)
