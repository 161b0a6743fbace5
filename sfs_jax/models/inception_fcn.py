"""An FCN-8s-style segmenter on an Inception-v3 encoder, a comparison net of the paper (Table 3).

The paper lists an "Inception-v3" segmentation network without saying how its decoder was built, so
the source of that entry is unclear; this module is our construction in the FCN-8s manner (Long et
al., 2015): 1×1 class-score convolutions on the encoder's stride-8, 16 and 32 features, summed while
upsampling (the coarser score is resized bilinearly to the finer one's exact shape and added),
logits at stride 8, no auxiliary heads. FCN-8s learns its ×2 upsampling; bilinear is used here.

Encoder: torchvision's ``inception_v3`` (layer names and channel widths alike, ``BasicConv2d`` =
conv without bias + BN(eps 1e-3) + ReLU) — stem to 192 channels at stride 8 (35×35 for a 299 input),
Mixed_5b-5d (288 ch, stride 8), Mixed_6a-6e (768 ch, stride 16), Mixed_7a-7c (2048 ch, stride 32).
Every convolution and pool is 'SAME'-padded (torchvision's stem and reductions are unpadded), so
any input size gives ``ceil(H / s)`` features. ``width_mult`` scales every width (1.0 = faithful).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfs_jax.models import register
from sfs_jax.models.layers import Conv, Dtype, conv, resize, same_padding


class BasicConv(nn.Module):
    """torchvision's ``BasicConv2d``: 'SAME' conv (no bias) → BatchNorm(eps 1e-3) → ReLU."""

    features: int
    kernel: Sequence[int] = (1, 1)
    strides: int = 1
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        kernel, strides = tuple(self.kernel), (self.strides, self.strides)
        x = Conv(self.features, kernel, strides=strides,
                 padding=same_padding(x.shape[1:3], kernel, strides), use_bias=False,
                 dtype=self.dtype, param_dtype=jnp.float32,
                 kernel_init=nn.initializers.truncated_normal(0.1), name="conv")(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-3,
                         axis_name=self.axis_name if train else None, dtype=self.dtype,
                         param_dtype=jnp.float32, name="bn")(x)
        return nn.relu(x)


def _avg3(x: jax.Array) -> jax.Array:
    # torchvision: F.avg_pool2d(x, 3, stride=1, padding=1), count_include_pad=True.
    return nn.avg_pool(x, window_shape=(3, 3), strides=(1, 1), padding=((1, 1), (1, 1)),
                       count_include_pad=True)


def _max3s2(x: jax.Array) -> jax.Array:
    return nn.max_pool(x, window_shape=(3, 3), strides=(2, 2), padding="SAME")


class _Block(nn.Module):
    """Base of the Inception blocks: ``c(n)`` scales a width, ``bc`` builds a named BasicConv.

    Width fields of the blocks (``pool_features``, ``channels_7x7``) are torchvision's unscaled
    numbers; ``width_mult`` is applied once, in ``bc``.
    """

    width_mult: float = 1.0
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    def c(self, n: int) -> int:
        return scaled(n, self.width_mult)

    def bc(self, n: int, kernel: Sequence[int], name: str, strides: int = 1) -> BasicConv:
        return BasicConv(self.c(n), tuple(kernel), strides, self.axis_name, self.dtype, name=name)


class InceptionA(_Block):
    pool_features: int = 32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        b1 = self.bc(64, (1, 1), "branch1x1")(x, train)
        b5 = self.bc(48, (1, 1), "branch5x5_1")(x, train)
        b5 = self.bc(64, (5, 5), "branch5x5_2")(b5, train)
        b3 = self.bc(64, (1, 1), "branch3x3dbl_1")(x, train)
        b3 = self.bc(96, (3, 3), "branch3x3dbl_2")(b3, train)
        b3 = self.bc(96, (3, 3), "branch3x3dbl_3")(b3, train)
        bp = self.bc(self.pool_features, (1, 1), "branch_pool")(_avg3(x), train)
        return jnp.concatenate([b1, b5, b3, bp], -1)


class InceptionB(_Block):
    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        b3 = self.bc(384, (3, 3), "branch3x3", strides=2)(x, train)
        bd = self.bc(64, (1, 1), "branch3x3dbl_1")(x, train)
        bd = self.bc(96, (3, 3), "branch3x3dbl_2")(bd, train)
        bd = self.bc(96, (3, 3), "branch3x3dbl_3", strides=2)(bd, train)
        return jnp.concatenate([b3, bd, _max3s2(x)], -1)


class InceptionC(_Block):
    channels_7x7: int = 128

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        c7 = self.channels_7x7
        b1 = self.bc(192, (1, 1), "branch1x1")(x, train)
        b7 = self.bc(c7, (1, 1), "branch7x7_1")(x, train)
        b7 = self.bc(c7, (1, 7), "branch7x7_2")(b7, train)
        b7 = self.bc(192, (7, 1), "branch7x7_3")(b7, train)
        bd = self.bc(c7, (1, 1), "branch7x7dbl_1")(x, train)
        bd = self.bc(c7, (7, 1), "branch7x7dbl_2")(bd, train)
        bd = self.bc(c7, (1, 7), "branch7x7dbl_3")(bd, train)
        bd = self.bc(c7, (7, 1), "branch7x7dbl_4")(bd, train)
        bd = self.bc(192, (1, 7), "branch7x7dbl_5")(bd, train)
        bp = self.bc(192, (1, 1), "branch_pool")(_avg3(x), train)
        return jnp.concatenate([b1, b7, bd, bp], -1)


