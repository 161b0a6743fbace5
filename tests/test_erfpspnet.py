"""Seq ERF-PSPNet: shapes, ERFNet blocks against PyTorch, the PSP pyramid, dropout, gradients."""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _model_helpers import assert_every_parameter_gets_a_gradient, created_at_odd_size

import sfs_jax.models.erfpspnet as erf
from sfs_jax.models.layers import ConvBNReLU

torch = pytest.importorskip("torch")
tnn = torch.nn


# ----------------------------------------------------------------- PyTorch reference (ERFNet code)


class TorchDownsampler(tnn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = tnn.Conv2d(cin, cout - cin, 3, stride=2, padding=1, bias=True)
        self.pool = tnn.MaxPool2d(2, stride=2)
        self.bn = tnn.BatchNorm2d(cout, eps=1e-5)

    def forward(self, x):
        return torch.relu(self.bn(torch.cat([self.conv(x), self.pool(x)], 1)))


class TorchNB1D(tnn.Module):
    def __init__(self, c, drop, d):
        super().__init__()
        self.conv3x1_1 = tnn.Conv2d(c, c, (3, 1), padding=(1, 0), bias=True)
        self.conv1x3_1 = tnn.Conv2d(c, c, (1, 3), padding=(0, 1), bias=True)
        self.bn1 = tnn.BatchNorm2d(c, eps=1e-5)
        self.conv3x1_2 = tnn.Conv2d(c, c, (3, 1), padding=(d, 0), bias=True, dilation=(d, 1))
        self.conv1x3_2 = tnn.Conv2d(c, c, (1, 3), padding=(0, d), bias=True, dilation=(1, d))
        self.bn2 = tnn.BatchNorm2d(c, eps=1e-5)
        self.dropout = tnn.Dropout2d(drop)

    def forward(self, x):
        y = torch.relu(self.conv3x1_1(x))
        y = torch.relu(self.bn1(self.conv1x3_1(y)))
        y = torch.relu(self.conv3x1_2(y))
        y = self.dropout(self.bn2(self.conv1x3_2(y)))
        return torch.relu(y + x)


def _torch_erfnet_encoder() -> tnn.Module:
    layers = [TorchDownsampler(3, 16), TorchDownsampler(16, 64)]
    layers += [TorchNB1D(64, 0.03, 1) for _ in range(5)] + [TorchDownsampler(64, 128)]
    layers += [TorchNB1D(128, 0.3, d) for _ in range(2) for d in (2, 4, 8, 16)]
    return tnn.Sequential(*layers)


def _randomise(module: tnn.Module, seed: int) -> None:
    """Random weights and BN statistics; the biases our port drops (conv → BN) set to zero."""
    g = torch.Generator().manual_seed(seed)
    for name, p in module.named_parameters():
        with torch.no_grad():
            p.copy_(torch.randn(p.shape, generator=g) * 0.3)
            if name in ("conv.bias", "conv1x3_1.bias", "conv1x3_2.bias"):
                p.zero_()
    for m in module.modules():
        if isinstance(m, tnn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)


def _to_flax(module: tnn.Module) -> dict:
    params, stats = {}, {}
    for name, m in module.named_children():
        if isinstance(m, tnn.Conv2d):
            entry = {"kernel": jnp.asarray(m.weight.detach().numpy().transpose(2, 3, 1, 0))}
            if name in ("conv3x1_1", "conv3x1_2"):
                entry["bias"] = jnp.asarray(m.bias.detach().numpy())
            params[name] = entry
        elif isinstance(m, tnn.BatchNorm2d):
            params[name] = {"scale": jnp.asarray(m.weight.detach().numpy()),
                            "bias": jnp.asarray(m.bias.detach().numpy())}
            stats[name] = {"mean": jnp.asarray(m.running_mean.numpy()),
                           "var": jnp.asarray(m.running_var.numpy())}
    return {"params": params, "batch_stats": stats}


def _nchw(x: np.ndarray):
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def test_non_bottleneck_1d_matches_erfnet_pytorch():
    ref = TorchNB1D(8, 0.3, 4).eval()
    _randomise(ref, 0)
    x = np.random.default_rng(0).normal(size=(2, 11, 13, 8)).astype(np.float32)
    with torch.no_grad():
        want = ref(_nchw(x)).numpy().transpose(0, 2, 3, 1)
    got = erf.NonBottleneck1D(dilation=4, dropout=0.3).apply(_to_flax(ref), jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-4)


def test_downsampler_matches_erfnet_pytorch_and_handles_odd_sizes():
    ref = TorchDownsampler(4, 16).eval()
    _randomise(ref, 1)
    x = np.random.default_rng(1).normal(size=(2, 10, 14, 4)).astype(np.float32)
    with torch.no_grad():
        want = ref(_nchw(x)).numpy().transpose(0, 2, 3, 1)
    block = erf.DownsamplerBlock(16)
    variables = _to_flax(ref)
    np.testing.assert_allclose(np.asarray(block.apply(variables, jnp.asarray(x))), want, atol=1e-4)
    odd = jnp.asarray(np.random.default_rng(2).normal(size=(1, 9, 7, 4)).astype(np.float32))
    assert block.apply(variables, odd).shape == (1, 5, 4, 16)


def test_encoder_parameters_match_erfnet_less_the_dropped_biases():
    ref = _torch_erfnet_encoder()
    dropped = sum(m.conv.bias.numel() for m in ref if isinstance(m, TorchDownsampler))
    dropped += sum(m.conv1x3_1.bias.numel() + m.conv1x3_2.bias.numel()
                   for m in ref if isinstance(m, TorchNB1D))
    want = sum(p.numel() for p in ref.parameters()) - dropped
    x = jnp.zeros((1, 67, 93, 3))
    variables = jax.eval_shape(erf.ERFPSPNet(11).init, jax.random.key(0), x)
    enc = {k: v for k, v in variables["params"].items() if k != "psp"}
    assert sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(enc)) == want


