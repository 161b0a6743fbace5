"""DCRM against NumPy loop references: pooling/upsampling, dynamic/static filters, ASN, identity."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax.models.dcrm import DCRM, pudf_pool

B, H, W, C, S = 2, 13, 17, 5, 5  # 13×17 with S = 5: partial bottom/right windows


# ---------------------------------------------------------------- NumPy references
def np_pool(z: np.ndarray, s: int) -> np.ndarray:
    b, h, w, c = z.shape
    gh, gw = -(-h // s), -(-w // s)
    out = np.empty((b, gh, gw, c), z.dtype)
    for i in range(gh):
        for j in range(gw):
            out[:, i, j] = z[:, i * s:(i + 1) * s, j * s:(j + 1) * s].max(axis=(1, 2))
    return out


def np_resize_axis(x: np.ndarray, n_out: int, axis: int, method: str) -> np.ndarray:
    """Half-pixel-centre resizing along one axis (PyTorch align_corners=False semantics)."""
    n_in = x.shape[axis]
    centre = (np.arange(n_out) + 0.5) * n_in / n_out
    if method == "nearest":
        return np.take(x, np.minimum(np.floor(centre).astype(int), n_in - 1), axis=axis)
    src = np.clip(centre - 0.5, 0, n_in - 1)
    lo = np.floor(src).astype(int)
    hi = np.minimum(lo + 1, n_in - 1)
    frac = (src - lo).reshape([-1 if a == axis else 1 for a in range(x.ndim)])
    return np.take(x, lo, axis=axis) * (1 - frac) + np.take(x, hi, axis=axis) * frac


def np_pudf(z: np.ndarray, s: int, method: str) -> np.ndarray:
    p = np_pool(z, s)
    return np_resize_axis(np_resize_axis(p, z.shape[1], 1, method), z.shape[2], 2, method)


def np_conv_bn_relu(x: np.ndarray, conv: dict, bn: dict, stats: dict) -> np.ndarray:
    """3×3 'same' conv without bias, eval-mode BatchNorm, ReLU."""
    k = np.asarray(conv["kernel"])
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    h, w = x.shape[1], x.shape[2]
    y = sum(xp[:, dy:dy + h, dx:dx + w] @ k[dy, dx] for dy in range(3) for dx in range(3))
    y = (y - stats["mean"]) / np.sqrt(stats["var"] + 1e-5) * bn["scale"] + bn["bias"]
    return np.maximum(y, 0)


def np_dcrm(z: np.ndarray, variables: dict, *, filter: str, asn: bool, pool: int,
            upsample: str) -> np.ndarray:
    params = jax.tree.map(np.asarray, variables["params"])
    stats = jax.tree.map(np.asarray, variables.get("batch_stats", {}))
    c = z.shape[-1]
    p = np_pudf(z, pool, upsample)
    t = np.zeros_like(z)
    if filter == "dynamic":
        h = z
        i = 0
        while f"gen_{i}" in params:
            g = params[f"gen_{i}"]
            h = np_conv_bn_relu(h, g["Conv_0"], g["BatchNorm_0"], stats[f"gen_{i}"]["BatchNorm_0"])
            i += 1
        w = h @ params["gen_out"]["kernel"][0, 0] + params["gen_out"]["bias"]
        for b in range(z.shape[0]):
            for y in range(z.shape[1]):
                for x in range(z.shape[2]):
                    t[b, y, x] = w[b, y, x].reshape(c, c) @ p[b, y, x]
    else:
        m = params["static_filter"]
        for b in range(z.shape[0]):
            for y in range(z.shape[1]):
                for x in range(z.shape[2]):
                    t[b, y, x] = m @ p[b, y, x]
    if asn:
        t = t - t.mean(-1, keepdims=True)
    return z + t


# ---------------------------------------------------------------- helpers
def _z(seed: int = 0, shape=(B, H, W, C)) -> jax.Array:
    return jax.random.normal(jax.random.key(seed), shape, jnp.float32) * 3.0


def _randomise(variables: dict, seed: int, keep_zero_last: bool = False,
               scale: float = 0.3) -> dict:
    """Random parameters (and positive random variances); optionally keep ``gen_out`` at zero."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(variables)
    rng = np.random.default_rng(seed)
    out = []
    for path, leaf in leaves:
        names = [getattr(p, "key", "") for p in path]
        if keep_zero_last and "gen_out" in names:
            out.append(leaf)
        elif names[-1] == "var":
            out.append(jnp.asarray(rng.uniform(0.5, 2.0, leaf.shape), jnp.float32))
        else:
            out.append(jnp.asarray(scale * rng.standard_normal(leaf.shape), jnp.float32))
    return jax.tree_util.tree_unflatten(treedef, out)


