"""SegNet (Badrinarayanan et al., TPAMI 2017), one of the paper's comparison networks (Table 3).

A VGG16-BN encoder (13 conv3×3 + BN + ReLU in five blocks, each closed by a 2×2 / stride-2 max pool
that keeps its argmax) and a mirrored decoder that max-unpools with those indices, so boundaries are
restored at the positions the encoder found them rather than interpolated. Any input size works:
before each pool an odd edge is padded with ``-inf`` (Caffe's ceil mode) and each unpool crops back
to the pre-pool size (see :mod:`sfs_jax.models.ops`). Logits come out at full resolution (native
stride 1); there are no auxiliary heads.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfs_jax.models import register
from sfs_jax.models.layers import ConvBNReLU, Dtype, conv
from sfs_jax.models.ops import max_pool_with_argmax, max_unpool

#: Output widths of the encoder's 13 convolutions, per block (VGG16).
ENCODER: tuple[tuple[int, ...], ...] = ((64, 64), (128, 128), (256, 256, 256), (512, 512, 512),
                                        (512, 512, 512))
#: Output widths of the decoder's convolutions, per block from the deepest (5) to the first (1);
#: the class-score convolution follows the last block.
DECODER: tuple[tuple[int, ...], ...] = ((512, 512, 512), (512, 512, 256), (256, 256, 128),
                                        (128, 64), (64,))


class SegNet(nn.Module):
    """``SegNet(num_classes)(x_normalised, train) -> (logits [B, H, W, C], ())``."""

    num_classes: int
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, tuple]:
        kw = dict(axis_name=self.axis_name, dtype=self.dtype)
        x = x.astype(self.dtype)
        pools = []  # (indices, pre-pool spatial size) per block, shallowest first
        for b, widths in enumerate(ENCODER, start=1):
            for i, f in enumerate(widths, start=1):
                x = ConvBNReLU(f, 3, name=f"enc{b}_{i}", **kw)(x, train)
            size = x.shape[1:3]
            x, idx = max_pool_with_argmax(x)
            pools.append((idx, size))
        for b, widths in zip(range(len(DECODER), 0, -1), DECODER, strict=True):
            idx, size = pools[b - 1]
            x = max_unpool(x, idx, size)
            for i, f in enumerate(widths, start=1):
                x = ConvBNReLU(f, 3, name=f"dec{b}_{i}", **kw)(x, train)
        logits = conv(self.num_classes, 3, use_bias=True, dtype=self.dtype, name="classifier")(x)
        return logits, ()


@register("segnet")
def _segnet(num_classes: int, backbone: str = "resnet18", width: int = 128,
            axis_name: str | None = None, dtype: Dtype = jnp.float32) -> SegNet:
    """Registry factory; SegNet has fixed VGG16 widths, so ``backbone``/``width`` are unused."""
    del backbone, width
    return SegNet(num_classes=num_classes, axis_name=axis_name, dtype=dtype)
