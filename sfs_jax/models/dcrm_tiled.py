"""DCRM computed in row tiles, so that the per-pixel C×C filter never exists as a whole.

The module of :mod:`sfs_jax.models.dcrm` as written materialises, at the paper's full-resolution
placement, the generator's hidden features (B×H×W×32) and the per-pixel filter ``W`` (B×H×W×C²:
396 MB in float32 at 640×1280, C = 11), and upsamples the pooled scores ``P`` to B×H×W×C. Here
the image is cut into bands of ``tile`` rows processed one after another in a ``lax.scan``:

* the generator's 3×3 convolutions run on the band plus a halo of one row per layer (rows outside
  the image are the zero padding of a 'same' convolution, and are zeroed again after each hidden
  layer, as the next layer's padding);
* ``P`` for the band is interpolated from the pooled grid directly: the column interpolation is
  applied once to the small pooled grid (B × H/S × W × C), and each band contracts with the few
  pooled rows its interpolation weights touch (the weights are those of ``jax.image.resize``,
  read off by resizing an identity matrix);
* ``W`` exists for one band at a time and is consumed right away: ``T = W·P + B·P``, ASN, and
  ``z + σ(T)`` are written to the output band.

In training, BatchNorm needs each generator layer's statistics over the whole batch before any
band can be normalised: one extra pass per hidden layer accumulates the sums of the pre-BN
features over the bands (again without keeping them), then the output pass normalises with them.
Every band computation is wrapped in ``jax.checkpoint``, so the backward pass recomputes a band
instead of keeping its intermediates: gradients need no full-size intermediate either.

The arithmetic is the reference module's, summed in another order: values and gradients agree
within float32 rounding (tests/test_dcrm_tiled.py). Parameters are declared under the reference
module's names (``gen_i/Conv_0``, ``gen_i/BatchNorm_0``, ``gen_out``, ``static_filter``), so
checkpoints and initial values are the same.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sfs_jax.models.layers import Dtype, conv2d
from sfs_jax.models.pool import max_pool_grid

#: Bytes of the per-band filter tensor (B × tile × W × C²) aimed at when choosing ``tile``:
#: large enough that the per-band loop's overhead is amortised, small enough for the caches.
#: At 640×1280, C = 11, eval, 2-core AMD EPYC: 8-row bands took 219 ms, 3-row (2 MB) 271 ms,
#: 20-row 243 ms, 80-row 298 ms (docs/BENCHMARKS.md).
TILE_BYTES = 6 << 20
#: Sizes below which DCRM runs untiled (``tile=None``), in bytes of the C² filter tensor the
#: materialised form would have (B × H × W × C²). In eval, bands are faster from about this size
#: (1.2× at 8×128×192) and keep 640×1280 in a few MB. In training the untiled form never forms
#: the filter (:mod:`~sfs_jax.models.dcrm_factored`) and skips the bands' statistics pass and
#: recomputation: 2.2× faster at 8×128×192 (``docs/BENCHMARKS.md``); only memory (the
#: generator's full-size features and their gradients) sends large training crops to bands.
UNTILED_BYTES = 16 << 20
TRAIN_UNTILED_BYTES = 1 << 30
BN_MOMENTUM, BN_EPSILON = 0.9, 1e-5


_untiled = [False]


@contextlib.contextmanager
def untiled() -> Iterator[None]:
    """Trace DCRM in its plain form inside the block: no bands, and the filter tensor formed
    rather than the pooled-grid product of :mod:`~sfs_jax.models.dcrm_factored` (for converters:
    jax2onnx 0.12 meets ``custom_jvp_call`` inside ``scan``, and writes an ONNX Einsum that
    onnxruntime 1.x rejects for the pooled-grid product). JAX's tracing caches are keyed on
    the function, not on this switch, so they are cleared on entry and exit: a function traced
    otherwise before (``jax.export`` of the same model) is traced again."""
    previous, _untiled[0] = _untiled[0], True
    jax.clear_caches()
    try:
        yield
    finally:
        _untiled[0] = previous
        jax.clear_caches()


def plain_form() -> bool:
    """Whether DCRM is being traced inside :func:`untiled` (for a converter)."""
    return _untiled[0]


def use_tiles(shape: Sequence[int], tile: int | None, dtype: Dtype = jnp.float32,
              train: bool = False) -> bool:
    """Whether DCRM on scores of ``shape`` runs tiled: always for an explicit ``tile > 0``,
    never for ``tile == 0``, and for ``None`` where the whole filter tensor would pass
    :data:`UNTILED_BYTES` (:data:`TRAIN_UNTILED_BYTES` in training). Never inside
    :func:`untiled`, nor for a symbolic (export-time polymorphic) shape, whose size cannot be
    compared."""
    if _untiled[0] or not all(isinstance(d, int) for d in shape):
        return False
    if tile is not None:
        return tile > 0
    b, h, w, c = shape
    limit = TRAIN_UNTILED_BYTES if train else UNTILED_BYTES
    return b * h * w * c * c * jnp.dtype(dtype).itemsize > limit


def choose_tile(b: int, h: int, w: int, c: int, itemsize: int = 4,
                budget: int = TILE_BYTES) -> int:
    """Rows per band: about the largest count whose filter tensor (B × rows × W × C²) fits
    ``budget`` (at least 1, at most ``h``), evened out so that the bands split ``h`` as equally
    as they can (the last band overlaps its neighbour by the remainder)."""
    rows = max(1, min(h, budget // max(1, b * w * c * c * itemsize)))
    bands = -(-h // rows)
    return -(-h // bands)


def pool_grid(z: jax.Array, pool: int) -> jax.Array:
    """PUDF's max-pool of NHWC ``z``, window = stride = ``pool``, onto a ``ceil(H/pool) ×
    ceil(W/pool)`` grid: bottom/right windows that overhang the image are padded with -inf
    (flax's padding for a max), so they take the max of their real pixels only.

    With static shapes the windows are a reshape (:func:`~sfs_jax.models.pool.max_pool_grid`,
    whose backward is a compare and a select); a symbolic shape or a converter's trace
    (:func:`untiled`) gets the reduce-window form, which exporters know."""
    h, w = z.shape[1], z.shape[2]
    if all(isinstance(d, int) for d in z.shape) and not _untiled[0]:
        return max_pool_grid(z, pool)
    ph, pw = -(-h // pool), -(-w // pool)
    return nn.max_pool(z, window_shape=(pool, pool), strides=(pool, pool),
                       padding=((0, ph * pool - h), (0, pw * pool - w)))


def interpolation_matrix(n_out: int, n_in: int, method: str,
                         dtype: Dtype = np.float32) -> np.ndarray:
    """``A`` (n_out × n_in) with ``resize(x)[i] = Σ_k A[i, k] · x[k]`` along one axis, exactly
    the weights of ``jax.image.resize(..., method, antialias=False)`` (half-pixel centres),
    computed in ``dtype`` (float64 where the model computes in it)."""
    if n_out == n_in:
        return np.eye(n_in, dtype=dtype)
    with jax.ensure_compile_time_eval():
        eye = jnp.eye(n_in, dtype=dtype)
        a = jax.image.resize(eye, (n_out, n_in), method=method, antialias=False)
    return np.asarray(a)


def _bands(a: np.ndarray, band_start: np.ndarray, tile: int) -> tuple[np.ndarray, np.ndarray]:
    """For bands of ``tile`` output rows starting at ``band_start``: the first input row the
    band's interpolation weights (rows of ``a``, n_out × n_in) touch, and its weights on the
    ``nb`` input rows from there (``nb``: the widest band's span)."""
    n_in = a.shape[1]
    spans = []
    for s in band_start:
        cols = np.nonzero(np.any(a[s:s + tile] != 0, axis=0))[0]
        spans.append((int(cols[0]), int(cols[-1]) + 1) if cols.size else (0, 1))
    nb = max(hi - lo for lo, hi in spans)
    starts = np.array([min(lo, n_in - nb) for lo, _ in spans], np.int32)
    weights = np.stack([a[s:s + tile, lo:lo + nb] for s, lo in zip(band_start, starts,
                                                                    strict=True)])
    return starts, weights.astype(np.float32)


def _mean_over(x: jax.Array, axis_name: str | None) -> jax.Array:
    return x if axis_name is None else lax.pmean(x, axis_name)


class _ConvKernel(nn.Module):
    """Declares a conv kernel where ``nn.Conv`` would (``<parent>/Conv_0/kernel``)."""

    shape: tuple[int, ...]

    @nn.compact
    def __call__(self) -> jax.Array:
        return self.param("kernel", nn.initializers.kaiming_normal(), self.shape, jnp.float32)


class _BatchNormVariables(nn.Module):
    """Declares ``nn.BatchNorm``'s variables (``scale``, ``bias``; ``batch_stats`` mean, var)."""

    features: int

    @nn.compact
    def __call__(self) -> tuple[jax.Array, jax.Array, Any, Any]:
        f = (self.features,)
        mean = self.variable("batch_stats", "mean", lambda s: jnp.zeros(s, jnp.float32), f)
        var = self.variable("batch_stats", "var", lambda s: jnp.ones(s, jnp.float32), f)
        scale = self.param("scale", nn.initializers.ones, f, jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, f, jnp.float32)
        return scale, bias, mean, var


class GeneratorLayer(nn.Module):
    """The variables of one ``ConvBNReLU(features, 3)`` of the generator, nothing computed."""

    features: int

    @nn.compact
    def __call__(self, cin: int) -> tuple[jax.Array, jax.Array, jax.Array, Any, Any]:
        kernel = _ConvKernel((3, 3, cin, self.features), name="Conv_0")()
        return (kernel, *_BatchNormVariables(self.features, name="BatchNorm_0")())


class FilterHeadVariables(nn.Module):
    """The variables of ``dcrm.FilterHead`` (``kernel`` 1×1×K×C², ``bias`` C², zero-initialised)."""

    num_classes: int

    @nn.compact
    def __call__(self, k: int) -> tuple[jax.Array, jax.Array]:
        c2 = self.num_classes * self.num_classes
        kernel = self.param("kernel", nn.initializers.zeros, (1, 1, k, c2), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c2,), jnp.float32)
        return kernel, bias


def tiled_refine(z: jax.Array, layers: Sequence[tuple[jax.Array, ...]],
                 head_kernel: jax.Array | None, head_matrix: jax.Array, *, pool: int,
                 upsample: str, use_asn: bool, train: bool, axis_name: str | None = None,
                 dtype: Dtype = jnp.float32, tile: int | None = None
                 ) -> tuple[jax.Array, list[tuple[jax.Array, jax.Array]]]:
    """``z + σ(T)`` of DCRM on ``z`` (B×H×W×C), band by band; and each layer's batch statistics.

    ``layers``: per generator layer ``(kernel 3×3×Cin×K, bn_scale, bn_bias, running_mean,
    running_var)`` (arrays); ``head_kernel``: the K×C² matrix of the 1×1 conv (``None``: no
    dynamic part, as for the static filter); ``head_matrix``: the C×C matrix applied to ``P``
    at every pixel (the 1×1 conv's bias, or the static filter). In training the layers are
    normalised with the batch statistics (synchronised over ``axis_name``), which are returned
    as ``[(mean, var), …]`` for the running averages; in eval with the running statistics.
    """
    bands = _Bands(z, layers, head_kernel, head_matrix, pool=pool, upsample=upsample,
                   use_asn=use_asn, axis_name=axis_name, dtype=dtype, tile=tile)
    if train:
        stats: list[tuple[jax.Array, jax.Array]] = []
        for i in range(bands.nl):
            stats.append(bands.batch_stats(i, stats))
    else:
        stats = [(layer[3], layer[4]) for layer in layers]
    band = jax.checkpoint(functools.partial(bands.refine, stats=stats))
    if bands.count == 1:
        return band(jnp.int32(0)), stats

    def write(out: jax.Array, t: jax.Array) -> tuple[jax.Array, None]:
        return lax.dynamic_update_slice_in_dim(out, band(t), bands.start[t], axis=1), None

    # The output is the scan's carry, updated in place band by band.
    out, _ = lax.scan(write, jnp.zeros_like(z), jnp.arange(bands.count))
    return out, stats


class _Bands:
    """The row bands of one :func:`tiled_refine` call and the per-band computations."""

    def __init__(self, z: jax.Array, layers: Sequence[tuple[jax.Array, ...]],
                 head_kernel: jax.Array | None, head_matrix: jax.Array, *, pool: int,
                 upsample: str, use_asn: bool, axis_name: str | None, dtype: Dtype,
                 tile: int | None) -> None:
        b, h, w, c = z.shape
        self.z, self.layers, self.nl = z, layers, len(layers)
        self.shape, self.use_asn = (b, h, w, c), use_asn
        self.axis_name, self.dtype = axis_name, dtype
        tile = choose_tile(b, h, w, c, jnp.dtype(dtype).itemsize) if tile is None else int(tile)
        self.tile = tile = max(1, min(tile, h))
        self.count = -(-h // tile)
        # Band t covers rows [s_t, s_t + tile) with s_t = min(t·tile, h − tile): every band lies
        # inside the image (the last one overlaps its neighbour and writes those rows again).
        band_start = np.minimum(np.arange(self.count) * tile, h - tile).astype(np.int32)
        self.start = jnp.asarray(band_start)
        self.span = tile + 2 * self.nl  # a band with its halo
        self.x = x = z.astype(dtype)
        # PUDF: max-pool (partial windows see only real pixels), columns interpolated once on the
        # small pooled grid, rows per band from the few pooled rows the band's weights touch.
        pooled = pool_grid(x, pool)
        ph, pw = pooled.shape[1], pooled.shape[2]
        aw = jnp.asarray(interpolation_matrix(w, pw, upsample), dtype)
        self.pooled_cols = jnp.einsum("sw,bhwc->bhsc", aw, pooled)  # B × ph × W × C
        starts, weights = _bands(interpolation_matrix(h, ph, upsample), band_start, tile)
        self.row_starts, self.row_weights = jnp.asarray(starts), jnp.asarray(weights, dtype)
        self.nb = weights.shape[-1]
        # The input rows of a band with its halo, zero outside the image. Where the image is at
        # least a band with its halo tall, they are sliced from z itself (no padded copy of z).
        self.padded = h < self.span
        nl = self.nl
        self.xsrc = jnp.pad(x, ((0, 0), (nl, nl), (0, 0), (0, 0))) if self.padded else x
        self.kernels = [layer[0].astype(dtype) for layer in layers]
        self.hm = head_matrix.astype(dtype)
        self.hk = None if head_kernel is None else head_kernel.astype(dtype)

    def rows_valid(self, first_row: jax.Array, n: int) -> jax.Array:
        g = first_row + jnp.arange(n)
        return ((g >= 0) & (g < self.shape[1]))[None, :, None, None]

    def slab(self, s0: jax.Array) -> jax.Array:
        """Rows [s0 − nl, s0 + tile + nl) of x, zero outside the image."""
        nl, span, h = self.nl, self.span, self.shape[1]
        if self.padded:
            return lax.dynamic_slice_in_dim(self.xsrc, s0, span, axis=1)
        src = jnp.clip(s0 - nl, 0, h - span)
        rows = lax.dynamic_slice_in_dim(self.xsrc, src, span, axis=1)
        if nl == 0:
            return rows
        rows = jnp.pad(rows, ((0, 0), (nl, nl), (0, 0), (0, 0)))
        rows = lax.dynamic_slice_in_dim(rows, s0 - nl - src + nl, span, axis=1)
        return jnp.where(self.rows_valid(s0 - nl, span), rows, 0)

    def generator(self, s0: jax.Array, upto: int,
                  stats: Sequence[tuple[jax.Array, jax.Array]]) -> jax.Array:
        """The band at row ``s0`` through layers ``< upto`` (normalised with ``stats``), then
        layer ``upto``'s convolution (pre-BN); rows: the band plus ``nl − upto − 1`` halo rows."""
        hcur = self.slab(s0)
        for i in range(upto + 1):
            hcur = conv2d(hcur, self.kernels[i], (1, 1), ((0, 0), (1, 1)))
            if i == upto:
                break
            mean, var = stats[i]
            hcur = _bn_relu(hcur, mean, var, self.layers[i][1], self.layers[i][2], self.dtype)
            halo = self.nl - i - 1
            hcur = jnp.where(self.rows_valid(s0 - halo, self.tile + 2 * halo), hcur, 0)
        return hcur

    def batch_stats(self, upto: int, stats: Sequence[tuple[jax.Array, jax.Array]]
                    ) -> tuple[jax.Array, jax.Array]:
        """Batch mean and (biased) variance of layer ``upto``'s pre-BN features, as flax's
        BatchNorm computes them (float32, ``E[x²] − E[x]²`` clipped at 0)."""
        halo, tile = self.nl - upto - 1, self.tile

        @jax.checkpoint
        def body(carry: tuple[jax.Array, jax.Array], t: jax.Array):
            s0 = self.start[t]
            pre = self.generator(s0, upto, stats)
            pre = lax.slice_in_dim(pre, halo, halo + tile, axis=1).astype(jnp.float32)
            # Rows of an overlapping last band that its neighbour already counted: not again.
            g = s0 + jnp.arange(tile)
            pre = jnp.where((g >= t * tile)[None, :, None, None], pre, 0)
            s1, s2 = carry
            return (s1 + pre.sum((0, 1, 2)), s2 + (pre * pre).sum((0, 1, 2))), None

        k = self.layers[upto][0].shape[-1]
        zeros = jnp.zeros((k,), jnp.float32)
        (s1, s2), _ = lax.scan(body, (zeros, zeros), jnp.arange(self.count))
        b, h, w, _ = self.shape
        count = float(b * h * w)
        mu = _mean_over(jnp.stack([s1 / count, s2 / count]), self.axis_name)
        return mu[0], jnp.maximum(0.0, mu[1] - mu[0] * mu[0])

    def refine(self, t: jax.Array, stats: Sequence[tuple[jax.Array, jax.Array]]) -> jax.Array:
        """``z + σ(T)`` on band ``t`` (B × tile × W × C)."""
        b, _, w, c = self.shape
        nl, tile = self.nl, self.tile
        s0 = self.start[t]
        rows = lax.dynamic_slice_in_dim(self.pooled_cols, self.row_starts[t], self.nb, axis=1)
        # B × tile × W × C: each band row mixes its nb (1–2) pooled rows; written as a sum of
        # broadcast products (XLA lowered the einsum to a dot with a 3-wide minor dimension).
        weights = self.row_weights[t]
        p = sum(weights[None, :, k, None, None] * rows[:, k, None] for k in range(self.nb))
        tt = jnp.einsum("ij,brsj->brsi", self.hm, p)
        if self.hk is not None:
            if nl:
                hid = self.generator(s0, nl - 1, stats)
                mean, var = stats[nl - 1]
                hid = _bn_relu(hid, mean, var, self.layers[nl - 1][1], self.layers[nl - 1][2],
                               self.dtype)
            else:
                hid = lax.dynamic_slice_in_dim(self.x, s0, tile, axis=1)
            wt = jnp.einsum("brsk,kn->brsn", hid, self.hk).reshape(b, tile, w, c, c)
            tt = tt + jnp.einsum("brsij,brsj->brsi", wt, p)
        if self.use_asn:
            tt = tt - jnp.mean(tt, axis=-1, keepdims=True)
        return lax.dynamic_slice_in_dim(self.z, s0, tile, axis=1) + tt.astype(self.z.dtype)


def _bn_relu(x: jax.Array, mean: jax.Array, var: jax.Array, scale: jax.Array, bias: jax.Array,
             dtype: Dtype) -> jax.Array:
    """flax's BatchNorm normalisation (float32 statistics, result in ``dtype``), then ReLU."""
    mul = lax.rsqrt(var + BN_EPSILON) * scale
    y = (x - mean) * mul + bias
    return nn.relu(jnp.asarray(y, dtype))


def tiled_dcrm(module: nn.Module, z: jax.Array, train: bool, tile: int | None = None
               ) -> jax.Array:
    """The body of ``DCRM.__call__`` computed by :func:`tiled_refine`, for a DCRM ``module``
    (called from inside its compact ``__call__``: declares its variables under its names)."""
    c = module.num_classes
    layers, head_kernel = [], None
    if module.filter == "dynamic":
        cin = c
        for i, width in enumerate(module.hidden):
            layers.append(GeneratorLayer(int(width), name=f"gen_{i}")(cin))
            cin = int(width)
        kernel, bias = FilterHeadVariables(c, name="gen_out")(cin)
        head_kernel, head_matrix = kernel[0, 0], bias.reshape(c, c)
    else:
        head_matrix = module.param("static_filter", nn.initializers.zeros, (c, c), jnp.float32)
    arrays = [(k, s, bi, m.value, v.value) for k, s, bi, m, v in layers]
    out, stats = tiled_refine(z, arrays, head_kernel, head_matrix, pool=int(module.pool),
                              upsample=module.upsample, use_asn=module.asn, train=train,
                              axis_name=module.axis_name, dtype=module.dtype, tile=tile)
    if train and not module.is_initializing():
        for (_, _, _, ra_mean, ra_var), (mean, var) in zip(layers, stats, strict=True):
            ra_mean.value = BN_MOMENTUM * ra_mean.value + (1 - BN_MOMENTUM) * mean
            ra_var.value = BN_MOMENTUM * ra_var.value + (1 - BN_MOMENTUM) * var
    return out
