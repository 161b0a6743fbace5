"""sfs_jax.models.ops against NumPy loop references (and PyTorch where it has the same op)."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax.models import ops

# ------------------------------------------------------------------ max pool with argmax / unpool


def _np_pool_argmax(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    b, h, w, c = x.shape
    h2, w2 = -(-h // 2), -(-w // 2)
    pooled = np.zeros((b, h2, w2, c), x.dtype)
    idx = np.zeros((b, h2, w2, c), np.int32)
    for n, i, j, ch in itertools.product(range(b), range(h2), range(w2), range(c)):
        best, arg = -np.inf, -1
        for pos, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            y, xx = 2 * i + dy, 2 * j + dx
            if y < h and xx < w and x[n, y, xx, ch] > best:  # strict '>': first maximum wins
                best, arg = x[n, y, xx, ch], pos
        pooled[n, i, j, ch], idx[n, i, j, ch] = best, arg
    return pooled, idx


def _np_unpool(p: np.ndarray, idx: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    b, h2, w2, c = p.shape
    out = np.zeros((b, 2 * h2, 2 * w2, c), p.dtype)
    for n, i, j, ch in itertools.product(range(b), range(h2), range(w2), range(c)):
        dy, dx = divmod(int(idx[n, i, j, ch]), 2)
        out[n, 2 * i + dy, 2 * j + dx, ch] = p[n, i, j, ch]
    return out[:, : size[0], : size[1]]


@pytest.mark.parametrize("shape", [(2, 6, 8, 3), (1, 7, 9, 2), (2, 5, 4, 1), (1, 1, 3, 2)])
def test_max_pool_with_argmax_and_unpool_match_numpy(shape):
    rng = np.random.default_rng(0)
    # Small integers: many ties inside windows, which must resolve to the first maximum.
    x = rng.integers(-2, 3, size=shape).astype(np.float32)
    pooled, idx = jax.jit(ops.max_pool_with_argmax)(jnp.asarray(x))
    ref_p, ref_i = _np_pool_argmax(x)
    np.testing.assert_array_equal(np.asarray(pooled), ref_p)
    np.testing.assert_array_equal(np.asarray(idx), ref_i)
    assert idx.dtype == jnp.int32
    un = jax.jit(ops.max_unpool, static_argnums=2)(pooled, idx, shape[1:3])
    np.testing.assert_array_equal(np.asarray(un), _np_unpool(ref_p, ref_i, shape[1:3]))


def test_all_equal_window_picks_top_left():
    pooled, idx = ops.max_pool_with_argmax(jnp.ones((1, 4, 4, 1)))
    assert np.all(np.asarray(idx) == 0) and np.all(np.asarray(pooled) == 1)


def test_pool_unpool_matches_torch_ceil_mode():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    x = rng.normal(size=(2, 7, 9, 3)).astype(np.float32)
    tx = torch.from_numpy(x.transpose(0, 3, 1, 2))
    tp, ti = torch.nn.functional.max_pool2d(tx, 2, 2, ceil_mode=True, return_indices=True)
    tu = torch.nn.functional.max_unpool2d(tp, ti, 2, 2, output_size=(7, 9))
    pooled, idx = ops.max_pool_with_argmax(jnp.asarray(x))
    np.testing.assert_array_equal(np.asarray(pooled), tp.numpy().transpose(0, 2, 3, 1))
    un = ops.max_unpool(pooled, idx, (7, 9))
    np.testing.assert_array_equal(np.asarray(un), tu.numpy().transpose(0, 2, 3, 1))


def test_unpool_rejects_bad_shapes():
    p, i = ops.max_pool_with_argmax(jnp.zeros((1, 6, 6, 1)))
    with pytest.raises(ValueError, match="output_shape"):
        ops.max_unpool(p, i, (9, 6))
    with pytest.raises(ValueError, match="indices shape"):
        ops.max_unpool(p, i[..., :0], (6, 6))


def test_max_pool_with_argmax_gradient_goes_to_the_chosen_maximum_only():
    # Integer values (and an all-zero block, as after a ReLU): ties everywhere.
    x = np.random.default_rng(2).integers(0, 2, size=(1, 5, 3, 2)).astype(np.float32)
    x[:, :2, :2] = 0
    x = jnp.asarray(x)
    g = jax.grad(lambda t: ops.max_pool_with_argmax(t)[0].sum())(x)
    _, idx = ops.max_pool_with_argmax(x)
    expected = ops.max_unpool(jnp.ones(idx.shape), idx, (5, 3))
    np.testing.assert_array_equal(np.asarray(g), np.asarray(expected))


# ------------------------------------------------------------------ local window read


def _np_local_read(q, k, v, window=3):
    b, hh, ww, d = q.shape
    _, h, w, _ = k.shape
    fh, fw = -(-hh // h), -(-ww // w)
    r = window // 2
    out = np.zeros((b, hh, ww, v.shape[-1]), np.float64)
    for n, i, j in itertools.product(range(b), range(hh), range(ww)):
        ci, cj = i // fh, j // fw
        logits, vals = [], []
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                y, x = ci + di, cj + dj
                if 0 <= y < h and 0 <= x < w:  # outside neighbours take no part at all
                    logits.append(q[n, i, j] @ k[n, y, x] / np.sqrt(d))
                    vals.append(v[n, y, x])
        a = np.exp(np.array(logits) - max(logits))
        out[n, i, j] = (a / a.sum()) @ np.array(vals)
    return out


@pytest.mark.parametrize(
    "hw_high, hw_low, window",
    [((8, 10), (4, 5), 3), ((9, 7), (5, 4), 3), ((5, 6), (5, 6), 3), ((7, 9), (4, 5), 5),
     ((3, 2), (1, 1), 3)],
)
def test_local_window_read_matches_numpy_loop(hw_high, hw_low, window):
    rng = np.random.default_rng(3)
    q = rng.normal(size=(2, *hw_high, 4)).astype(np.float32) * 2
    k = rng.normal(size=(2, *hw_low, 4)).astype(np.float32)
    v = rng.normal(size=(2, *hw_low, 3)).astype(np.float32)
    got = jax.jit(ops.local_window_read, static_argnums=3)(q, k, v, window)
    assert got.shape == (2, *hw_high, 3)
    np.testing.assert_allclose(np.asarray(got), _np_local_read(q, k, v, window), atol=1e-5)


def test_local_window_read_masks_border_instead_of_attending_zeros():
    # Equal logits everywhere: a corner reads the plain mean of its 4 in-grid neighbours; attending
    # the 5 zero-padded ones would shrink it by 4/9.
    v = jnp.arange(1.0, 1.0 + 12).reshape(1, 3, 4, 1)
    q = jnp.zeros((1, 6, 8, 2))
    out = ops.local_window_read(q, jnp.zeros((1, 3, 4, 2)), v)
    np.testing.assert_allclose(float(out[0, 0, 0, 0]), np.mean([1, 2, 5, 6]), rtol=1e-6)
    np.testing.assert_allclose(float(out[0, 5, 7, 0]), np.mean([7, 8, 11, 12]), rtol=1e-6)
    np.testing.assert_allclose(float(out[0, 2, 2, 0]), np.mean([1, 2, 3, 5, 6, 7, 9, 10, 11]),
                               rtol=1e-6)


def test_local_window_read_gradients_are_finite():
    rng = np.random.default_rng(4)
    args = [jnp.asarray(rng.normal(size=s).astype(np.float32))
            for s in ((1, 5, 5, 2), (1, 3, 3, 2), (1, 3, 3, 2))]
    grads = jax.grad(lambda *a: ops.local_window_read(*a).sum(), argnums=(0, 1, 2))(*args)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)


def test_local_window_read_rejects_unrelated_sizes():
    with pytest.raises(ValueError, match="integer stride"):
        ops.local_window_read(jnp.zeros((1, 7, 4, 2)), jnp.zeros((1, 5, 2, 2)),
                              jnp.zeros((1, 5, 2, 1)))
    with pytest.raises(ValueError, match="odd"):
        ops.local_window_read(jnp.zeros((1, 4, 4, 2)), jnp.zeros((1, 2, 2, 2)),
                              jnp.zeros((1, 2, 2, 1)), window=2)


# ------------------------------------------------------------------ pooling helpers


@pytest.mark.parametrize("shape", [(1, 6, 8, 2), (2, 7, 5, 3), (1, 1, 1, 1)])
def test_avg_pool_2x2_averages_valid_pixels_only(shape):
    x = np.random.default_rng(6).normal(size=shape).astype(np.float32)
    b, h, w, c = shape
    ref = np.zeros((b, -(-h // 2), -(-w // 2), c), np.float32)
    for i, j in itertools.product(range(ref.shape[1]), range(ref.shape[2])):
        ref[:, i, j] = x[:, 2 * i:2 * i + 2, 2 * j:2 * j + 2].mean(axis=(1, 2))
    np.testing.assert_allclose(np.asarray(ops.avg_pool_2x2(jnp.asarray(x))), ref, atol=1e-6)


def test_max_pool_2x2_matches_torch_ceil_mode():
    torch = pytest.importorskip("torch")
    x = np.random.default_rng(7).normal(size=(1, 7, 10, 2)).astype(np.float32)
    ref = torch.nn.functional.max_pool2d(torch.from_numpy(x.transpose(0, 3, 1, 2)), 2, 2,
                                         ceil_mode=True)
    got = ops.max_pool_2x2(jnp.asarray(x))
    np.testing.assert_array_equal(np.asarray(got), ref.numpy().transpose(0, 2, 3, 1))