# ----------------------------------------------------------------- the network


@pytest.mark.parametrize("dcrm", [None, {"pool": 4}])
def test_create_erfpspnet_shapes_at_odd_size(dcrm):
    (logits, aux), variables = created_at_odd_size(
        "erfpspnet", dcrm, rngs={"params": jax.random.key(0), "dropout": jax.random.key(1)})
    assert logits.shape == (2, 67, 93, 11) and aux == ()
    assert ("dcrm" in variables["params"]) == (dcrm is not None)


def test_psp_pyramid_levels_and_native_stride():
    net = erf.ERFPSPNet(num_classes=5)
    x = jnp.zeros((1, 67, 93, 3))
    seen: dict[str, tuple] = {}

    def record(next_fun, args, kwargs, context):
        mod = context.module
        if isinstance(mod, ConvBNReLU) and mod.name in ("pool1", "pool2", "pool4", "pool8", "fuse"):
            seen[mod.name] = tuple(args[0].shape)
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(record):
        (logits, aux), _ = jax.eval_shape(lambda k: net.init_with_output(k, x),
                                          jax.random.key(0))
    assert logits.shape == (1, 9, 12, 5) and aux == ()  # 67×93 at stride 8 (ceil) → 9×12
    assert seen == {"pool1": (1, 1, 1, 128), "pool2": (1, 2, 2, 128), "pool4": (1, 4, 4, 128),
                    "pool8": (1, 8, 8, 128), "fuse": (1, 9, 12, 256)}


def test_dropout_needs_a_key_in_training_unless_its_rates_are_zero():
    x = jnp.zeros((1, 35, 37, 3))
    net = erf.ERFPSPNet(num_classes=3)
    variables = jax.eval_shape(net.init, jax.random.key(0), x)
    train = lambda n, **kw: jax.eval_shape(  # noqa: E731
        lambda v: n.apply(v, x, True, mutable=["batch_stats"], **kw), variables)
    with pytest.raises(Exception, match="dropout"):
        train(net)
    train(net, rngs={"dropout": jax.random.key(1)})
    train(erf.ERFPSPNet(num_classes=3, dropout=(0.0, 0.0), decoder_dropout=0.0))


def test_dropout_drops_whole_channels_and_only_in_training():
    class Drop(nn.Module):
        train: bool

        @nn.compact
        def __call__(self, x):
            return erf._dropout(0.5, self.train)(x)

    x = jnp.ones((2, 5, 6, 64))
    y = np.asarray(Drop(True).apply({}, x, rngs={"dropout": jax.random.key(0)}))
    per_channel = y.reshape(2, 30, 64)
    assert np.all(per_channel.min(axis=1) == per_channel.max(axis=1))  # constant over H×W
    assert set(np.unique(y)) == {0.0, 2.0}
    np.testing.assert_array_equal(np.asarray(Drop(False).apply({}, x)), np.asarray(x))


@pytest.mark.slow
def test_every_erfpspnet_parameter_gets_a_gradient():
    net = erf.ERFPSPNet(num_classes=3)
    x = jnp.asarray(np.random.default_rng(3).normal(size=(2, 35, 37, 3)).astype(np.float32))
    w = jnp.asarray(np.random.default_rng(4).normal(size=(2, 5, 5, 3)).astype(np.float32))
    assert_every_parameter_gets_a_gradient(net, x, lambda logits, _: jnp.sum(logits * w),
                                           rngs={"dropout": jax.random.key(5)})
