"""BatchNorm whose training pass has a hand-written backward: two fused reductions and one pass.

``flax.linen.BatchNorm`` differentiated by autodiff computes the batch statistics' cotangents
through the chain ``var = E[x²] − E[x]²``, ``y = (x − mean)·rsqrt(var + eps)·scale + bias``,
which XLA's CPU backend runs as several passes over the feature map. The closed form is

    dscale = Σ dy·x̂,   dbias = Σ dy,   dx = scale·rsqrt(var + eps)·(dy − ⟨dy⟩ − x̂·⟨dy·x̂⟩)

(``x̂`` the normalised input, ``⟨·⟩`` the mean over the batch, synchronised over ``axis_name``
as the forward's statistics are): one multi-output reduction and one elementwise pass. At the
training step's shapes it is 1.2–3× faster than autodiff's (``docs/BENCHMARKS.md``).

:class:`BatchNorm` is a ``flax.linen.BatchNorm`` (same fields, variables, names, initial values,
running averages and eval path; :mod:`~sfs_jax.models.fold` folds it as before) whose training
call over the last axis goes through :func:`batch_normalize`. Other uses (a mask, axis index
groups, other axes, no scale or bias) and everything inside :func:`autodiff` take flax's own
code. Values equal flax's to float32 rounding; gradients are tested against autodiff of flax's
module (tests/test_batchnorm.py), under ``shard_map`` too.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax.linen.dtypes import canonicalize_dtype
from jax import lax

_autodiff = [False]


@contextlib.contextmanager
def autodiff() -> Iterator[None]:
    """Trace every :class:`BatchNorm` inside the block with flax's code, differentiated by
    autodiff (benchmarks and tests compare the two; a compiled function keeps its form)."""
    previous, _autodiff[0] = _autodiff[0], True
    try:
        yield
    finally:
        _autodiff[0] = previous


def _mean(x: jax.Array, axis_name: str | None) -> jax.Array:
    return x if axis_name is None else lax.pmean(x, axis_name)


def _statistics(x: jax.Array, axis_name: str | None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """float32 batch mean, ``E[x²] − E[x]²`` before clipping, and after (flax's fast variance)."""
    x = x.astype(jnp.promote_types(x.dtype, jnp.float32))
    axes = tuple(range(x.ndim - 1))
    moments = _mean(jnp.stack([x.mean(axes), (x * x).mean(axes)]), axis_name)
    raw = moments[1] - moments[0] * moments[0]
    return moments[0], raw, jnp.maximum(0.0, raw)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def batch_normalize(x: jax.Array, scale: jax.Array, bias: jax.Array, epsilon: float,
                    axis_name: str | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(y, mean, var)``: ``x`` (…×C) normalised with its batch statistics over every axis but
    the last (float32, synchronised over ``axis_name``), scaled and shifted per channel; ``y``
    in float32 (or wider), ``mean`` and the biased ``var`` for the running averages."""
    return _forward(x, scale, bias, epsilon, axis_name)[0]


def _forward(x, scale, bias, epsilon, axis_name):
    mean, raw, var = _statistics(x, axis_name)
    inv = lax.rsqrt(var + epsilon)
    y = (x - mean) * (inv * scale) + bias
    return (y, mean, var), (x, mean, inv, raw > 0, scale, bias)


def _backward(epsilon, axis_name, residuals, cotangents):
    x, mean, inv, unclipped, scale, bias = residuals
    dy, dmean, dvar = cotangents
    wide = jnp.promote_types(x.dtype, jnp.float32)
    dy = dy.astype(wide)
    axes = tuple(range(x.ndim - 1))
    count = x.size // x.shape[-1]
    xhat = (x.astype(wide) - mean) * inv
    dbias = dy.sum(axes)
    dscale = (dy * xhat).sum(axes)
    # Cotangents of the statistics on this device (y's, plus any on the returned mean / var),
    # then, as autodiff of the pmean does, averaged over the devices that share them.
    mean_bar = -scale * inv * dbias + dmean
    var_bar = jnp.where(unclipped, -0.5 * scale * inv * inv * dscale + dvar, 0.0)
    mean_bar, var_bar = _mean(jnp.stack([mean_bar, var_bar]), axis_name)
    dx = (scale * inv) * dy + mean_bar / count + (2.0 / count) * var_bar * (x - mean)
    return dx.astype(x.dtype), dscale.astype(scale.dtype), dbias.astype(bias.dtype)


batch_normalize.defvjp(_forward, _backward)


class BatchNorm(nn.BatchNorm):
    """``flax.linen.BatchNorm`` with the closed-form backward in training (module docstring)."""

    @nn.compact
    def __call__(self, x: jax.Array, use_running_average: bool | None = None, *,
                 mask: jax.Array | None = None) -> jax.Array:
        running = nn.merge_param("use_running_average", self.use_running_average,
                                 use_running_average)
        axis = self.axis if isinstance(self.axis, int) else tuple(self.axis)
        plain = (mask is None and self.axis_index_groups is None and axis in (-1, x.ndim - 1)
                 and self.use_scale and self.use_bias and self.use_fast_variance
                 and self.force_float32_reductions and jnp.issubdtype(x.dtype, jnp.floating))
        if running or not plain or _autodiff[0]:
            return super().__call__(x, use_running_average=use_running_average, mask=mask)
        features = (x.shape[-1],)
        ra_mean = self.variable("batch_stats", "mean",
                                lambda s: jnp.zeros(s, jnp.float32), features)
        ra_var = self.variable("batch_stats", "var", lambda s: jnp.ones(s, jnp.float32), features)
        scale = self.param("scale", self.scale_init, features, self.param_dtype)
        bias = self.param("bias", self.bias_init, features, self.param_dtype)
        initializing = self.is_initializing()
        y, mean, var = batch_normalize(x, scale, bias, float(self.epsilon),
                                       None if initializing else self.axis_name)
        if not initializing:
            ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
            ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * var
        return jnp.asarray(y, canonicalize_dtype(x, scale, bias, dtype=self.dtype))
