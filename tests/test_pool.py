"""models.pool.max_pool and max_pool_grid (DCRM's window = stride pool): values equal Flax's max
pool, gradients go to the first maximum of each window (PyTorch's rule), checked against a NumPy
loop and against torch.nn.functional.max_pool2d."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax.models.pool import max_pool, max_pool_grid

CASES = [((3, 3), (2, 2), ((1, 1), (1, 1))),  # ResNet's stem pool
         ((2, 2), (2, 2), ((0, 0), (0, 0))),
         ((3, 2), (1, 2), ((1, 0), (0, 1)))]


def _numpy_grad(x, dy, window, strides, padding):
    """Loop reference: each output's gradient to the first maximal tap, row-major."""
    xp = np.pad(x, ((0, 0), padding[0], padding[1], (0, 0)), constant_values=-np.inf)
    dx = np.zeros_like(xp)
    b, ho, wo, c = dy.shape
    for n in range(b):
        for i in range(ho):
            for j in range(wo):
                for k in range(c):
                    win = xp[n, i * strides[0]:i * strides[0] + window[0],
                             j * strides[1]:j * strides[1] + window[1], k]
                    a, bb = np.unravel_index(np.argmax(win), win.shape)
                    dx[n, i * strides[0] + a, j * strides[1] + bb, k] += dy[n, i, j, k]
    h, w = x.shape[1:3]
    return dx[:, padding[0][0]:padding[0][0] + h, padding[1][0]:padding[1][0] + w]


@pytest.mark.parametrize("window,strides,padding", CASES)
def test_values_equal_flax_and_gradients_go_to_the_first_maximum(window, strides, padding):
    rng = np.random.default_rng(0)
    # Rounded ReLU outputs: many ties, as after the stem's ReLU.
    x = np.maximum(np.round(rng.standard_normal((2, 7, 9, 3)), 0), 0).astype(np.float32)
    y = max_pool(jnp.asarray(x), window_shape=window, strides=strides, padding=padding)
    ref = nn.max_pool(jnp.asarray(x), window_shape=window, strides=strides, padding=padding)
    np.testing.assert_array_equal(y, ref)
    dy = rng.standard_normal(y.shape).astype(np.float32)
    dx = jax.grad(lambda x: jnp.vdot(max_pool(x, window_shape=window, strides=strides,
                                              padding=padding), dy))(jnp.asarray(x))
    np.testing.assert_allclose(dx, _numpy_grad(x, dy, window, strides, padding), atol=1e-6)


def test_gradient_equals_pytorch_max_pool2d():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    x = np.maximum(rng.standard_normal((2, 9, 11, 4)), 0).astype(np.float32)
    dy = rng.standard_normal((2, 5, 6, 4)).astype(np.float32)
    dx = jax.grad(lambda x: jnp.vdot(max_pool(x, window_shape=(3, 3), strides=(2, 2),
                                              padding=((1, 1), (1, 1))), dy))(jnp.asarray(x))
    tx = torch.from_numpy(x.transpose(0, 3, 1, 2).copy()).requires_grad_(True)
    out = torch.nn.functional.max_pool2d(tx, 3, 2, 1)
    out.backward(torch.from_numpy(dy.transpose(0, 3, 1, 2).copy()))
    np.testing.assert_allclose(dx, tx.grad.numpy().transpose(0, 2, 3, 1), atol=1e-6)


@pytest.mark.parametrize("pool,shape", [(4, (2, 8, 12, 3)), (5, (2, 7, 13, 2)), (20, (1, 9, 31, 2)),
                                        (1, (1, 3, 4, 2))])
def test_grid_pool_equals_flax_with_partial_windows_and_first_maximum_gradient(pool, shape):
    """Window = stride = ``pool``, bottom/right windows overhanging the map (-inf padding): the
    value is Flax's, the gradient the NumPy loop's first-maximum rule, ties included."""
    rng = np.random.default_rng(2)
    x = np.maximum(np.round(rng.standard_normal(shape), 0), 0).astype(np.float32)
    h, w = shape[1:3]
    padding = ((0, -(-h // pool) * pool - h), (0, -(-w // pool) * pool - w))
    y = max_pool_grid(jnp.asarray(x), pool)
    ref = nn.max_pool(jnp.asarray(x), (pool, pool), (pool, pool), padding=padding)
    np.testing.assert_array_equal(y, ref)
    dy = rng.standard_normal(y.shape).astype(np.float32)
    dx = jax.grad(lambda x: jnp.vdot(max_pool_grid(x, pool), dy))(jnp.asarray(x))
    np.testing.assert_allclose(dx, _numpy_grad(x, dy, (pool, pool), (pool, pool), padding),
                               atol=1e-6)
