"""SegNet: shapes at odd sizes (with and without DCRM), VGG16-BN widths, gradients."""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfs_jax.models
import sfs_jax.models.segnet as segnet

# torchvision's vgg16_bn().features holds 14,723,136 parameters; 4,224 of them are conv biases,
# which SegNet's conv + BN units do without.
VGG16_BN_FEATURES_NO_CONV_BIAS = 14_723_136 - 4_224


def _filled_variables(net: nn.Module, *args) -> dict:
    """Variables of the net's shapes filled from NumPy (He-normal kernels, unit BN): much cheaper
    than compiling ``init``, and all a gradient-flow check needs."""
    rng = np.random.default_rng(0)

    def fill(path, s):
        name = path[-1].key
        if name == "kernel":
            std = math.sqrt(2.0 / math.prod(s.shape[:-1]))
            return jnp.asarray(rng.normal(size=s.shape).astype(np.float32) * std)
        return jnp.ones(s.shape) if name in ("scale", "var") else jnp.zeros(s.shape)

    shapes = jax.eval_shape(net.init, jax.random.key(0), *args)
    return jax.tree_util.tree_map_with_path(fill, shapes)


@pytest.mark.parametrize("dcrm", [None, {"pool": 8}])
def test_create_segnet_shapes_at_odd_size(dcrm):
    model = sfs_jax.models.create("segnet", 11, dcrm=dcrm)
    x = jnp.zeros((2, 67, 93, 3), jnp.uint8)
    (logits, aux), variables = jax.eval_shape(
        lambda k: model.init_with_output(k, x, True), jax.random.key(0))
    assert logits.shape == (2, 67, 93, 11) and aux == ()
    assert ("dcrm" in variables["params"]) == (dcrm is not None)


def test_segnet_is_full_resolution_with_vgg16_widths():
    net = segnet.SegNet(num_classes=11)
    x = jnp.zeros((1, 67, 93, 3))
    (logits, aux), variables = jax.eval_shape(
        lambda k: net.init_with_output(k, x), jax.random.key(0))
    assert logits.shape == (1, 67, 93, 11) and aux == ()
    p = variables["params"]
    enc = sum(math.prod(leaf.shape) for k, v in p.items() if k.startswith("enc")
              for leaf in jax.tree.leaves(v))
    assert enc == VGG16_BN_FEATURES_NO_CONV_BIAS
    # Decoder: mirrored widths, block 5 first, ending at 64 channels before the classifier.
    widths = {k: v["Conv_0"]["kernel"].shape for k, v in p.items() if k.startswith("dec")}
    assert widths["dec5_1"] == (3, 3, 512, 512) and widths["dec4_3"] == (3, 3, 512, 256)
    assert widths["dec3_3"] == (3, 3, 256, 128) and widths["dec2_2"] == (3, 3, 128, 64)
    assert widths["dec1_1"] == (3, 3, 64, 64) and len(widths) == 12
    assert p["classifier"]["kernel"].shape == (3, 3, 64, 11)


@pytest.mark.slow
def test_every_segnet_parameter_gets_a_gradient():
    net = segnet.SegNet(num_classes=3)
    x = jnp.asarray(np.random.default_rng(1).normal(size=(2, 35, 37, 3)).astype(np.float32))
    variables = _filled_variables(net, x)
    w = jnp.asarray(np.random.default_rng(2).normal(size=(2, 35, 37, 3)).astype(np.float32))

    def loss(params):
        (logits, _), _ = net.apply({"params": params, "batch_stats": variables["batch_stats"]},
                                   x, True, mutable=["batch_stats"])
        return jnp.sum(logits * w)

    grads = jax.jit(jax.grad(loss))(variables["params"])
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    dead = [jax.tree_util.keystr(p) for p, g in flat if not np.any(np.asarray(g) != 0)]
    assert not dead, f"parameters without gradient: {dead}"
    assert all(np.all(np.isfinite(np.asarray(g))) for _, g in flat)
