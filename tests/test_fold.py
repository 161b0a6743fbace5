"""BatchNorm folded into the convolution (models/fold.py): equal eval outputs for every network,
the pairs it finds, and the cases it must leave alone."""

from __future__ import annotations

import functools

import _model_helpers
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax import models
from sfs_jax.models import fold
from sfs_jax.models.layers import batch_norm, conv

C = 5


def random_variables(shapes, seed: int = 0):
    """Random BatchNorm statistics wide enough that no BatchNorm is near an identity."""
    return _model_helpers.random_variables(shapes, seed, spread=0.3, var_range=(0.3, 2.0))


def setup(model, h: int = 32, w: int = 48, batch: int = 2):
    x = jnp.asarray(np.random.default_rng(1).integers(0, 256, (batch, h, w, 3), np.uint8))
    shapes = jax.eval_shape(functools.partial(model.init, train=False), jax.random.key(0), x)
    return random_variables(shapes), x


def assert_same_logits(model, variables, x):
    plain = jax.jit(lambda v, x: model.apply(v, x, train=False))(variables, x)
    folded = jax.jit(fold.eval_apply(model, True))(variables, x)
    scale = max(1.0, float(jnp.max(jnp.abs(plain))))
    np.testing.assert_allclose(np.asarray(folded), np.asarray(plain), rtol=1e-4,
                               atol=1e-4 * scale)


#: The library's own networks (the registry also holds the test suite's stand-ins, registered by
#: whichever test module a worker imported first, and those have no Conv → BatchNorm to fold).
LIBRARY_NETWORKS = tuple(n for n in models.model_names()
                         if models.MODELS[n].__module__.startswith("sfs_jax."))


def test_the_library_networks_are_all_there():
    assert {"bisenet", "swiftnet", "afpnet"} <= set(LIBRARY_NETWORKS)


@pytest.mark.parametrize("name", LIBRARY_NETWORKS)
def test_folded_eval_equals_plain_eval_for_every_network(name):
    model = models.create(name, C, width=16)
    variables, x = setup(model)
    pairs = fold.find_pairs(model, variables, x, train=False)
    assert pairs, f"{name}: no BatchNorm folded"
    assert_same_logits(model, variables, x)


def test_bisenet_pairs_are_every_conv_then_batch_norm():
    # ResNet-18: stem 1 + 8 blocks × 2 + 3 downsample shortcuts = 20. BiSeNet: spatial path 4,
    # global context 1, two ARMs × (ConvBNReLU + attention conv/BN) 4, refine 2, FFM 1 (its v1
    # attention has no BatchNorm), main and two aux heads 3 = 15.
    model = models.create("bisenet", C, width=16)
    variables, x = setup(model)
    pairs = fold.find_pairs(model, variables, x, train=False)
    assert len(pairs) == 35
    assert len({p.conv for p in pairs}) == len({p.bn for p in pairs}) == 35
    assert (("net", "backbone", "layer2_0", "downsample_conv"),
            ("net", "backbone", "layer2_0", "downsample_bn")) in {(p.conv, p.bn) for p in pairs}
    bn = models.create("bisenet", C, width=16, ffm="bn")
    assert len(fold.find_pairs(bn, *setup(bn), train=False)) == 36


def test_with_dcrm_the_generator_folds_too():
    model = models.create("bisenet", C, width=16, dcrm={"enabled": True})
    variables, x = setup(model)
    pairs = fold.find_pairs(model, variables, x, train=False)
    assert len(pairs) == 36  # + DCRM's generator ConvBNReLU (untiled at this size)
    assert any(p.conv[0] == "dcrm" for p in pairs)
    assert_same_logits(model, variables, x)


def test_inception_keeps_its_epsilon():
    model = models.create("inception_fcn", C)
    variables, x = setup(model, 40, 40, batch=1)
    pairs = fold.find_pairs(model, variables, x, train=False)
    assert {p.epsilon for p in pairs} == {1e-3}


def test_training_mode_folds_nothing():
    model = models.create("bisenet", C, width=16)
    variables, x = setup(model)
    assert fold.find_pairs(model, variables, x, train=True, mutable=["batch_stats"]) == ()


class _Reuse(nn.Module):
    """A conv output used by its BatchNorm and by a skip; a conv called twice."""

    @nn.compact
    def __call__(self, x, train=False):
        x = x.astype(jnp.float32)
        y = conv(4, 3, name="reused")(x)
        a = batch_norm(train, name="bn_reused")(y) + y
        shared = conv(4, 1, name="shared")
        b = batch_norm(train, name="bn_shared")(shared(a)) + shared(x)
        c = batch_norm(train, name="bn_ok")(conv(4, 1, use_bias=True, name="ok")(b))
        return c


