"""AFPNet: shapes at odd sizes (with and without DCRM), the CPPM cascade, the LMM against a NumPy
loop, gradients."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _model_helpers import (
    assert_every_parameter_gets_a_gradient,
    created_at_odd_size,
    filled_variables,
)
from _parity import random_variables

import sfs_jax.models
import sfs_jax.models.afpnet as afpnet
from sfs_jax.models.layers import ConvBNReLU


def _np_pool2(x: np.ndarray) -> np.ndarray:
    """Ceil-mode 2×2 mean over the valid pixels, by loops."""
    b, h, w, c = x.shape
    out = np.zeros((b, -(-h // 2), -(-w // 2), c), np.float64)
    for i in range(out.shape[1]):
        for j in range(out.shape[2]):
            out[:, i, j] = x[:, 2 * i:2 * i + 2, 2 * j:2 * j + 2].mean(axis=(1, 2))
    return out


def _np_cascade(x: np.ndarray, levels: int) -> list[np.ndarray]:
    out, y = [], x.astype(np.float64)
    for k in range(levels):
        y = y.mean(axis=(1, 2), keepdims=True) if k == levels - 1 else _np_pool2(y)
        out.append(y)
    return out


@pytest.mark.parametrize("dcrm", [None, {"pool": 4}])
def test_create_afpnet_shapes_at_odd_size(dcrm):
    (logits, aux), variables = created_at_odd_size("afpnet", dcrm)
    assert logits.shape == (2, 67, 93, 11) and logits.dtype == jnp.float32
    assert [a.shape for a in aux] == [(2, 67, 93, 11)] * 2
    assert ("dcrm" in variables["params"]) == (dcrm is not None)


def test_afpnet_native_strides_and_width():
    net = sfs_jax.models.MODELS["afpnet"](num_classes=5, backbone="resnet18", width=64,
                                          axis_name=None, dtype=jnp.float32)
    x = jnp.zeros((1, 67, 93, 3))
    variables = jax.eval_shape(net.init, jax.random.key(0), x)
    logits, (aux16, aux32) = jax.eval_shape(lambda v: net.apply(v, x), variables)
    # ResNet strides of 67×93: 1/8 → 9×12, 1/16 → 5×6, 1/32 → 3×3.
    assert logits.shape == (1, 9, 12, 5)
    assert aux16.shape == (1, 5, 6, 5) and aux32.shape == (1, 3, 3, 5)
    p = variables["params"]
    assert p["cppm"]["fuse"]["Conv_0"]["kernel"].shape == (3, 3, 512 + 4 * 32, 64)
    assert p["lmm16"]["query"]["kernel"].shape == (1, 1, 64, 32)
    assert "backbone" in p and "layer4_1" in p["backbone"]


def test_cascade_pool_levels_each_pool_the_previous():
    x = np.random.default_rng(0).normal(size=(2, 11, 7, 3)).astype(np.float32)
    levels = afpnet.cascade_pool(jnp.asarray(x), levels=4)
    ref = _np_cascade(x, 4)
    assert [lv.shape[1:3] for lv in levels] == [(6, 4), (3, 2), (2, 1), (1, 1)]
    for got, want in zip(levels, ref, strict=True):
        np.testing.assert_allclose(np.asarray(got), want, atol=1e-5)
    # Each level from the previous one: level k+1 == 2×2 mean of level k (not of the input).
    for k in range(2):
        np.testing.assert_allclose(np.asarray(levels[k + 1]), _np_pool2(np.asarray(levels[k])),
                                   atol=1e-6)
    only_pools = afpnet.cascade_pool(jnp.asarray(x), levels=2, global_last=False)
    assert [lv.shape[1:3] for lv in only_pools] == [(6, 4), (3, 2)]


def test_cppm_feeds_its_level_convs_the_cascade():
    """Record the inputs of CPPM's level convolutions and compare them with the NumPy cascade."""
    x = np.random.default_rng(1).normal(size=(2, 5, 9, 8)).astype(np.float32)
    cppm = afpnet.CPPM(width=16, levels=4)
    variables = filled_variables(cppm, jnp.asarray(x))
    seen: dict[str, np.ndarray] = {}

    def record(next_fun, args, kwargs, context):
        mod = context.module
        if isinstance(mod, ConvBNReLU) and (mod.name or "").startswith("level"):
            seen[mod.name] = np.asarray(args[0])
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(record):
        out = cppm.apply(variables, jnp.asarray(x))
    assert out.shape == (2, 5, 9, 16)
    ref = _np_cascade(x, 4)
    assert sorted(seen) == [f"level{k}" for k in range(1, 5)]
    for k, want in enumerate(ref, start=1):
        np.testing.assert_allclose(seen[f"level{k}"], want, atol=1e-5)


