"""Seq ERF-PSPNet (Yang et al., 2018): ERFNet's encoder with a pyramid-pooling decoder (Table 3).

Encoder (ERFNet, Romera et al. 2018), output 128 channels at stride 8:

* DownsamplerBlock 3→16, 16→64: a 3×3 / stride-2 conv to ``out - in`` channels concatenated with a
  2×2 max pool of the input, then BN and ReLU. The pool is ceil-mode (``-inf`` padding at an odd
  bottom/right edge) so it matches the conv's ``ceil(H/2)`` and any input size works.
* five non-bottleneck-1D blocks at 64 channels (dropout 0.03), DownsamplerBlock 64→128, and two
  passes of non-bottleneck-1D at dilations 2, 4, 8, 16 (dropout 0.3).

Decoder (PSP): adaptive average pools of 1, 2, 4 and 8 cells (PyTorch's bin boundaries, static
shapes), each a 1×1 ConvBNReLU to 32 channels upsampled bilinearly and concatenated with the input
(128 + 4·32 = 256), a 3×3 ConvBNReLU, dropout 0.1 and a 1×1 conv to classes, at stride 8.

Convolutions directly followed by BatchNorm have no bias (ERFNet's code has one, but BN cancels it
in training, so it would never learn). Dropout is channel-wise (PyTorch's ``Dropout2d``) and active
only with ``train=True``; then the caller must supply a dropout key: ``net.apply(variables, x, True,
rngs={'dropout': key}, mutable=['batch_stats'])``. Rates of 0 turn it off (no key needed).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfs_jax.models import register
from sfs_jax.models.layers import (
    Conv,
    ConvBNReLU,
    Dtype,
    adaptive_avg_pool,
    batch_norm,
    conv,
    resize,
)
from sfs_jax.models.ops import max_pool_2x2

#: Dilations of one pass over the stride-8 non-bottleneck-1D blocks (ERFNet runs two passes).
DILATIONS: tuple[int, ...] = (2, 4, 8, 16)


def _dropout(rate: float, train: bool) -> nn.Dropout:
    # broadcast over H and W: whole channels are dropped, as torch.nn.Dropout2d does.
    return nn.Dropout(rate, broadcast_dims=(1, 2), deterministic=not train)


class DownsamplerBlock(nn.Module):
    """``concat(conv3×3/2(x) → out-in ch, maxpool2×2(x))`` → BN → ReLU."""

    features: int
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        cin = x.shape[-1]
        if self.features <= cin:
            raise ValueError(f"DownsamplerBlock: features {self.features} must exceed input {cin}")
        y = conv(self.features - cin, 3, 2, dtype=self.dtype, name="conv")(x)
        y = jnp.concatenate([y, max_pool_2x2(x)], axis=-1)
        y = batch_norm(train, self.axis_name, self.dtype, name="bn")(y)
        return nn.relu(y)


class NonBottleneck1D(nn.Module):
    """ERFNet's factorised residual block: (3×1, ReLU, 1×3, BN, ReLU) twice, the second dilated."""

    dilation: int = 1
    dropout: float = 0.0
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        c, d = x.shape[-1], self.dilation
        y = _conv(c, (3, 1), (1, 1), True, self.dtype, "conv3x1_1")(x)
        y = _conv(c, (1, 3), (1, 1), False, self.dtype, "conv1x3_1")(nn.relu(y))
        y = nn.relu(batch_norm(train, self.axis_name, self.dtype, name="bn1")(y))
        y = _conv(c, (3, 1), (d, 1), True, self.dtype, "conv3x1_2")(y)
        y = _conv(c, (1, 3), (1, d), False, self.dtype, "conv1x3_2")(nn.relu(y))
        y = batch_norm(train, self.axis_name, self.dtype, name="bn2")(y)
        y = _dropout(self.dropout, train)(y)
        return nn.relu(y + x)


def _conv(features: int, kernel: tuple[int, int], dilation: tuple[int, int], use_bias: bool,
          dtype: Dtype, name: str) -> Conv:
    """A 'same' conv with a per-axis dilation (``layers.conv`` dilates both axes alike)."""
    pad = tuple(((k - 1) // 2 * r, (k - 1) // 2 * r) for k, r in zip(kernel, dilation, strict=True))
    return Conv(features, kernel, padding=pad, kernel_dilation=dilation, use_bias=use_bias,
                   dtype=dtype, param_dtype=jnp.float32,
                   kernel_init=nn.initializers.kaiming_normal(), name=name)


class PSPDecoder(nn.Module):
    """Pyramid pooling (adaptive bins ``bins``) + 3×3 fuse + dropout + 1×1 classifier."""

    num_classes: int
    bins: Sequence[int] = (1, 2, 4, 8)
    branch_width: int = 32
    fuse_width: int = 256
    dropout: float = 0.1
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        size = x.shape[1:3]
        kw = dict(axis_name=self.axis_name, dtype=self.dtype)
        feats = [x]
        for b in self.bins:
            y = adaptive_avg_pool(x, (b, b))
            y = ConvBNReLU(self.branch_width, 1, name=f"pool{b}", **kw)(y, train)
            feats.append(resize(y, size, "bilinear"))
        y = ConvBNReLU(self.fuse_width, 3, name="fuse", **kw)(jnp.concatenate(feats, -1), train)
        y = _dropout(self.dropout, train)(y)
        return conv(self.num_classes, 1, use_bias=True, dtype=self.dtype, name="classifier")(y)


class ERFPSPNet(nn.Module):
    """``ERFPSPNet(num_classes)(x_normalised, train) -> (logits at 1/8, ())``.

    ``dropout`` holds the encoder's two rates (the 64-channel and 128-channel blocks);
    ``decoder_dropout`` the PSP head's.
    """

    num_classes: int
    dropout: tuple[float, float] = (0.03, 0.3)
    decoder_dropout: float = 0.1
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, tuple]:
        kw = dict(axis_name=self.axis_name, dtype=self.dtype)
        p64, p128 = self.dropout
        x = x.astype(self.dtype)
        x = DownsamplerBlock(16, name="down1", **kw)(x, train)
        x = DownsamplerBlock(64, name="down2", **kw)(x, train)
        for i in range(5):
            x = NonBottleneck1D(1, p64, name=f"nb64_{i}", **kw)(x, train)
        x = DownsamplerBlock(128, name="down3", **kw)(x, train)
        for i, d in enumerate(DILATIONS * 2):
            x = NonBottleneck1D(d, p128, name=f"nb128_{i}", **kw)(x, train)
        logits = PSPDecoder(self.num_classes, dropout=self.decoder_dropout, name="psp", **kw)(
            x, train)
        return logits, ()


@register("erfpspnet")
def _erfpspnet(num_classes: int, backbone: str = "resnet18", width: int = 128,
               axis_name: str | None = None, dtype: Dtype = jnp.float32) -> ERFPSPNet:
    """Registry factory; ERF-PSPNet has fixed widths, so ``backbone``/``width`` are unused."""
    del backbone, width
    return ERFPSPNet(num_classes=num_classes, axis_name=axis_name, dtype=dtype)