def _init(module: DCRM, z: jax.Array) -> dict:
    # Partitionable threefry (jax's default) compiles ~10x slower for small 4-D kernels on CPU; the
    # other stream is just as random and keeps this file fast.
    with jax.threefry_partitionable(False):
        return jax.jit(module.init)(jax.random.key(1), z)


def _apply(module: DCRM, variables: dict, z: jax.Array, train: bool = False) -> jax.Array:
    """Jitted forward (eager op-by-op dispatch is far slower on a busy 2-core CPU)."""
    if train:
        return jax.jit(lambda v, z: module.apply(v, z, train=True, mutable=["batch_stats"])[0])(
            variables, z)
    return jax.jit(module.apply)(variables, z)


# ---------------------------------------------------------------- tests
@pytest.mark.parametrize("method", ["bilinear", "nearest"])
def test_pudf_pool_matches_numpy_with_partial_windows(method):
    z = _z(2)
    got = np.asarray(jax.jit(pudf_pool, static_argnums=(1, 2))(z, S, method))
    np.testing.assert_allclose(got, np_pudf(np.asarray(z), S, method), rtol=1e-5, atol=1e-5)


def test_pool_pads_with_minus_inf_not_zero():
    z = -1.0 - jnp.abs(_z(3))  # every value < -1: a zero pad would win every edge window
    got = np.asarray(pudf_pool(z, S, "nearest"))
    assert got.max() < -1.0
    # The bottom-right 3×2 partial window holds only real pixels.
    np.testing.assert_allclose(got[:, -1, -1], np.asarray(z)[:, 10:, 15:].max(axis=(1, 2)))


def test_pool_larger_than_image_is_global_max():
    z = _z(4, (1, 6, 7, C))
    got = np.asarray(pudf_pool(z, 20, "bilinear"))
    np.testing.assert_allclose(got, np.broadcast_to(np.asarray(z).max((1, 2), keepdims=True),
                                                    got.shape), rtol=1e-6)


def test_nearest_and_bilinear_differ_and_nearest_is_piecewise_constant():
    z = _z(5)
    near = np.asarray(pudf_pool(z, S, "nearest"))
    bil = np.asarray(pudf_pool(z, S, "bilinear"))
    assert np.abs(near - bil).max() > 1e-2
    pooled = np_pool(np.asarray(z), S)
    assert set(np.unique(near[0, :, :, 0])) <= set(np.unique(pooled[0, :, :, 0]))


@pytest.mark.parametrize("filter_", ["dynamic", "static"])
@pytest.mark.parametrize("train", [False, True])
def test_identity_at_init_even_with_random_upstream_weights(filter_, train):
    z = _z(6)
    module = DCRM(C, filter=filter_, pool=S, hidden=(8, 6))
    variables = _randomise(_init(module, z), seed=7, keep_zero_last=True)
    if filter_ == "static":
        variables = _init(module, z)  # the only parameter is the zero-initialised matrix
    out = _apply(module, variables, z, train)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(z))


@pytest.mark.parametrize("filter_", ["dynamic", "static"])
def test_asn_adjustments_sum_to_zero(filter_):
    z = _z(8) / 3.0
    module = DCRM(C, filter=filter_, pool=S)
    variables = _randomise(_init(module, z), seed=9, scale=0.1)  # adjustments of order 1
    delta = np.asarray(_apply(module, variables, z)) - np.asarray(z)
    assert np.abs(delta).max() > 1e-2  # the adjustment is not trivially zero
    assert np.abs(delta.sum(-1)).max() <= 1e-5


