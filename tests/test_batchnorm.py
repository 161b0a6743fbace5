"""models.batchnorm: the closed-form training backward equals autodiff of flax's BatchNorm."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from sfs_jax.models import batchnorm
from sfs_jax.models.layers import ConvBNReLU


def _inputs(shape, seed=0, offset=3.0, dtype=jnp.float32):
    keys = jax.random.split(jax.random.key(seed), 4)
    c = shape[-1]
    x = (offset + 2.0 * jax.random.normal(keys[0], shape)).astype(dtype)
    weights = jax.random.normal(keys[1], shape)
    variables = {"params": {"scale": 1 + 0.3 * jax.random.normal(keys[2], (c,)),
                            "bias": 0.2 * jax.random.normal(keys[3], (c,))},
                 "batch_stats": {"mean": jnp.full((c,), 0.5), "var": jnp.full((c,), 2.0)}}
    return x, weights, variables


def _loss(module):
    def loss(params, x, weights, stats):
        y, updates = module.apply({"params": params, "batch_stats": stats}, x,
                                  mutable=["batch_stats"])
        return jnp.sum(nn.relu(y.astype(jnp.float32)) * weights), (y, updates)
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))


def _close(a, b, rtol, atol):
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(u, np.float32), np.asarray(v, np.float32),
                                   rtol=rtol, atol=atol)


@pytest.mark.parametrize("shape", [(4, 6, 10, 8), (3, 5, 7, 3), (2, 16)])
def test_training_values_stats_and_gradients_equal_flax(shape):
    """Values and statistics equal flax's; gradients are as close to float64 autodiff of flax's
    module as float32 autodiff of it is (a batch of two is ill-conditioned for both)."""
    x, weights, variables = _inputs(shape)
    kw = dict(use_running_average=False, momentum=0.9, epsilon=1e-5)
    args = (variables["params"], x, weights, variables["batch_stats"])
    (loss_a, (y_a, stats_a)), grads_a = _loss(batchnorm.BatchNorm(**kw))(*args)
    (loss_b, (y_b, stats_b)), grads_b = _loss(nn.BatchNorm(**kw))(*args)
    np.testing.assert_allclose(y_a, y_b, rtol=1e-5, atol=2e-5)
    _close(stats_a, stats_b, 1e-6, 1e-6)
    np.testing.assert_allclose(loss_a, loss_b, rtol=1e-5)
    with jax.enable_x64(True):
        wide = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a), jnp.float64), args)
        exact = _loss(nn.BatchNorm(**kw, dtype=jnp.float64, param_dtype=jnp.float64))(*wide)[1]
        exact = [np.asarray(g) for g in jax.tree_util.tree_leaves(exact)]
    for ours, theirs, ref in zip(jax.tree_util.tree_leaves(grads_a),
                                 jax.tree_util.tree_leaves(grads_b), exact, strict=True):
        err_ours = np.max(np.abs(np.asarray(ours, np.float64) - ref))
        err_flax = np.max(np.abs(np.asarray(theirs, np.float64) - ref))
        assert err_ours <= 2 * err_flax + 1e-5 * np.max(np.abs(ref)), (err_ours, err_flax)


def test_gradients_equal_a_float64_reference():
    """The hand-written backward against autodiff of the plain formula, in float64, with
    cotangents on the returned statistics too (they enter through the chain rule)."""
    with jax.enable_x64(True):
        keys = jax.random.split(jax.random.key(3), 6)
        x = 1.5 + jax.random.normal(keys[0], (3, 4, 5, 6), jnp.float64)
        scale = 1 + 0.2 * jax.random.normal(keys[1], (6,), jnp.float64)
        bias = jax.random.normal(keys[2], (6,), jnp.float64)
        cts = (jax.random.normal(keys[3], x.shape, jnp.float64),
               jax.random.normal(keys[4], (6,), jnp.float64),
               jax.random.normal(keys[5], (6,), jnp.float64))

        def reference(x, scale, bias):
            axes = (0, 1, 2)
            mean = x.mean(axes)
            var = jnp.maximum(0.0, (x * x).mean(axes) - mean * mean)
            return (x - mean) * (lax.rsqrt(var + 1e-5) * scale) + bias, mean, var

        out, pull = jax.vjp(lambda *a: batchnorm.batch_normalize(*a, 1e-5), x, scale, bias)
        ref_out, ref_pull = jax.vjp(reference, x, scale, bias)
        _close(out, ref_out, 1e-12, 1e-12)
        for a, b in zip(pull(cts), ref_pull(cts), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10)


def test_bfloat16_output_and_gradients_follow_flax():
    x, weights, variables = _inputs((4, 6, 10, 8), dtype=jnp.bfloat16)
    kw = dict(use_running_average=False, momentum=0.9, epsilon=1e-5, dtype=jnp.bfloat16)
    args = (variables["params"], x, weights, variables["batch_stats"])
    (_, (y_a, stats_a)), grads_a = _loss(batchnorm.BatchNorm(**kw))(*args)
    (_, (y_b, stats_b)), grads_b = _loss(nn.BatchNorm(**kw))(*args)
    assert y_a.dtype == y_b.dtype == jnp.bfloat16
    assert grads_a[1].dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(y_a, np.float32), np.asarray(y_b, np.float32),
                               atol=0.05)
    _close(stats_a, stats_b, 1e-5, 1e-5)
    _close(grads_a[0], grads_b[0], 0.02, 0.5)


def test_synchronised_statistics_under_shard_map_equal_flax():
    """With ``axis_name`` the statistics and the backward's means are pmean'd: per-device
    gradients equal autodiff of flax's module with the same axis (one device here, so the
    collective is exercised on a mesh of one; eight devices run in tests/test_parallel.py)."""
    from jax.sharding import Mesh
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.array(jax.devices()[:1]), ("data",))
    x, weights, variables = _inputs((4, 5, 6, 8), seed=1)
    kw = dict(use_running_average=False, momentum=0.9, epsilon=1e-5, axis_name="data")

    def grads(module):
        loss = _loss(module)

        def local(params, x, weights, stats):
            (_, (_, updates)), g = loss(params, x, weights, stats)
            return g, updates
        return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(P(), P("data"), P("data"), P()),
                                     out_specs=(P(), P()), check_vma=False))(
            variables["params"], x, weights, variables["batch_stats"])

    _close(grads(batchnorm.BatchNorm(**kw)), grads(nn.BatchNorm(**kw)), 2e-4, 2e-5)


def test_same_variables_and_eval_path_as_flax():
    x, _, _ = _inputs((2, 4, 4, 3))
    model = ConvBNReLU(5)
    variables = model.init(jax.random.key(0), x, True)
    tree = jax.tree_util.tree_map(jnp.shape, variables)
    assert tree["batch_stats"] == {"BatchNorm_0": {"mean": (5,), "var": (5,)}}
    assert tree["params"]["BatchNorm_0"] == {"bias": (5,), "scale": (5,)}
    assert issubclass(batchnorm.BatchNorm, nn.BatchNorm)  # what models.fold looks for
    with batchnorm.autodiff():
        plain = model.apply(variables, x, False)
    np.testing.assert_array_equal(model.apply(variables, x, False), plain)