def test_lmm_output_follows_the_skip_resolution():
    lmm = afpnet.LMM(width=8, key_dim=4)
    low, skip = jnp.ones((1, 3, 4, 8)), jnp.ones((1, 5, 8, 6))
    variables = filled_variables(lmm, low, skip)
    assert jax.eval_shape(lmm.apply, variables, low, skip).shape == (1, 5, 8, 8)
    with pytest.raises(ValueError, match="integer stride"):
        jax.eval_shape(lmm.apply, variables, low, jnp.ones((1, 4, 8, 6)))


def _np_conv1x1(x, p):
    y = x @ np.asarray(p["kernel"])[0, 0]
    return y + np.asarray(p["bias"]) if "bias" in p else y


def _np_bn_relu(x, p, s, eps=1e-5):
    return np.maximum((x - s["mean"]) / np.sqrt(s["var"] + eps) * p["scale"] + p["bias"], 0)


def _np_conv3x3(x, kernel):
    h, w = x.shape[1:3]
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    return sum(xp[:, dy:dy + h, dx:dx + w] @ kernel[dy, dx] for dy in range(3) for dx in range(3))


def np_lmm(low, skip, variables, f: int = 2):
    p, s = variables["params"], variables["batch_stats"]
    skip = _np_bn_relu(_np_conv1x1(skip, p["skip"]["Conv_0"]), p["skip"]["BatchNorm_0"],
                       s["skip"]["BatchNorm_0"])
    q, k = _np_conv1x1(skip, p["query"]), _np_conv1x1(low, p["key"])
    b, hh, ww, d = q.shape
    h, w = low.shape[1:3]
    read = np.zeros((b, hh, ww, low.shape[-1]))
    for n in range(b):
        for i in range(hh):
            for j in range(ww):
                ci, cj = i // f, j // f
                cells = [(ci + di, cj + dj) for di in (-1, 0, 1) for dj in (-1, 0, 1)
                         if 0 <= ci + di < h and 0 <= cj + dj < w]  # outside: not attended
                logits = np.array([q[n, i, j] @ k[n, y, x] for y, x in cells]) / np.sqrt(d)
                a = np.exp(logits - logits.max())
                a /= a.sum()
                read[n, i, j] = sum(a_ * low[n, y, x] for a_, (y, x) in zip(a, cells,
                                                                           strict=True))
    fused = np.concatenate([read, skip], -1)
    fp = p["fuse"]
    return _np_bn_relu(_np_conv3x3(fused, np.asarray(fp["Conv_0"]["kernel"])), fp["BatchNorm_0"],
                       s["fuse"]["BatchNorm_0"])


def test_lmm_matches_numpy_loop():
    """The LMM's values against a NumPy loop: 1×1 projections, the 3×3 neighbourhood of each
    query's low-resolution cell (out-of-grid cells masked from the softmax), the fuse; random
    weights and BatchNorm statistics, float64, odd high-resolution height."""
    lmm = afpnet.LMM(width=8, key_dim=4, dtype=jnp.float64)
    rng = np.random.default_rng(0)
    low, skip = rng.normal(size=(2, 3, 4, 8)), rng.normal(size=(2, 5, 8, 6))  # 5 = 2·3 − 1
    variables = jax.device_get(random_variables(lmm, (low, skip), seed=1, dtype=np.float64))
    with jax.enable_x64(True):
        got = jax.device_get(jax.jit(lmm.apply)(variables, low, skip))
    want = np_lmm(low, skip, variables)
    assert got.shape == want.shape == (2, 5, 8, 8) and np.abs(want).max() > 0.5
    # local_window_read takes its attention logits in float32 (preferred_element_type, for bf16
    # inputs): ~1e-8 relative even in float64, far below what a wrong cell or mask would give.
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_every_afpnet_parameter_gets_a_gradient():
    net = afpnet.AFPNet(num_classes=3, width=16, key_dim=8)
    x = jnp.asarray(np.random.default_rng(2).normal(size=(2, 35, 45, 3)).astype(np.float32))
    rng = np.random.default_rng(3)

    def objective(logits, aux):
        outs = (logits, *aux)
        return sum(jnp.sum(o * rng.normal(size=o.shape).astype(np.float32)) for o in outs)

    assert_every_parameter_gets_a_gradient(net, x, objective)
