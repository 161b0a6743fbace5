"""The step profile's grouping: HLO instructions land in the group their name scopes say."""

import collections

import jax
import jax.numpy as jnp
import pytest

from sfs_jax.benchmarks import step_profile
from sfs_jax.models import conv, layers


def _groups(method: str) -> collections.Counter:
    def loss(x, k):
        y = conv.conv2d(x, k, (1, 1), ((1, 1), (1, 1)))
        y = layers.resize(y, (20, 24))
        with jax.named_scope("loss"):
            return jnp.mean(jax.nn.log_softmax(y) ** 2)

    x, k = jnp.ones((2, 10, 12, 8)), jnp.ones((3, 3, 8, 16))
    with layers.conv_method(method):
        text = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(x, k).compile().as_text()
    found = collections.Counter()
    for info in step_profile.parse_hlo(text).values():
        group, key = step_profile.classify_jax(info)
        found[group] += 1
        if key is not None:
            assert key == step_profile.conv_key(3, 3, 8, 16, 10, 12)
    return found


@pytest.mark.parametrize("method", ["matmul_grads", "xla"])
def test_a_convs_forward_and_both_gradients_are_told_apart(method):
    found = _groups(method)
    for group in ("conv forward", "conv backward dx", "conv backward dW"):
        assert found[group] > 0, (group, found)
    assert found["resize"] + found["loss (OHEM)"] > 0, found  # small maps fuse the two


def test_apportion_puts_both_frameworks_in_step_time():
    result = {"groups": {"conv forward": 300.0, "rest": 100.0}, "step_wall_ms": 200.0}
    assert step_profile.apportion(result) == {"conv forward": 150.0, "rest": 50.0}


def test_a_gradient_convolution_without_metadata_is_named_by_its_kernels_shape():
    key = step_profile.conv_key(3, 3, 8, 16, 10, 12)
    kernels = {(3, 3, 8, 16): key}
    dw = {"opcode": "convolution", "shape": "f32[16,3,3,8]{3,2,1,0}", "op_names": []}
    dx = {"opcode": "convolution", "shape": "f32[2,10,12,8]{3,2,1,0}", "op_names": []}
    assert step_profile.classify_jax(dw, kernels) == ("conv backward dW", key)
    assert step_profile.classify_jax(dx, kernels) == ("conv backward dx", None)
    fused = {"opcode": "fusion", "shape": "f32[16,3,3,8]{3,2,1,0}", "op_names": [],
             "inner_ops": [dw]}
    assert step_profile.classify_jax(fused, kernels) == ("conv backward dW", key)
