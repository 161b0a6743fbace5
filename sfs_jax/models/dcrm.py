"""DCRM: the Dynamic Context-based Refinement Module (a per-pixel C×C filter over pooled scores).

Given class scores ``z`` (B×H×W×C):

1. a shallow generator (3×3 ConvBNReLU per width in ``hidden``, then a 1×1 conv with bias to
   C·C channels) predicts a C×C matrix ``W[b,h,w,i,j]`` per pixel;
2. PUDF: ``z`` is max-pooled with window = stride = ``pool`` (bottom/right edge padded with -inf,
   so every H, W works and a partial window holds only real pixels), upsampled back to H×W → ``P``;
3. ``T[b,h,w,i] = Σ_j W[b,h,w,i,j] · P[b,h,w,j]``;
4. ASN ``σ(T) = T − mean_c T`` (adjustments sum to zero over classes; ``asn=False`` skips it);
5. output ``z + σ(T)``.

The generator's last layer starts at zero (kernel and bias), so the module is an exact identity at
initialisation: the refined network starts at the vanilla network's performance. Two static rows:
``filter='conv'`` is the paper's Table 2 ablation (PUDF "replaced with a simple convolution": a
learned ``conv_kernel``×``conv_kernel`` convolution on ``z``, no pooling, ASN kept);
``filter='static'`` keeps the pooling and replaces the generator by one learned C×C matrix shared
by all pixels (not the paper's). Both are zero-initialised.

Memory, not arithmetic, bounds DCRM at full resolution. Written as above, the filter tensor
``W`` (the 1×1 conv's output, C² values per pixel) would be 396 MB in float32 at 640×1280 with
C = 11. It is never formed where shapes are static: :class:`FilterHead` takes the product on the
pooled grid (:mod:`~sfs_jax.models.dcrm_factored`), and large maps run in row bands
(:mod:`~sfs_jax.models.dcrm_tiled`, chosen by size) so that the generator's full-size features
are not kept either. ``placement='head'`` (DCRM at the net's stride) shrinks everything 64× at
stride 8. ``python -m sfs_jax.models --summary`` prints the compiled footprint of both placements.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sfs_jax.models import dcrm_factored, dcrm_tiled
from sfs_jax.models.layers import Conv, ConvBNReLU, Dtype, resize, same_padding

FILTERS = ("dynamic", "static", "conv")
UPSAMPLES = ("bilinear", "nearest")
PLACEMENTS = ("output", "head")


@dataclasses.dataclass(frozen=True)
class DCRMConfig:
    """DCRM hyper-parameters (see :class:`~sfs_jax.models.dcrm.DCRM`); validated on construction."""

    filter: str = "dynamic"
    asn: bool = True
    pool: int = 20
    upsample: str = "bilinear"
    hidden: tuple[int, ...] = (32,)
    conv_kernel: int = 3  # filter='conv': the k of its k×k convolution

    def __post_init__(self) -> None:
        if self.filter not in FILTERS:
            raise ValueError(f"model.dcrm.filter must be one of {FILTERS}, got '{self.filter}'")
        if self.upsample not in UPSAMPLES:
            raise ValueError(
                f"model.dcrm.upsample must be one of {UPSAMPLES}, got '{self.upsample}'")
        if isinstance(self.pool, bool) or not isinstance(self.pool, int) or self.pool < 1:
            raise ValueError(f"model.dcrm.pool must be a positive int, got {self.pool!r}")
        k = self.conv_kernel
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"model.dcrm.conv_kernel must be a positive int, got {k!r}")
        hidden = tuple(self.hidden)
        if not all(isinstance(h, int) and h > 0 for h in hidden):
            raise ValueError(f"model.dcrm.hidden must be positive ints, got {self.hidden!r}")
        object.__setattr__(self, "hidden", hidden)


_DCRM_KEYS = {f.name for f in dataclasses.fields(DCRMConfig)} | {"enabled", "placement"}


def parse_dcrm(dcrm: Mapping[str, Any] | DCRMConfig | None) -> tuple[DCRMConfig | None, str]:
    """``None`` / a mapping of ``config.model.dcrm``'s keys / a DCRMConfig → (config, placement).

    ``enabled=False`` gives ``(None, placement)``; an unknown key is a ``ValueError`` naming it.
    """
    if dcrm is None:
        return None, "output"
    if isinstance(dcrm, DCRMConfig):
        return dcrm, "output"
    values = dict(dcrm.items())
    unknown = sorted(set(values) - _DCRM_KEYS)
    if unknown:
        raise ValueError(f"unknown model.dcrm key(s) {unknown} (known: {sorted(_DCRM_KEYS)})")
    placement = values.pop("placement", "output")
    if placement not in PLACEMENTS:
        raise ValueError(f"model.dcrm.placement must be one of {PLACEMENTS}, got '{placement}'")
    if not values.pop("enabled", True):
        return None, placement
    if "hidden" in values:
        values["hidden"] = tuple(values["hidden"])
    return DCRMConfig(**values), placement


def pudf_pool(z: jax.Array, pool: int, upsample: str = "bilinear") -> jax.Array:
    """Max-pool NHWC ``z`` with window = stride = ``pool`` and resize back to its H×W.

    The grid is ``ceil(H/pool) × ceil(W/pool)``; bottom/right windows that overhang the image are
    padded with -inf, so they take the max of their real pixels only. Upsampling uses half-pixel
    centres (PyTorch ``align_corners=False``) without antialiasing.
    """
    if upsample not in UPSAMPLES:
        raise ValueError(f"DCRM upsample must be one of {UPSAMPLES}, got '{upsample}'")
    return resize(dcrm_tiled.pool_grid(z, pool), (z.shape[1], z.shape[2]), upsample)


def dynamic_filter(w: jax.Array, p: jax.Array) -> jax.Array:
    """``T[..., i] = Σ_j W[..., i*C + j] · P[..., j]`` for a flat per-pixel filter ``w`` (…×C²)."""
    c = p.shape[-1]
    return jnp.einsum("...ij,...j->...i", w.reshape(*w.shape[:-1], c, c), p)


def asn(t: jax.Array) -> jax.Array:
    """Adjustment-score normalisation: subtract the per-pixel mean over classes."""
    return t - jnp.mean(t, axis=-1, keepdims=True)


class FilterHead(nn.Module):
    """The generator's last layer (1×1 conv with bias to C·C, zero-initialised) applied to PUDF's
    ``P = upsample(pooled)``: ``T = (h·kernel + bias)·P`` per pixel.

    Parameters are exactly an ``nn.Conv``'s (``kernel`` 1×1×K×C², ``bias`` C²). With static
    shapes the product is taken on the pooled grid (:mod:`~sfs_jax.models.dcrm_factored`: the
    C² filter tensor is never formed, and the training step's backward is ~2.7× cheaper). A
    symbolic (export-time polymorphic) shape, or a converter's trace (``dcrm_tiled.untiled``),
    forms it, with the bias applied as its own C×C matrix (adding it to the conv's output first
    made XLA materialise the filter tensor twice).
    """

    num_classes: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, h: jax.Array, pooled: jax.Array, upsample: str) -> jax.Array:
        c = self.num_classes
        kernel = self.param("kernel", nn.initializers.zeros, (1, 1, h.shape[-1], c * c),
                            jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c * c,), jnp.float32)
        if all(isinstance(d, int) for d in h.shape) and not dcrm_tiled.plain_form():
            return dcrm_factored.factored_filter(h, kernel[0, 0], bias, pooled, upsample)
        p = resize(pooled, h.shape[1:3], upsample)
        w = jnp.einsum("...k,kn->...n", h, kernel[0, 0].astype(self.dtype))
        return dynamic_filter(w, p) + jnp.einsum("ij,...j->...i",
                                                 bias.reshape(c, c).astype(self.dtype), p)


class DCRM(nn.Module):
    """``DCRM(num_classes)(z, train) -> z + σ(T)``; an exact identity at initialisation."""

    num_classes: int
    filter: str = "dynamic"
    asn: bool = True
    pool: int = 20
    upsample: str = "bilinear"
    hidden: Sequence[int] = (32,)
    conv_kernel: int = 3
    axis_name: str | None = None
    dtype: Dtype = jnp.float32
    #: Rows per band of the tiled computation (:mod:`sfs_jax.models.dcrm_tiled`); ``None``
    #: chooses by size (untiled where the filter tensor is small), ``0`` never tiles.
    tile: int | None = None

    @nn.compact
    def __call__(self, z: jax.Array, train: bool = False) -> jax.Array:
        c = self.num_classes
        if z.shape[-1] != c:
            raise ValueError(f"DCRM expects {c} classes in the last axis, got shape {z.shape}")
        DCRMConfig(self.filter, self.asn, self.pool, self.upsample, tuple(self.hidden),
                   self.conv_kernel)  # checks
        if self.filter != "conv" and dcrm_tiled.use_tiles(z.shape, self.tile, self.dtype, train):
            return dcrm_tiled.tiled_dcrm(self, z, train, self.tile)
        x = z.astype(self.dtype)
        if self.filter == "conv":  # no pooling: a learned k×k convolution on the scores
            k = int(self.conv_kernel)
            t = Conv(c, (k, k), padding=same_padding(x.shape[1:3], (k, k), (1, 1)),
                     kernel_init=nn.initializers.zeros, dtype=self.dtype, name="conv_filter")(x)
        elif self.filter == "dynamic":
            pooled = dcrm_tiled.pool_grid(x, int(self.pool))
            h = x
            for i, width in enumerate(self.hidden):
                h = ConvBNReLU(int(width), 3, axis_name=self.axis_name, dtype=self.dtype,
                               name=f"gen_{i}")(h, train)
            t = FilterHead(c, dtype=self.dtype, name="gen_out")(h, pooled, self.upsample)
        else:
            p = pudf_pool(x, int(self.pool), self.upsample)
            m = self.param("static_filter", nn.initializers.zeros, (c, c), jnp.float32)
            t = jnp.einsum("ij,...j->...i", m.astype(self.dtype), p)
        if self.asn:
            t = asn(t)
        return z + t.astype(z.dtype)
