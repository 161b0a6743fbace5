"""The tiled DCRM (models/dcrm_tiled.py) equals the untiled reference module (tile=0)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax.models import dcrm_tiled
from sfs_jax.models.dcrm import DCRM


def _pair(c, tile, **kw):
    return DCRM(c, tile=0, **kw), DCRM(c, tile=tile, **kw)


def _perturbed(variables):
    """Non-zero weights everywhere (at init the filter is zero and DCRM is the identity)."""
    leaves, tree = jax.tree.flatten(variables)
    keys = jax.random.split(jax.random.key(7), len(leaves))
    leaves = [a + 0.1 * jax.random.normal(k, a.shape) for a, k in zip(leaves, keys, strict=True)]
    # BatchNorm variances must stay positive.
    out = jax.tree.unflatten(tree, leaves)
    if "batch_stats" in out:
        out["batch_stats"] = jax.tree.map(jnp.abs, out["batch_stats"])
    return out


def _apply(module, variables, z, train):
    if train:
        return module.apply(variables, z, train=True, mutable=["batch_stats"])
    return module.apply(variables, z), {}


CASES = [
    # shape (B, H, W, C), tile, DCRM options, train
    ((2, 13, 11, 4), 3, dict(), False),
    ((2, 13, 11, 4), 3, dict(), True),
    ((1, 6, 7, 4), 1, dict(hidden=(6, 5)), True),
    ((2, 13, 11, 4), 4, dict(filter="static"), True),
    ((2, 13, 11, 4), 5, dict(asn=False, upsample="nearest"), True),
    ((1, 3, 9, 4), 2, dict(hidden=(6, 5)), True),  # image shorter than a band with its halo
    ((1, 21, 10, 3), 4, dict(pool=20), False),  # one pooled cell, last band overlaps
    ((1, 7, 9, 3), 2, dict(hidden=(), asn=False), True),  # no hidden layer
]


@pytest.mark.parametrize("shape,tile,kw,train", CASES,
                         ids=[f"{c[0]}-t{c[1]}-{c[2]}-{'train' if c[3] else 'eval'}"
                              for c in CASES])
def test_tiled_equals_reference_values_stats_and_gradients(shape, tile, kw, train):
    kw = {"pool": 5, **kw}
    ref, tiled = _pair(shape[-1], tile, **kw)
    z = 3.0 * jax.random.normal(jax.random.key(0), shape)
    # Compiled, not op by op: eagerly, every band's every op is a separate small compile.
    v_ref = jax.jit(ref.init)(jax.random.key(1), z)
    v_tiled = jax.jit(tiled.init)(jax.random.key(1), z)
    # Same variables, same names, same initial values: checkpoints are interchangeable.
    assert jax.tree.structure(v_ref) == jax.tree.structure(v_tiled)
    for a, b in zip(jax.tree.leaves(v_ref), jax.tree.leaves(v_tiled), strict=True):
        np.testing.assert_array_equal(a, b)
    v = _perturbed(v_ref)

    out_ref, upd_ref = jax.jit(lambda v, z: _apply(ref, v, z, train))(v, z)
    out_tiled, upd_tiled = jax.jit(lambda v, z: _apply(tiled, v, z, train))(v, z)
    np.testing.assert_allclose(out_tiled, out_ref, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(upd_tiled), jax.tree.leaves(upd_ref), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)

    ct = jax.random.normal(jax.random.key(5), shape)
    loss = lambda m: lambda v, z: jnp.vdot(_apply(m, v, z, train)[0], ct)
    g_ref = jax.jit(jax.grad(loss(ref), argnums=(0, 1)))(v, z)
    g_tiled = jax.jit(jax.grad(loss(tiled), argnums=(0, 1)))(v, z)
    for a, b in zip(jax.tree.leaves(g_tiled), jax.tree.leaves(g_ref), strict=True):
        scale = float(jnp.max(jnp.abs(b))) or 1.0
        np.testing.assert_allclose(a / scale, b / scale, rtol=0, atol=1e-5)


def test_identity_at_init():
    z = jax.random.normal(jax.random.key(0), (1, 9, 8, 5))
    m = DCRM(5, tile=2, pool=4)
    np.testing.assert_array_equal(m.apply(m.init(jax.random.key(1), z), z), z)


def test_no_full_size_filter_in_memory():
    """At 640×1280 the reference needs ~505 MB of temporaries (the 396 MB filter tensor); the
    tiled forward a few MB (compiled, not run)."""
    z = jax.ShapeDtypeStruct((1, 640, 1280, 11), jnp.float32)
    m = DCRM(11)  # tile=None: chosen by size, tiled here
    assert dcrm_tiled.use_tiles(z.shape, None)
    variables = jax.eval_shape(m.init, jax.random.key(0), z)
    temp = jax.jit(m.apply).lower(variables, z).compile().memory_analysis().temp_size_in_bytes
    assert temp < 100e6, temp


def test_tile_choice_and_untiled_small_maps():
    assert not dcrm_tiled.use_tiles((4, 64, 96, 11), None)  # the default run: untiled
    assert dcrm_tiled.use_tiles((4, 64, 96, 11), 8)
    assert not dcrm_tiled.use_tiles((1, 640, 1280, 11), 0)
    tile = dcrm_tiled.choose_tile(1, 640, 1280, 11)
    assert 1 <= tile <= 640 and 1280 * 121 * 4 * tile <= 1.1 * dcrm_tiled.TILE_BYTES
    assert dcrm_tiled.choose_tile(1, 5, 10, 3, budget=1 << 30) == 5


def test_interpolation_matrix_is_jax_resize():
    x = jax.random.normal(jax.random.key(0), (7, 3))
    for method in ("bilinear", "nearest"):
        a = dcrm_tiled.interpolation_matrix(20, 7, method)
        ref = jax.image.resize(x, (20, 3), method=method, antialias=False)
        np.testing.assert_allclose(a @ np.asarray(x), ref, rtol=1e-6, atol=1e-6)


def test_untiled_switch_and_symbolic_shapes_trace_untiled():
    """Exporters that cannot lower the band loop trace untiled; a symbolic (batch-polymorphic)
    shape has no comparable size and stays untiled."""
    big = (1, 640, 1280, 11)
    assert dcrm_tiled.use_tiles(big, None)
    with dcrm_tiled.untiled():
        assert not dcrm_tiled.use_tiles(big, None) and not dcrm_tiled.use_tiles(big, 8)
    assert dcrm_tiled.use_tiles(big, None)
    n = jax.export.symbolic_shape("n")[0]
    assert not dcrm_tiled.use_tiles((n, 640, 1280, 11), None)
