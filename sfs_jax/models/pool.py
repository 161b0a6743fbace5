"""Max pooling with a backward pass made of compares and padded adds.

JAX differentiates ``lax.reduce_window`` max through a variadic reduce-window that carries the
argmax as four index tensors; on XLA's CPU backend that backward of ResNet's 3×3 / 2 stem pool
(8×64×96×64) cost about 150 ms of thread time per training step, against 19 ms for PyTorch's
forward with indices. Here the backward recomputes the window's taps (strided slices), sends each
output's gradient to the FIRST maximal tap in row-major window order (PyTorch's tie rule; ties are
common after a ReLU) and scatters it back with the taps' own padding — the same arithmetic as a
convolution's col2im.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax import lax

Pads = tuple[tuple[int, int], tuple[int, int]]


def _taps(xp: jax.Array, window: tuple[int, int], strides: tuple[int, int],
          out_hw: tuple[int, int]) -> list[jax.Array]:
    b, _, _, c = xp.shape
    (kh, kw), (sh, sw), (ho, wo) = window, strides, out_hw
    return [lax.slice(xp, (0, i, j, 0), (b, i + (ho - 1) * sh + 1, j + (wo - 1) * sw + 1, c),
                      (1, sh, sw, 1))
            for i in range(kh) for j in range(kw)]


def _out_hw(x_shape: Sequence[int], window: tuple[int, int], strides: tuple[int, int],
            padding: Pads) -> tuple[int, int]:
    return tuple((int(x_shape[1 + a]) + sum(padding[a]) - window[a]) // strides[a] + 1
                 for a in range(2))


def _pad(x: jax.Array, padding: Pads) -> jax.Array:
    return jnp.pad(x, ((0, 0), padding[0], padding[1], (0, 0)), constant_values=-jnp.inf)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3))
def _max_pool(x: jax.Array, window: tuple[int, int], strides: tuple[int, int],
              padding: Pads) -> jax.Array:
    return lax.reduce_window(x, -jnp.inf, lax.max, (1, *window, 1), (1, *strides, 1),
                             ((0, 0), *padding, (0, 0)))


def _fwd(x, window, strides, padding):
    y = _max_pool(x, window, strides, padding)
    return y, (x, y)


def _bwd(window, strides, padding, residuals, dy):
    x, y = residuals
    b, h, w, c = x.shape
    ho, wo = y.shape[1], y.shape[2]
    hp, wp = h + sum(padding[0]), w + sum(padding[1])
    taken = jnp.zeros(y.shape, bool)
    zero = jnp.zeros((), dy.dtype)
    total = None
    for t, tap in enumerate(_taps(_pad(x, padding), window, strides, (ho, wo))):
        i, j = divmod(t, window[1])
        first = (tap == y) & ~taken
        taken = taken | first
        placed = lax.pad(jnp.where(first, dy, zero), zero,
                         ((0, 0, 0), (i, hp - i - (ho - 1) * strides[0] - 1, strides[0] - 1),
                          (j, wp - j - (wo - 1) * strides[1] - 1, strides[1] - 1), (0, 0, 0)))
        total = placed if total is None else total + placed
    return (total[:, padding[0][0]:padding[0][0] + h, padding[1][0]:padding[1][0] + w, :],)


_max_pool.defvjp(_fwd, _bwd)


def max_pool(x: jax.Array, *, window_shape: Sequence[int], strides: Sequence[int],
             padding: Sequence[tuple[int, int]] = ((0, 0), (0, 0))) -> jax.Array:
    """NHWC max pooling (explicit ``padding`` with -inf), equal to ``flax.linen.max_pool`` in
    value; its gradient goes to the first maximum of each window (row-major), as PyTorch's."""
    window = (int(window_shape[0]), int(window_shape[1]))
    strides = (int(strides[0]), int(strides[1]))
    padding = tuple((int(lo), int(hi)) for lo, hi in padding)
    with jax.named_scope("max_pool"):  # profiles group by scope
        return _max_pool(x, window, strides, padding)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _grid_max(x: jax.Array, pool: int) -> jax.Array:
    return _grid_view(x, pool).max(axis=(2, 4))


def _grid_view(x: jax.Array, pool: int) -> jax.Array:
    """``x`` padded with -inf to whole windows, as B × gh × pool × gw × pool × C (no copy but
    the padding: the windows are a reshape)."""
    b, h, w, c = x.shape
    gh, gw = -(-h // pool), -(-w // pool)
    xp = _pad(x, ((0, gh * pool - h), (0, gw * pool - w)))
    return xp.reshape(b, gh, pool, gw, pool, c)


def _grid_fwd(x, pool):
    y = _grid_max(x, pool)
    return y, (x, y)


def _grid_bwd(pool, residuals, dy):
    x, y = residuals
    b, h, w, c = x.shape
    view = _grid_view(x, pool)
    # Row-major position in the window; the first maximal one takes the gradient.
    order = (jnp.arange(pool)[:, None, None] * pool + jnp.arange(pool)[None, :, None])
    order = order.reshape(1, 1, pool, 1, pool, 1)
    first = jnp.min(jnp.where(view == y[:, :, None, :, None], order, pool * pool),
                    axis=(2, 4), keepdims=True)
    dx = jnp.where(order == first, dy[:, :, None, :, None], jnp.zeros((), dy.dtype))
    return (dx.reshape(b, view.shape[1] * pool, view.shape[3] * pool, c)[:, :h, :w],)


_grid_max.defvjp(_grid_fwd, _grid_bwd)


def max_pool_grid(x: jax.Array, pool: int) -> jax.Array:
    """NHWC max pooling with window = stride = ``pool`` onto a ``ceil(H/pool) × ceil(W/pool)``
    grid, the bottom/right windows padded with -inf (they take the max of their real pixels).

    Equal to ``flax.linen.max_pool`` with that padding in value. The windows do not overlap, so
    they are a reshape of the input: the forward is one reduction and the backward a compare and
    a select over the input's own layout (no strided taps, no index tensors; at DCRM's 20×20
    windows on 8×128×192×11 scores the reduce-window form's backward was 10× slower). The
    gradient goes to each window's first maximum in row-major order, as PyTorch's. A custom VJP:
    reverse mode only (``jax.jvp`` / ``jacfwd`` through it raise), like :func:`max_pool`.
    """
    with jax.named_scope("max_pool_grid"):
        return _grid_max(x, int(pool))
