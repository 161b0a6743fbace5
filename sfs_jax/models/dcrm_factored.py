"""DCRM's dynamic filter applied on the pooled grid, so the per-pixel C×C filter is never formed.

The reference computation forms ``W = h·A + B`` (C² = 121 channels per pixel for C = 11), then
``T = W·P`` with ``P = upsample(pooled)``. Everything after the generator is linear, and the
upsampling is a fixed linear map per axis (``P = R_y · pooled · R_xᵀ``; each output row or column
mixes at most two pooled ones for bilinear, one for nearest), so

    T[y, x, i] = Σ_k h[y, x, k] · Q_k[y, x, i] + (B·P)[y, x, i],   Q_k = upsample(A_k · pooled)

and ``A_k · pooled`` costs nothing on the pooled grid. The columns are interpolated there too;
the rows that share their pooled neighbours (about ``pool`` of them) form a group, and for each
of those neighbours the group is one batched matmul of its hidden features against that pooled
row's ``Q``, scaled by the rows' interpolation weight (no weighted copy of the features is
built). The bias term ``B·P`` is one C×C matrix for every pixel: it is applied on the pooled grid
and resized. Per pixel that is 2·K·C multiply-adds for bilinear instead of K·C² + C², and no
tensor with C² channels exists in the forward or the backward pass (the backward of the
materialised form was what made DCRM's training step slow: benchmarks in
``docs/BENCHMARKS.md``).

The sums run in another order than the reference's: values and gradients agree within float32
rounding (``tests/test_dcrm_factored.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sfs_jax.models.dcrm_tiled import interpolation_matrix


def row_groups(ry: np.ndarray) -> tuple[list[tuple[int, int, int]], int]:
    """Contiguous output rows that read the same pooled rows, for an interpolation matrix ``ry``
    (n_out × n_in): ``([(first_row, end_row, first_pooled_row), …], taps)``, where every row of
    a group has its non-zero weights within ``taps`` pooled rows from ``first_pooled_row``."""
    n_out, n_in = ry.shape
    nonzero = [np.nonzero(row)[0] for row in ry]
    taps = max(int(cols[-1] - cols[0]) + 1 for cols in nonzero if cols.size) if n_in else 1
    first = [min(int(cols[0]) if cols.size else 0, n_in - taps) for cols in nonzero]
    groups, start = [], 0
    for y in range(1, n_out + 1):
        if y == n_out or first[y] != first[start]:
            groups.append((start, y, first[start]))
            start = y
    return groups, taps


def factored_filter(h: jax.Array, kernel: jax.Array, bias: jax.Array, pooled: jax.Array,
                    method: str) -> jax.Array:
    """``T = (h·kernel + bias)·P`` per pixel, ``P`` = ``pooled`` resized to h's H×W.

    ``h``: B×H×W×K hidden features; ``kernel``: K×C² (row ``k`` is the flat C×C matrix
    ``A_k[i, j]`` at ``i·C + j``); ``bias``: C²; ``pooled``: B×h×w×C, the max-pooled scores;
    ``method``: the resize method (``jax.image.resize``'s weights, half-pixel centres).
    Shapes must be static (the grouping is fixed at trace time).
    """
    _, height, width, k = h.shape
    c = pooled.shape[-1]
    exact = np.float64 if h.dtype == jnp.float64 else np.float32  # the weights' own precision
    pooled = pooled.astype(h.dtype)
    rx = jnp.asarray(interpolation_matrix(width, pooled.shape[2], method, exact), h.dtype)
    ry = interpolation_matrix(height, pooled.shape[1], method, exact)
    # The bias is one C×C matrix for every pixel: B·P = resize(B·pooled), all on the small grid.
    bias_term = jnp.einsum("ij,buvj->buvi", bias.reshape(c, c).astype(h.dtype), pooled)
    bias_term = jnp.einsum("yu,xv,buvi->byxi", jnp.asarray(ry, h.dtype), rx, bias_term)
    a = kernel.reshape(k, c, c).astype(h.dtype)
    q = jnp.einsum("kij,buvj->buvki", a, pooled)
    q = jnp.einsum("xv,buvki->bxuki", rx, q)  # columns interpolated: B × W × h × K × C
    groups, taps = row_groups(ry)
    out = []
    for start, end, first in groups:
        rows = h[:, start:end]
        band = None
        for t in range(taps):  # one product per pooled row the group reads, then its weight
            weight = jnp.asarray(ry[start:end, first + t], h.dtype)[None, :, None, None]
            part = jnp.einsum("brxk,bxki->brxi", rows, q[:, :, first + t]) * weight
            band = part if band is None else band + part
        out.append(band)
    return jnp.concatenate(out, axis=1) + bias_term
