"""Building blocks shared by every network: conv + BatchNorm + ReLU, resizing, input normalisation.

Kept in one place so that every model normalises images the same way, every BatchNorm honours the
same ``axis_name`` (synchronised statistics across devices) and every upsampling is export-friendly
(``antialias=False``, which jax2onnx requires).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfs_jax.models.conv import CONV_METHODS, choose_conv, conv2d, conv_method

__all__ = ["CONV_METHODS", "DTYPES", "IMAGENET_MEAN", "IMAGENET_STD", "Conv", "ConvBNReLU", "Dtype",
           "adaptive_avg_pool", "batch_norm", "choose_conv", "conv", "conv2d", "conv_method",
           "dtype_from_name", "normalize_images", "resize", "same_padding", "upsample_nearest"]

Dtype = Any
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}


def dtype_from_name(dtype: Dtype | str, key: str = "dtype") -> Any:
    """A dtype name (``float32``, ``bfloat16``, ``float16``) as a JAX dtype; dtypes pass through;
    an unknown name is an error naming ``key``."""
    if not isinstance(dtype, str):
        return dtype
    if dtype not in DTYPES:
        raise ValueError(f"config key '{key}' must be one of {', '.join(DTYPES)}, got '{dtype}'")
    return DTYPES[dtype]

# ImageNet statistics, as torchvision's pretrained ResNets expect them (RGB, 0..255 scale).
IMAGENET_MEAN = (0.485 * 255.0, 0.456 * 255.0, 0.406 * 255.0)
IMAGENET_STD = (0.229 * 255.0, 0.224 * 255.0, 0.225 * 255.0)


def normalize_images(images: jax.Array, dtype: Dtype = jnp.float32) -> jax.Array:
    """RGB images (uint8 0..255, or float on the same 0..255 scale) → ImageNet-normalised floats.

    Images travel as uint8 all the way from disk to here, so the host never ships 4× the bytes.
    """
    x = images.astype(jnp.float32)
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
    std = jnp.asarray(IMAGENET_STD, jnp.float32)
    return ((x - mean) / std).astype(dtype)


def resize(x: jax.Array, size: Sequence[int], method: str = "bilinear") -> jax.Array:
    """Resize NHWC ``x`` to spatial ``size`` (h, w) without antialiasing (exportable to ONNX)."""
    h, w = int(size[0]), int(size[1])
    if x.shape[1] == h and x.shape[2] == w:
        return x
    with jax.named_scope("resize"):  # profiles group by scope
        return jax.image.resize(x, (x.shape[0], h, w, x.shape[3]), method=method, antialias=False)


def upsample_nearest(x: jax.Array, factor: int) -> jax.Array:
    """Exact nearest-neighbour ×factor upsampling by repetition (no interpolation arithmetic)."""
    return jnp.repeat(jnp.repeat(x, factor, axis=1), factor, axis=2)


def batch_norm(
    train: bool,
    axis_name: str | None = None,
    dtype: Dtype = jnp.float32,
    name: str | None = None,
    scale_init: Any = nn.initializers.ones,
) -> nn.BatchNorm:
    """BatchNorm with PyTorch's defaults (momentum 0.1 ⇒ flax momentum 0.9, eps 1e-5).

    ``axis_name`` synchronises batch statistics across devices under ``shard_map`` / ``pmap``.
    """
    return nn.BatchNorm(
        use_running_average=not train,
        momentum=0.9,
        epsilon=1e-5,
        axis_name=axis_name if train else None,
        dtype=dtype,
        param_dtype=jnp.float32,
        scale_init=scale_init,
        name=name,
    )


# -- convolution: one module, the formulation chosen by shape (models/conv.py) ------------------

class Conv(nn.Module):
    """A 2-D convolution with ``flax.linen.Conv``'s parameters (``kernel`` HWIO, ``bias``), names
    and initialisation, computed by :func:`conv2d` (formulation chosen by shape).

    Named ``Conv`` on purpose: unnamed instances are ``Conv_0, Conv_1, …`` exactly like Flax's,
    so parameter trees, checkpoints and the torchvision name mapping are unchanged.
    """

    features: int
    kernel_size: tuple[int, int] = (3, 3)
    strides: tuple[int, int] = (1, 1)
    padding: tuple[tuple[int, int], tuple[int, int]] = ((0, 0), (0, 0))
    kernel_dilation: tuple[int, int] = (1, 1)
    feature_group_count: int = 1
    use_bias: bool = True
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    kernel_init: Any = nn.initializers.lecun_normal()
    bias_init: Any = nn.initializers.zeros

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        groups = int(self.feature_group_count)
        cin = x.shape[-1]
        if cin % groups:
            raise ValueError(f"Conv: {cin} input channels are not divisible by {groups} groups")
        kh, kw = self.kernel_size
        kernel = self.param("kernel", self.kernel_init, (kh, kw, cin // groups, self.features),
                            self.param_dtype)
        x = x.astype(self.dtype)
        y = conv2d(x, kernel.astype(self.dtype), self.strides, self.padding,
                   self.kernel_dilation, groups)
        if self.use_bias:
            bias = self.param("bias", self.bias_init, (self.features,), self.param_dtype)
            y = y + bias.astype(self.dtype)
        return y


def same_padding(size: Sequence[int], kernel: Sequence[int], strides: Sequence[int]
                 ) -> tuple[tuple[int, int], ...]:
    """Flax/TensorFlow ``padding='SAME'`` made explicit for :class:`Conv`: output ``ceil(n/s)``,
    the odd pixel of padding at the end."""
    pads = []
    for n, k, s in zip(size, kernel, strides, strict=True):
        total = max((-(-int(n) // int(s)) - 1) * int(s) + int(k) - int(n), 0)
        pads.append((total // 2, total - total // 2))
    return tuple(pads)


def conv(
    features: int,
    kernel: int | Sequence[int] = 3,
    strides: int = 1,
    dilation: int = 1,
    use_bias: bool = False,
    dtype: Dtype = jnp.float32,
    name: str | None = None,
    kernel_init: Any = nn.initializers.kaiming_normal(),
    groups: int = 1,
) -> Conv:
    """A 'same'-padded convolution with PyTorch's symmetric padding ((k-1)//2 · dilation)."""
    ks = (kernel, kernel) if isinstance(kernel, int) else tuple(kernel)
    pad = tuple(((k - 1) // 2 * dilation, (k - 1) // 2 * dilation) for k in ks)
    return Conv(
        features,
        ks,
        strides=(strides, strides),
        padding=pad,
        kernel_dilation=(dilation, dilation),
        use_bias=use_bias,
        dtype=dtype,
        param_dtype=jnp.float32,
        kernel_init=kernel_init,
        feature_group_count=groups,
        name=name,
    )


class ConvBNReLU(nn.Module):
    """Conv → BatchNorm → ReLU (the unit every real-time SS network is made of)."""

    features: int
    kernel: int = 3
    strides: int = 1
    dilation: int = 1
    relu: bool = True
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        x = conv(self.features, self.kernel, self.strides, self.dilation, dtype=self.dtype)(x)
        x = batch_norm(train, self.axis_name, self.dtype)(x)
        return nn.relu(x) if self.relu else x


def _adaptive_bins(n: int, out: int) -> jax.Array:
    """(out × n) averaging matrix of PyTorch's adaptive pooling: bin i spans
    ``[floor(i·n/out), ceil((i+1)·n/out))``."""
    rows = []
    for i in range(out):
        start, end = (i * n) // out, -(-((i + 1) * n) // out)
        rows.append([1.0 / (end - start) if start <= k < end else 0.0 for k in range(n)])
    return jnp.asarray(rows, jnp.float32)


def adaptive_avg_pool(x: jax.Array, size: Sequence[int]) -> jax.Array:
    """Average-pool NHWC ``x`` to a static ``size`` (h, w) grid, exactly like PyTorch's
    ``adaptive_avg_pool2d`` (bins may overlap when the grid does not divide the input).

    Computed as two small averaging-matrix contractions (static shapes, jit- and export-friendly).
    """
    ah = _adaptive_bins(x.shape[1], int(size[0])).astype(x.dtype)
    aw = _adaptive_bins(x.shape[2], int(size[1])).astype(x.dtype)
    return jnp.einsum("ih,bhwc,jw->bijc", ah, x, aw)
