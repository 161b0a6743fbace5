"""ResNet backbone: stage shapes and strides, torchvision-like names, parameter counts, dtypes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax.models.resnet import ResNet, resnet_depth


def _shapes(depth: int, h: int, w: int, dtype=jnp.float32):
    model = ResNet(depth, dtype=dtype)
    x = jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32)
    variables = jax.eval_shape(model.init, jax.random.key(0), x)
    feats = jax.eval_shape(model.apply, variables, x)
    return variables, feats


@pytest.mark.parametrize("h,w", [(64, 80), (250, 330)])
def test_stage_shapes_follow_torchvision_padding(h, w):
    _, feats = _shapes(18, h, w)

    def down(n: int, times: int) -> int:  # every stride-2 op here maps n → ceil(n / 2)
        for _ in range(times):
            n = -(-n // 2)
        return n

    for i, (stride, ch) in enumerate(zip((4, 8, 16, 32), (64, 128, 256, 512), strict=True)):
        want = (1, down(h, i + 2), down(w, i + 2), ch)
        assert feats[f"s{stride}"].shape == want
        assert feats[f"pre_s{stride}"].shape == want
    assert feats["s32"].shape[1:3] == ((8, 11) if h == 250 else (2, 3))


@pytest.mark.parametrize("depth,count", [(18, 11_176_512), (34, 21_284_672)])
def test_parameter_count_is_torchvision_without_fc(depth, count):
    # torchvision: resnet18 11,689,512 and resnet34 21,797,672 parameters, fc = 512·1000 + 1000.
    variables, _ = _shapes(depth, 64, 64)
    assert sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["params"])) == count


def test_names_mirror_torchvision():
    variables, _ = _shapes(34, 64, 64)
    params = variables["params"]
    assert {"conv1", "bn1", "layer1_0", "layer1_2", "layer2_3", "layer3_5", "layer4_2"} <= set(
        params)
    assert "layer3_6" not in params
    assert set(params["layer2_0"]) == {"conv1", "bn1", "conv2", "bn2", "downsample_conv",
                                       "downsample_bn"}
    assert set(params["layer1_0"]) == {"conv1", "bn1", "conv2", "bn2"}
    assert params["conv1"]["kernel"].shape == (7, 7, 3, 64)
    assert set(variables["batch_stats"]["layer4_0"]["downsample_bn"]) == {"mean", "var"}


def test_bfloat16_compute_float32_params():
    variables, feats = _shapes(18, 64, 64, jnp.bfloat16)
    assert {x.dtype for x in jax.tree.leaves(variables)} == {jnp.dtype(jnp.float32)}
    assert {x.dtype for x in feats.values()} == {jnp.dtype(jnp.bfloat16)}


def test_stage_output_is_relu_of_pre_activation_sum():
    model = ResNet(18)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((1, 32, 32, 3)), jnp.float32)
    # Random values into the initialised structure (compiling ``init`` costs far more on CPU).
    variables = jax.tree.map(
        lambda s: jnp.asarray(rng.uniform(0.5, 1.5, s.shape) * 0.1, jnp.float32),
        jax.eval_shape(model.init, jax.random.key(1), x))
    variables["params"] = jax.tree.map(
        lambda a: jnp.asarray(rng.standard_normal(a.shape) * 0.1, jnp.float32), variables["params"])
    feats = jax.jit(model.apply)(variables, x)
    for stride in (4, 8, 16, 32):
        pre = np.asarray(feats[f"pre_s{stride}"])
        assert (pre < 0).any()  # the sum is really taken before the ReLU
        np.testing.assert_array_equal(np.asarray(feats[f"s{stride}"]), np.maximum(pre, 0))


def test_resnet_depth_names():
    assert resnet_depth("resnet18") == 18
    assert resnet_depth("ResNet34") == 34
    assert resnet_depth(18) == 18
    with pytest.raises(ValueError, match="resnet50"):
        resnet_depth("resnet50")
