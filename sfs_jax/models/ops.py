"""Array operations the comparison networks need and Flax does not have, written jit-friendly.

Everything here is a pure function on NHWC arrays with static shapes: no scatter, no data-dependent
gather, no Python loop over pixels. Window positions are enumerated with static slices and the data
dependence is carried by one-hot masks and einsums, which XLA fuses well and ONNX exporters accept.

* :func:`max_pool_with_argmax` / :func:`max_unpool` — SegNet's 2×2 pooling that remembers where the
  maximum was, and the unpooling that puts values back there.
* :func:`local_window_read` — AFPNet's local memory read: each high-resolution query attends to the
  keys/values of the k×k low-resolution cells around its own cell.
* :func:`avg_pool_2x2`, :func:`max_pool_2x2` — ceil-mode 2×2 pools (the average over valid pixels
  only), so odd sizes give ``ceil(H/2)`` like a stride-2 'same' conv.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# ------------------------------------------------------------------------------------------------
# Max pooling with argmax, and max unpooling (SegNet)
# ------------------------------------------------------------------------------------------------


def _check_nhwc(x: jax.Array, what: str) -> None:
    if x.ndim != 4:
        raise ValueError(f"{what} must be NHWC (4-D), got shape {tuple(x.shape)}")


def max_pool_with_argmax(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """2×2 / stride-2 max pooling that also returns where each maximum was.

    Odd heights/widths are padded at the bottom/right with ``-inf`` (Caffe's ceil mode), so the
    output is ``[B, ceil(H/2), ceil(W/2), C]`` and every window holds at least one real pixel.

    Returns ``(pooled, indices)``; ``indices`` is ``int32`` of the pooled shape with values 0..3,
    the position inside the 2×2 window in row-major order (0 top-left, 1 top-right, 2 bottom-left,
    3 bottom-right). Ties go to the FIRST maximum in that order (``jnp.argmax`` semantics), which
    is what PyTorch's CPU ``max_pool2d(return_indices=True)`` does as well. The gradient of
    ``pooled`` goes to that one position only, as in PyTorch (``jnp.max`` would split it among ties,
    which are common after a ReLU).
    """
    _check_nhwc(x, "max_pool_with_argmax input")
    b, h, w, c = x.shape
    ph, pw = h % 2, w % 2
    if ph or pw:
        x = jnp.pad(x, ((0, 0), (0, ph), (0, pw), (0, 0)), constant_values=-jnp.inf)
    h2, w2 = (h + ph) // 2, (w + pw) // 2
    # [B, h2, 2, w2, 2, C] → [B, h2, w2, C, 4] with the window in row-major (dy, dx) order.
    win = x.reshape(b, h2, 2, w2, 2, c).transpose(0, 1, 3, 5, 2, 4).reshape(b, h2, w2, c, 4)
    idx = jnp.argmax(win, axis=-1).astype(jnp.int32)
    chosen = jnp.arange(4, dtype=jnp.int32) == idx[..., None]
    return jnp.sum(jnp.where(chosen, win, 0), axis=-1), idx


def max_unpool(x: jax.Array, indices: jax.Array, output_shape: Sequence[int]) -> jax.Array:
    """Inverse of :func:`max_pool_with_argmax`: each value goes back to its window position.

    Every other position of the ×2 output is zero. ``output_shape`` is the spatial ``(H, W)`` of
    the tensor that was pooled (odd sizes included); the ×2 result is cropped back to it. Written
    as ``one_hot(indices, 4) * x`` and a reshape, i.e. without a scatter.
    """
    _check_nhwc(x, "max_unpool input")
    if indices.shape != x.shape:
        raise ValueError(f"max_unpool: indices shape {tuple(indices.shape)} != values shape "
                         f"{tuple(x.shape)}")
    b, h2, w2, c = x.shape
    out_h, out_w = int(output_shape[0]), int(output_shape[1])
    if not (2 * h2 - 1 <= out_h <= 2 * h2 and 2 * w2 - 1 <= out_w <= 2 * w2):
        raise ValueError(f"max_unpool: output_shape {(out_h, out_w)} does not match pooled size "
                         f"{(h2, w2)} (expected 2n-1 or 2n)")
    spread = jax.nn.one_hot(indices, 4, dtype=x.dtype) * x[..., None]  # [B, h2, w2, C, 4]
    y = spread.reshape(b, h2, w2, c, 2, 2).transpose(0, 1, 4, 2, 5, 3).reshape(b, 2 * h2, 2 * w2, c)
    return y[:, :out_h, :out_w, :]


# ------------------------------------------------------------------------------------------------
# Local window read (AFPNet's local memory module)
# ------------------------------------------------------------------------------------------------


def neighbourhood(x: jax.Array, window: int = 3) -> jax.Array:
    """``[B, h, w, D] → [B, h, w, window², D]``: every cell's k×k neighbours, zero outside.

    Neighbour ``n = dy·window + dx`` is the cell at offset ``(dy - r, dx - r)``, with
    ``r = window // 2``.
    A pad and ``window²`` static slices (no gather).
    """
    r = window // 2
    h, w = x.shape[1], x.shape[2]
    xp = jnp.pad(x, ((0, 0), (r, r), (r, r), (0, 0)))
    return jnp.stack([xp[:, dy:dy + h, dx:dx + w] for dy in range(window) for dx in range(window)],
                     axis=3)


def neighbourhood_mask(h: int, w: int, window: int = 3) -> np.ndarray:
    """``bool [h, w, window²]``: which neighbours of each cell lie inside the ``h × w`` grid."""
    r = window // 2
    rows = np.arange(h)[:, None] + np.arange(window)[None, :] - r  # [h, window]
    cols = np.arange(w)[:, None] + np.arange(window)[None, :] - r
    ok_r = (rows >= 0) & (rows < h)
    ok_c = (cols >= 0) & (cols < w)
    return (ok_r[:, None, :, None] & ok_c[None, :, None, :]).reshape(h, w, window * window)


def upsample_factor(high: int, low: int, what: str = "size") -> int:
    """The integer stride ``f`` with ``low == ceil(high / f)`` (a stride-f encoder's sizes)."""
    if low <= 0 or high < low:
        raise ValueError(f"local_window_read: high-resolution {what} {high} is smaller than the "
                         f"low-resolution {what} {low}")
    f = -(-high // low)
    if -(-high // f) != low:
        raise ValueError(f"local_window_read: {what}s {high} and {low} are not related by an "
                         f"integer stride (need low == ceil(high / f))")
    return f


def local_window_read(q: jax.Array, k: jax.Array, v: jax.Array, window: int = 3,
                      scale: float | None = None) -> jax.Array:
    """Attention of each high-resolution query over the k×k low-resolution cells around it.

    ``q: [B, H, W, D]`` (high resolution), ``k: [B, h, w, D]``, ``v: [B, h, w, Dv]`` (low
    resolution, ``h == ceil(H / f)`` for an integer stride ``f``, as a stride-2 encoder gives).
    The high-resolution position ``(i, j)`` belongs to the low-resolution cell ``(i // f, j // f)``
    (nearest upsampling) and reads

        out[i, j] = Σ_n softmax_n(scale · q[i, j] · k[nbr_n]) · v[nbr_n]

    over the ``window²`` neighbours of that cell. Neighbours that fall outside the low-resolution
    grid are MASKED out of the softmax (logit ``-inf``) rather than attended as zero vectors, so a
    border query distributes its weight over the real cells only (a corner cell has 4 of 9). The
    cell itself is always inside, so no softmax is empty. ``scale`` defaults to ``1/sqrt(D)``.

    Gather-free: the neighbour stack is a pad and static slices; the queries are reshaped into
    ``[B, h, f, w, f, D]`` blocks so that each block meets its cell's neighbours in one einsum
    (equivalent to nearest-upsampling the patches, without materialising them at ``H × W``).
    Returns ``[B, H, W, Dv]`` in ``v``'s dtype.
    """
    for name, t in (("q", q), ("k", k), ("v", v)):
        _check_nhwc(t, f"local_window_read {name}")
    if window < 1 or window % 2 == 0:
        raise ValueError(f"local_window_read: window must be odd and positive, got {window}")
    b, hh, ww, d = q.shape
    _, h, w, dk = k.shape
    if dk != d or k.shape[0] != b:
        raise ValueError(f"local_window_read: q {tuple(q.shape)} and k {tuple(k.shape)} disagree")
    if v.shape[:3] != k.shape[:3]:
        raise ValueError(f"local_window_read: k {tuple(k.shape)} and v {tuple(v.shape)} disagree")
    fh = upsample_factor(hh, h, "height")
    fw = upsample_factor(ww, w, "width")
    scale = float(d) ** -0.5 if scale is None else scale

    kn = neighbourhood(k, window)  # [B, h, w, N, D]
    vn = neighbourhood(v, window)  # [B, h, w, N, Dv]
    qp = jnp.pad(q, ((0, 0), (0, h * fh - hh), (0, w * fw - ww), (0, 0)))
    qb = qp.reshape(b, h, fh, w, fw, d)
    logits = jnp.einsum("bipjqd,bijnd->bipjqn", qb, kn,
                        preferred_element_type=jnp.float32) * scale
    mask = jnp.asarray(neighbourhood_mask(h, w, window))[None, :, None, :, None, :]
    logits = jnp.where(mask, logits, -jnp.inf)
    attn = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    out = jnp.einsum("bipjqn,bijnd->bipjqd", attn, vn)
    return out.reshape(b, h * fh, w * fw, v.shape[-1])[:, :hh, :ww, :]


# ------------------------------------------------------------------------------------------------
# Pooling helpers
# ------------------------------------------------------------------------------------------------


def avg_pool_2x2(x: jax.Array) -> jax.Array:
    """Ceil-mode 2×2 / stride-2 average pool: ``[B, H, W, C] → [B, ⌈H/2⌉, ⌈W/2⌉, C]``.

    Odd edges are padded and left out of the average (``count_include_pad=False``), so a border
    window of one or two pixels is their plain mean.
    """
    _check_nhwc(x, "avg_pool_2x2 input")
    pad = ((0, x.shape[1] % 2), (0, x.shape[2] % 2))
    return nn.avg_pool(x, window_shape=(2, 2), strides=(2, 2), padding=pad,
                       count_include_pad=False)


def max_pool_2x2(x: jax.Array) -> jax.Array:
    """Ceil-mode 2×2 / stride-2 max pool to ``[B, ⌈H/2⌉, ⌈W/2⌉, C]`` (odd edges padded -inf)."""
    _check_nhwc(x, "max_pool_2x2 input")
    pad = ((0, x.shape[1] % 2), (0, x.shape[2] % 2))
    return nn.max_pool(x, window_shape=(2, 2), strides=(2, 2), padding=pad)
