"""SegNet: shapes at odd sizes (with and without DCRM), VGG16-BN widths, gradients."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _model_helpers import assert_every_parameter_gets_a_gradient, created_at_odd_size

import sfs_jax.models.segnet as segnet

# torchvision's vgg16_bn().features holds 14,723,136 parameters; 4,224 of them are conv biases,
# which SegNet's conv + BN units do without.
VGG16_BN_FEATURES_NO_CONV_BIAS = 14_723_136 - 4_224


@pytest.mark.parametrize("dcrm", [None, {"pool": 8}])
def test_create_segnet_shapes_at_odd_size(dcrm):
    (logits, aux), variables = created_at_odd_size("segnet", dcrm)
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
    w = jnp.asarray(np.random.default_rng(2).normal(size=(2, 35, 37, 3)).astype(np.float32))
    assert_every_parameter_gets_a_gradient(net, x, lambda logits, _: jnp.sum(logits * w))
