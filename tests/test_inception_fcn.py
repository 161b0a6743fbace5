"""Inception-v3 FCN: shapes, torchvision's widths and parameter count, FCN-8s fusion, gradients."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _model_helpers import (
    assert_every_parameter_gets_a_gradient,
    created_at_odd_size,
    filled_variables,
)

import sfs_jax.models.inception_fcn as inc
from sfs_jax.models.layers import resize

# torchvision's inception_v3 has 27,161,264 parameters; its fc (2048·1000 + 1000 = 2,049,000) and
# AuxLogits (768→128 1×1 + BN, 128→768 5×5 + BN, 768·1000 + 1000 fc: 3,326,696) are not ours.
TORCHVISION_FEATURES = 27_161_264 - 2_049_000 - 3_326_696


def _count(tree) -> int:
    return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(tree))


@pytest.mark.parametrize("dcrm", [None, {"pool": 4}])
def test_create_inception_fcn_shapes_at_odd_size(dcrm):
    (logits, aux), variables = created_at_odd_size("inception_fcn", dcrm)
    assert logits.shape == (2, 67, 93, 11) and aux == ()
    assert ("dcrm" in variables["params"]) == (dcrm is not None)


def test_encoder_strides_widths_and_parameter_count_match_torchvision():
    x = jnp.zeros((1, 67, 93, 3))
    feats, variables = jax.eval_shape(
        lambda k: inc.InceptionV3().init_with_output(k, x), jax.random.key(0))
    # 'SAME' padding: ceil(67/8)=9, ceil(93/8)=12, then 5×6 and 3×3.
    assert feats["s8"].shape == (1, 9, 12, 288)
    assert feats["s16"].shape == (1, 5, 6, 768)
    assert feats["s32"].shape == (1, 3, 3, 2048)
    assert _count(variables["params"]) == TORCHVISION_FEATURES
    mixed_6e = variables["params"]["Mixed_6e"]
    assert mixed_6e["branch7x7_2"]["conv"]["kernel"].shape == (1, 7, 192, 192)

    (logits, aux), _ = jax.eval_shape(
        lambda k: inc.InceptionFCN(7).init_with_output(k, x), jax.random.key(0))
    assert logits.shape == (1, 9, 12, 7) and aux == ()


def test_width_multiplier_scales_every_width():
    x = jnp.zeros((1, 35, 37, 3))
    feats, _ = jax.eval_shape(
        lambda k: inc.InceptionV3(width_mult=0.5).init_with_output(k, x), jax.random.key(0))
    assert [feats[s].shape[-1] for s in ("s8", "s16", "s32")] == [144, 384, 1024]


def test_fcn8s_fusion_sums_upsampled_coarser_scores():
    net = inc.InceptionFCN(num_classes=3, width_mult=0.1)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, 35, 37, 3)).astype(np.float32))
    variables = filled_variables(net, x)
    (logits, _), state = jax.jit(
        lambda v: net.apply(v, x, capture_intermediates=True, mutable=["intermediates"]))(
        variables)
    score = {s: state["intermediates"][f"score_{s}"]["__call__"][0] for s in ("s8", "s16", "s32")}
    assert [score[s].shape[1:3] for s in ("s8", "s16", "s32")] == [(5, 5), (3, 3), (2, 2)]
    s16 = score["s16"] + resize(score["s32"], (3, 3))
    want = score["s8"] + resize(s16, (5, 5))
    np.testing.assert_allclose(np.asarray(logits), np.asarray(want), atol=1e-5)
    assert float(jnp.abs(score["s32"]).max()) > 0  # the coarse scores take part


@pytest.mark.slow
def test_every_inception_fcn_parameter_gets_a_gradient():
    net = inc.InceptionFCN(num_classes=3, width_mult=0.25)
    x = jnp.asarray(np.random.default_rng(1).normal(size=(2, 35, 37, 3)).astype(np.float32))
    w = jnp.asarray(np.random.default_rng(2).normal(size=(2, 5, 5, 3)).astype(np.float32))
    assert_every_parameter_gets_a_gradient(net, x, lambda logits, _: jnp.sum(logits * w))
