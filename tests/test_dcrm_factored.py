"""DCRM's filter on the pooled grid (models/dcrm_factored.py) equals the materialised product."""

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax.models import dcrm_factored, dcrm_tiled
from sfs_jax.models.dcrm import DCRM


def _materialised(h, kernel, bias, pooled, method):
    """The reference: W = h·kernel + bias per pixel (C² channels), times P = resize(pooled)."""
    c = pooled.shape[-1]
    p = jax.image.resize(pooled, (*h.shape[:3], c), method=method, antialias=False)
    w = (jnp.einsum("...k,kn->...n", h, kernel) + bias).reshape(*h.shape[:3], c, c)
    return jnp.einsum("...ij,...j->...i", w, p)


@pytest.mark.parametrize("method", ["bilinear", "nearest"])
@pytest.mark.parametrize("n_out,n_in", [(128, 7), (13, 3), (9, 1), (40, 2)])
def test_row_groups_cover_every_row_with_its_weights(method, n_out, n_in):
    ry = dcrm_tiled.interpolation_matrix(n_out, n_in, method)
    groups, taps = dcrm_factored.row_groups(ry)
    assert taps == (1 if method == "nearest" or n_in == 1 else 2)
    assert groups[0][0] == 0 and groups[-1][1] == n_out
    for (_, end, _), (start, _, _) in zip(groups, groups[1:], strict=False):
        assert end == start  # contiguous, no gap, no overlap
    for start, end, first in groups:
        assert 0 <= first <= n_in - taps
        inside = ry[start:end, first:first + taps].sum(axis=1)
        np.testing.assert_allclose(inside, 1.0, rtol=1e-6)  # every weight of the row is there


@pytest.mark.parametrize("shape,grid,method", [
    ((2, 13, 17, 5), (3, 4), "bilinear"),  # partial windows of pool 5
    ((2, 13, 17, 5), (3, 4), "nearest"),
    ((1, 9, 8, 3), (1, 1), "bilinear"),  # one pooled cell
    ((2, 40, 60, 4), (2, 3), "bilinear"),  # pool 20: groups of 20 rows
])
def test_factored_filter_equals_materialised_values_and_gradients(shape, grid, method):
    b, height, width, c = shape
    k = 6
    keys = jax.random.split(jax.random.key(0), 5)
    h = jax.random.normal(keys[0], (b, height, width, k))
    kernel = jax.random.normal(keys[1], (k, c * c))
    bias = jax.random.normal(keys[2], (c * c,))
    pooled = jax.random.normal(keys[3], (b, *grid, c))
    ct = jax.random.normal(keys[4], shape)
    args = (h, kernel, bias, pooled)
    # compiled, not op by op (eagerly every group's every op is its own small compile)
    want = jax.jit(_materialised, static_argnums=4)(*args, method)
    got = jax.jit(dcrm_factored.factored_filter, static_argnums=4)(*args, method)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)

    def grads(fn):
        return jax.jit(jax.grad(lambda *a: jnp.vdot(fn(*a, method), ct),
                                argnums=(0, 1, 2, 3)))(*args)

    for g_got, g_want in zip(grads(dcrm_factored.factored_filter), grads(_materialised),
                             strict=True):
        scale = float(jnp.max(jnp.abs(g_want)))
        assert scale > 1e-3
        np.testing.assert_allclose(g_got / scale, g_want / scale, rtol=0, atol=1e-5)


def test_untiled_training_step_never_forms_the_filter_tensor():
    """No value of the compiled-for-training forward and backward is as large as the B×H×W×C²
    filter the materialised form would hold (C = 11, K = 32: its 121 channels per pixel)."""
    shape = (2, 40, 60, 11)
    z = jax.random.normal(jax.random.key(0), shape)
    module = DCRM(11, tile=0)
    variables = module.init(jax.random.key(1), z)

    def loss(params, z):
        v = {"params": params, "batch_stats": variables["batch_stats"]}
        return jnp.sum(module.apply(v, z, True, mutable=["batch_stats"])[0])

    jaxpr = jax.make_jaxpr(jax.grad(loss, argnums=(0, 1)))(variables["params"], z)
    filter_size = 2 * 40 * 60 * 11 * 11

    def sizes(jx):
        for eqn in jx.eqns:
            for var in eqn.outvars:
                yield int(np.prod(var.aval.shape))
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                yield from sizes(sub)

    largest = max(sizes(jaxpr.jaxpr))
    assert 2 * 40 * 60 * 32 <= largest < filter_size, largest


def test_training_runs_untiled_at_the_study_size_and_eval_in_bands():
    study = (8, 128, 192, 11)  # configs/synthetic_bench.py
    assert not dcrm_tiled.use_tiles(study, None, train=True)
    assert dcrm_tiled.use_tiles(study, None, train=False)
    assert dcrm_tiled.use_tiles((12, 640, 640, 11), None, train=True)  # memory: bands
    assert dcrm_tiled.use_tiles(study, 4, train=True)  # an explicit band height is obeyed