@pytest.mark.parametrize("loss,thresh,tile", [
    ("ohem", 0.7, None),  # most pixels hard: OHEM keeps those below the threshold
    ("ohem", 0.01, 4),  # few hard pixels: OHEM's top-k branch; DCRM in bands of 4 rows
    ("ce", 0.7, None)])
def test_asn_is_invisible_to_the_softmax_losses_and_the_argmax(loss, thresh, tile):
    """ASN subtracts a per-pixel constant over classes, which a softmax loss and the argmax do
    not see: with the same parameters, DCRM with and without ASN have the same loss, the same
    gradients and the same predictions; only the raw scores differ. (So Table 2's "DCRM without
    ASN" row trains the same function as DCRM and can differ from it only by rounding.)"""
    from sfs_jax.losses import segmentation_loss

    z = _z(13) / 3.0
    labels = jax.random.randint(jax.random.key(14), z.shape[:3], 0, C)
    train_config = {"loss": loss, "ohem_thresh": thresh, "ohem_min_kept_div": 16,
                    "aux_weight": 0.0}
    modules = {a: DCRM(C, asn=a, pool=S, hidden=(8,), tile=tile) for a in (True, False)}
    variables = _randomise(_init(modules[True], z), seed=15, scale=0.1)

    def loss_of(params, asn):
        out = modules[asn].apply({**variables, "params": params}, z)
        return segmentation_loss(out, [], labels, train_config)[0], out

    results = {a: jax.jit(jax.value_and_grad(loss_of, has_aux=True), static_argnums=1)(
        variables["params"], a) for a in (True, False)}
    (loss_asn, out_asn), grads_asn = results[True]
    (loss_raw, out_raw), grads_raw = results[False]
    shift = np.asarray(out_raw) - np.asarray(out_asn)
    assert np.abs(shift).max() > 1e-2  # the scores do differ …
    np.testing.assert_allclose(shift, shift[..., :1].repeat(C, -1), atol=1e-5)  # … by a constant
    np.testing.assert_array_equal(np.argmax(out_asn, -1), np.argmax(out_raw, -1))
    np.testing.assert_allclose(float(loss_asn), float(loss_raw), rtol=1e-6)
    for g_asn, g_raw in zip(jax.tree.leaves(grads_asn), jax.tree.leaves(grads_raw), strict=True):
        np.testing.assert_allclose(np.asarray(g_asn), np.asarray(g_raw), rtol=1e-4,
                                   atol=1e-6 * float(np.abs(np.asarray(g_asn)).max()))
    assert max(float(np.abs(np.asarray(g)).max()) for g in jax.tree.leaves(grads_asn)) > 1e-3


@pytest.mark.parametrize(
    "filter_,asn,upsample",
    [("dynamic", True, "bilinear"), ("dynamic", True, "nearest"), ("dynamic", False, "bilinear"),
     ("static", True, "bilinear"), ("static", False, "nearest")],
)
def test_dcrm_matches_numpy_reference(filter_, asn, upsample):
    z = _z(10)
    module = DCRM(C, filter=filter_, asn=asn, pool=S, upsample=upsample, hidden=(8,))
    variables = _randomise(_init(module, z), seed=11)
    got = np.asarray(_apply(module, variables, z))
    want = np_dcrm(np.asarray(z), variables, filter=filter_, asn=asn, pool=S, upsample=upsample)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    if not asn:  # without ASN the adjustments do not cancel over classes
        assert np.abs((got - np.asarray(z)).sum(-1)).max() > 1e-2


def test_bfloat16_compute_keeps_float32_params_and_output_dtype():
    z = _z(12)
    module = DCRM(C, pool=S, dtype=jnp.bfloat16)
    variables = _init(module, z)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(variables))
    out = _apply(module, variables, z)
    assert out.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(out), np.asarray(z))


def test_bad_options_are_rejected():
    z = _z(13)
    with pytest.raises(ValueError, match="filter"):
        DCRM(C, filter="magic").init(jax.random.key(0), z)
    with pytest.raises(ValueError, match="upsample"):
        DCRM(C, upsample="cubic").init(jax.random.key(0), z)
    with pytest.raises(ValueError, match="classes"):
        DCRM(C + 1).init(jax.random.key(0), z)
