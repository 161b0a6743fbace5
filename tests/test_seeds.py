"""Seed batching: ``over_seeds`` with 'vmap' and 'map' computes what per-seed calls compute."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax import seeds


def _conv_loss_grad(params, x, key):
    """A conv with a per-seed kernel and a per-seed dropout key: grads and the loss."""
    def loss(p):
        y = jax.lax.conv_general_dilated(x, p["w"], (1, 1), "SAME",
                                         dimension_numbers=("NHWC", "HWIO", "NHWC"))
        keep = jax.random.bernoulli(key, 0.8, y.shape)
        return jnp.mean(jnp.where(keep, y, 0.0) ** 2)
    value, grads = jax.value_and_grad(loss)(params)
    return {"loss": value, "grads": grads}


@pytest.mark.parametrize("batching", seeds.SEED_BATCHING)
def test_over_seeds_equals_per_seed_calls(batching):
    num_seeds = 3
    params = {"w": jax.random.normal(jax.random.key(0), (num_seeds, 3, 3, 2, 4))}
    x = jax.random.normal(jax.random.key(1), (num_seeds, 2, 8, 8, 2))
    keys = jax.random.split(jax.random.key(2), num_seeds)
    together = jax.jit(seeds.over_seeds(_conv_loss_grad, batching))(params, x, keys)
    for k in range(num_seeds):
        alone = _conv_loss_grad({"w": params["w"][k]}, x[k], keys[k])
        np.testing.assert_allclose(together["loss"][k], alone["loss"], rtol=1e-5)
        np.testing.assert_allclose(together["grads"]["w"][k], alone["grads"]["w"], rtol=1e-5,
                                   atol=1e-6)


@pytest.mark.parametrize("batching", seeds.SEED_BATCHING)
def test_shared_argument_is_not_split(batching):
    stacked = jnp.arange(6.0).reshape(3, 2)
    shared = jnp.array([10.0, 20.0])
    out = seeds.over_seeds(lambda a, b: a * b, batching, in_axes=(0, None))(stacked, shared)
    np.testing.assert_array_equal(out, np.asarray(stacked) * np.asarray(shared))


def test_unknown_batching_names_the_key():
    with pytest.raises(ValueError, match="train.seed_batching"):
        seeds.over_seeds(lambda x: x, "pmap")