def test_a_reused_conv_output_or_a_shared_conv_is_left_alone():
    model = _Reuse()
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, 8, 8, 4)), jnp.float32)
    variables = random_variables(jax.eval_shape(model.init, jax.random.key(0), x))
    pairs = fold.find_pairs(model, variables, x)
    assert [(p.conv, p.bn, p.conv_bias) for p in pairs] == [(("ok",), ("bn_ok",), True)]
    plain = model.apply(variables, x)
    folded = fold.apply(model, variables, x)
    np.testing.assert_allclose(np.asarray(folded), np.asarray(plain), rtol=1e-5, atol=1e-5)


def test_fold_variables_removes_the_folded_batch_norms():
    model = models.create("swiftnet", C, width=16)
    variables, x = setup(model)
    pairs = fold.find_pairs(model, variables, x, train=False)
    folded = fold.fold_variables(variables, pairs)
    assert "backbone" not in folded["batch_stats"]["net"]  # every ResNet BatchNorm folded
    assert "backbone" not in folded["params"]["net"] or "bn1" not in \
        folded["params"]["net"]["backbone"]
    assert "bn" in folded["batch_stats"]["net"]["spp"]["bottleneck"]  # BN → ReLU → conv: kept
    assert folded[fold.FOLDED]["net"]["backbone"]["conv1"]["bias"].shape == (64,)
    plain = jax.jit(lambda v, x: model.apply(v, x, train=False))(variables, x)
    out = jax.jit(lambda v, x: fold.apply_folded(model, v, pairs, x, train=False))(folded, x)
    np.testing.assert_allclose(np.asarray(out), np.asarray(plain), rtol=1e-4, atol=1e-4)


def test_export_function_holds_folded_weights_and_the_predictor_agrees():
    from sfs_jax.classes import ClassInfo, ClassTable
    from sfs_jax.deploy import artifact
    from sfs_jax.deploy.predictor import Predictor

    model = models.create("bisenet", C, width=16)
    variables, x = setup(model, batch=1)
    plain = artifact.inference_function(model, variables)
    folded = artifact.inference_function(model, variables, fold_batch_norm=True)
    program = str(jax.make_jaxpr(folded)(x))
    assert "rsqrt" not in program  # every BatchNorm of BiSeNet folded, at trace time
    (p_scores, _), (f_scores, f_ids) = jax.jit(plain)(x), jax.jit(folded)(x)
    np.testing.assert_allclose(np.asarray(f_scores), np.asarray(p_scores), atol=1e-4)
    table = ClassTable("t", tuple(ClassInfo(i, f"c{i}", (i, i, i), i % 2 == 0) for i in range(C)))
    predictor = Predictor(model, variables, table, fold_batch_norm=True)
    ids = predictor.predict(np.asarray(x[0]))
    assert (ids == np.asarray(f_ids[0])).mean() > 0.999


def test_the_predictor_folds_once_per_input_signature_and_agrees_with_the_plain_one():
    from sfs_jax.classes import ClassInfo, ClassTable
    from sfs_jax.deploy.predictor import Predictor

    model = models.create("bisenet", C, width=16)
    variables, x = setup(model, batch=1)
    table = ClassTable("t", tuple(ClassInfo(i, f"c{i}", (i, i, i), i % 2 == 0) for i in range(C)))
    plain = Predictor(model, variables, table)
    folded = Predictor(model, variables, table, fold_batch_norm=True)
    frame = np.asarray(x[0])
    # resized inside the pipeline: the pairs are found at the network's 24×40 input
    p_ids, p_scores = plain.predict(frame, return_scores=True, resize_to=(24, 40))
    f_ids, f_scores = folded.predict(frame, return_scores=True, resize_to=(24, 40))
    np.testing.assert_allclose(f_scores, p_scores, atol=1e-4)
    assert (f_ids == p_ids).mean() > 0.999
    fn, weights = folded.compile_with_weights((1, *frame.shape), resize_to=(24, 40),
                                              return_scores=True)
    leaves = jax.tree_util.tree_leaves
    assert fold.FOLDED in weights and not leaves(weights["batch_stats"])  # BiSeNet: all fold
    assert leaves(variables["batch_stats"])
    assert "rsqrt" not in fn.as_text()  # the compiled call takes folded weights: no BatchNorm
    assert "rsqrt" in plain.compile((1, *frame.shape), resize_to=(24, 40),
                                    return_scores=True).as_text()