class InceptionD(_Block):
    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        b3 = self.bc(192, (1, 1), "branch3x3_1")(x, train)
        b3 = self.bc(320, (3, 3), "branch3x3_2", strides=2)(b3, train)
        b7 = self.bc(192, (1, 1), "branch7x7x3_1")(x, train)
        b7 = self.bc(192, (1, 7), "branch7x7x3_2")(b7, train)
        b7 = self.bc(192, (7, 1), "branch7x7x3_3")(b7, train)
        b7 = self.bc(192, (3, 3), "branch7x7x3_4", strides=2)(b7, train)
        return jnp.concatenate([b3, b7, _max3s2(x)], -1)


class InceptionE(_Block):
    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        b1 = self.bc(320, (1, 1), "branch1x1")(x, train)
        b3 = self.bc(384, (1, 1), "branch3x3_1")(x, train)
        b3 = jnp.concatenate([self.bc(384, (1, 3), "branch3x3_2a")(b3, train),
                              self.bc(384, (3, 1), "branch3x3_2b")(b3, train)], -1)
        bd = self.bc(448, (1, 1), "branch3x3dbl_1")(x, train)
        bd = self.bc(384, (3, 3), "branch3x3dbl_2")(bd, train)
        bd = jnp.concatenate([self.bc(384, (1, 3), "branch3x3dbl_3a")(bd, train),
                              self.bc(384, (3, 1), "branch3x3dbl_3b")(bd, train)], -1)
        bp = self.bc(192, (1, 1), "branch_pool")(_avg3(x), train)
        return jnp.concatenate([b1, b3, bd, bp], -1)


def scaled(n: int, width_mult: float) -> int:
    """A width scaled by ``width_mult`` (at least 1)."""
    return max(1, int(round(n * width_mult)))


class InceptionV3(nn.Module):
    """Inception-v3 features: ``{'s8': Mixed_5d, 's16': Mixed_6e, 's32': Mixed_7c}``."""

    width_mult: float = 1.0
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> dict[str, jax.Array]:
        m = self.width_mult
        kw = dict(width_mult=m, axis_name=self.axis_name, dtype=self.dtype)

        def bc(n: int, k: int, name: str, strides: int = 1) -> BasicConv:
            return BasicConv(scaled(n, m), (k, k), strides, self.axis_name, self.dtype, name=name)

        x = x.astype(self.dtype)
        x = bc(32, 3, "Conv2d_1a_3x3", strides=2)(x, train)
        x = bc(32, 3, "Conv2d_2a_3x3")(x, train)
        x = bc(64, 3, "Conv2d_2b_3x3")(x, train)
        x = _max3s2(x)
        x = bc(80, 1, "Conv2d_3b_1x1")(x, train)
        x = bc(192, 3, "Conv2d_4a_3x3")(x, train)
        x = _max3s2(x)
        x = InceptionA(pool_features=32, name="Mixed_5b", **kw)(x, train)
        x = InceptionA(pool_features=64, name="Mixed_5c", **kw)(x, train)
        s8 = InceptionA(pool_features=64, name="Mixed_5d", **kw)(x, train)
        x = InceptionB(name="Mixed_6a", **kw)(s8, train)
        stage6 = (("Mixed_6b", 128), ("Mixed_6c", 160), ("Mixed_6d", 160), ("Mixed_6e", 192))
        for name, c7 in stage6:
            x = InceptionC(channels_7x7=c7, name=name, **kw)(x, train)
        s16 = x
        x = InceptionD(name="Mixed_7a", **kw)(s16, train)
        x = InceptionE(name="Mixed_7b", **kw)(x, train)
        s32 = InceptionE(name="Mixed_7c", **kw)(x, train)
        return {"s8": s8, "s16": s16, "s32": s32}


class InceptionFCN(nn.Module):
    """``InceptionFCN(num_classes)(x_normalised, train) -> (logits at 1/8, ())`` (FCN-8s fusion)."""

    num_classes: int
    width_mult: float = 1.0
    axis_name: str | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, tuple]:
        feats = InceptionV3(self.width_mult, self.axis_name, self.dtype, name="backbone")(x, train)
        score = None
        for s in ("s32", "s16", "s8"):
            # FCN zero-initialises its score layers; a small normal init keeps gradients flowing
            # into the backbone from the first step.
            here = conv(self.num_classes, 1, use_bias=True, dtype=self.dtype, name=f"score_{s}",
                        kernel_init=nn.initializers.normal(0.01))(feats[s])
            score = here if score is None else here + resize(score, here.shape[1:3], "bilinear")
        return score, ()


@register("inception_fcn")
def _inception_fcn(num_classes: int, backbone: str = "resnet18", width: int = 128,
                   axis_name: str | None = None, dtype: Dtype = jnp.float32) -> InceptionFCN:
    """Registry factory at the faithful widths (``backbone``/``width`` do not apply)."""
    del backbone, width
    return InceptionFCN(num_classes=num_classes, axis_name=axis_name, dtype=dtype)
