"""Values, not shapes, for the comparison networks of the paper's Table 3, against PyTorch:

- SegNet, the whole network, against a PyTorch SegNet (``max_pool2d(ceil_mode=True,
  return_indices=True)`` / ``max_unpool2d`` with the pre-pool size) at an odd size;
- ERF-PSPNet's pyramid-pooling decoder against PyTorch (``adaptive_avg_pool2d``, bilinear
  ``align_corners=False``) on a 7×9 map (the 8-bin level then upsamples one axis);
- Inception-FCN's Inception A and E blocks against PyTorch blocks written from torchvision's.

Random weights and non-trivial BatchNorm statistics (``_parity.random_variables``), float64 on
both sides, eval mode. The PyTorch modules name their submodules like ours, so
``_parity.named_key_map`` maps every tensor.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _parity import max_abs, named_key_map, nchw, nhwc, random_variables

from sfs_jax.models import erfpspnet, inception_fcn, segnet

torch = pytest.importorskip("torch")
tb = pytest.importorskip("sfs_jax.benchmarks.torch_bisenet")
tnn, F = torch.nn, torch.nn.functional


def _forward64(module, variables, *inputs):
    with jax.enable_x64(True):
        return jax.device_get(jax.jit(lambda v, *a: module.apply(v, *a))(variables, *inputs))




class ConvBNReLU(tnn.Module):
    """Our ``layers.ConvBNReLU`` (submodules ``Conv_0``, ``BatchNorm_0``)."""

    def __init__(self, cin: int, cout: int, k: int = 3):
        super().__init__()
        self.Conv_0 = tnn.Conv2d(cin, cout, k, padding=k // 2, bias=False)
        self.BatchNorm_0 = tnn.BatchNorm2d(cout)

    def forward(self, x):
        return F.relu(self.BatchNorm_0(self.Conv_0(x)))


def _twin(module, variables, *shape_args):
    """Load ``variables`` into torch ``module`` by the shared names, float64, eval mode."""
    tb.load_mapped(module, variables, named_key_map(variables))
    return module.double().eval()


def _run(tmodule, *arrays):
    with torch.no_grad():
        return nhwc(tmodule(*(torch.from_numpy(nchw(a)) for a in arrays)))


class TorchSegNet(tnn.Module):
    def __init__(self, num_classes: int):
        super().__init__()
        cin = 3
        for b, widths in enumerate(segnet.ENCODER, start=1):
            for i, f in enumerate(widths, start=1):
                setattr(self, f"enc{b}_{i}", ConvBNReLU(cin, f))
                cin = f
        for b, widths in zip(range(5, 0, -1), segnet.DECODER, strict=True):
            for i, f in enumerate(widths, start=1):
                setattr(self, f"dec{b}_{i}", ConvBNReLU(cin, f))
                cin = f
        self.classifier = tnn.Conv2d(cin, num_classes, 3, padding=1, bias=True)

    def forward(self, x):
        pools = []
        for b, widths in enumerate(segnet.ENCODER, start=1):
            for i in range(1, len(widths) + 1):
                x = getattr(self, f"enc{b}_{i}")(x)
            size = x.shape[2:]
            x, idx = F.max_pool2d(x, 2, 2, ceil_mode=True, return_indices=True)
            pools.append((idx, size))
        for b, widths in zip(range(5, 0, -1), segnet.DECODER, strict=True):
            idx, size = pools[b - 1]
            x = F.max_unpool2d(x, idx, 2, 2, output_size=size)
            for i in range(1, len(widths) + 1):
                x = getattr(self, f"dec{b}_{i}")(x)
        return self.classifier(x)


def test_segnet_matches_torch_at_an_odd_size():
    net = segnet.SegNet(num_classes=5, dtype=jnp.float64)
    x = np.random.default_rng(2).normal(size=(1, 19, 23, 3))  # 19×23 → 10×12 → … → 1×1
    variables = jax.device_get(random_variables(net, x, seed=3, dtype=np.float64))
    (got, aux) = _forward64(net, variables, x)
    want = _run(_twin(TorchSegNet(5), variables), x)
    assert got.shape == want.shape == (1, 19, 23, 5) and aux == ()
    assert np.abs(want).max() > 0.1
    assert max_abs(got, want) <= 1e-8 * np.abs(want).max()


class TorchPSP(tnn.Module):
    def __init__(self, cin: int, num_classes: int, bins=(1, 2, 4, 8), branch: int = 32,
                 fuse: int = 256):
        super().__init__()
        self.bins = bins
        for b in bins:
            setattr(self, f"pool{b}", ConvBNReLU(cin, branch, 1))
        self.fuse = ConvBNReLU(cin + len(bins) * branch, fuse, 3)
        self.classifier = tnn.Conv2d(fuse, num_classes, 1, bias=True)

    def forward(self, x):
        size, feats = x.shape[2:], [x]
        for b in self.bins:
            y = getattr(self, f"pool{b}")(F.adaptive_avg_pool2d(x, b))
            feats.append(F.interpolate(y, size=size, mode="bilinear", align_corners=False))
        return self.classifier(self.fuse(torch.cat(feats, 1)))


def test_erfpspnet_psp_decoder_matches_torch():
    psp = erfpspnet.PSPDecoder(num_classes=5, dtype=jnp.float64)
    x = np.random.default_rng(4).normal(size=(2, 7, 9, 128))
    variables = jax.device_get(random_variables(psp, x, seed=5, dtype=np.float64))
    got = _forward64(psp, variables, x)
    want = _run(_twin(TorchPSP(128, 5), variables), x)
    assert got.shape == want.shape == (2, 7, 9, 5) and np.abs(want).max() > 1.0
    # adaptive-pool weights are built in float32 (layers._adaptive_bins): ~1e-8 relative
    assert max_abs(got, want) <= 1e-6 * np.abs(want).max()


class BasicConv(tnn.Module):
    """torchvision's ``BasicConv2d`` with 'same' padding, as ours."""

    def __init__(self, cin: int, cout: int, kernel):
        super().__init__()
        self.conv = tnn.Conv2d(cin, cout, kernel, padding="same", bias=False)
        self.bn = tnn.BatchNorm2d(cout, eps=1e-3)

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)))


def _avg3(x):
    return F.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=True)


class TorchInceptionA(tnn.Module):
    def __init__(self, cin: int, pool_features: int, c):
        super().__init__()
        self.branch1x1 = BasicConv(cin, c(64), 1)
        self.branch5x5_1 = BasicConv(cin, c(48), 1)
        self.branch5x5_2 = BasicConv(c(48), c(64), 5)
        self.branch3x3dbl_1 = BasicConv(cin, c(64), 1)
        self.branch3x3dbl_2 = BasicConv(c(64), c(96), 3)
        self.branch3x3dbl_3 = BasicConv(c(96), c(96), 3)
        self.branch_pool = BasicConv(cin, c(pool_features), 1)

    def forward(self, x):
        return torch.cat([self.branch1x1(x), self.branch5x5_2(self.branch5x5_1(x)),
                          self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x))),
                          self.branch_pool(_avg3(x))], 1)


class TorchInceptionE(tnn.Module):
    def __init__(self, cin: int, c):
        super().__init__()
        self.branch1x1 = BasicConv(cin, c(320), 1)
        self.branch3x3_1 = BasicConv(cin, c(384), 1)
        self.branch3x3_2a = BasicConv(c(384), c(384), (1, 3))
        self.branch3x3_2b = BasicConv(c(384), c(384), (3, 1))
        self.branch3x3dbl_1 = BasicConv(cin, c(448), 1)
        self.branch3x3dbl_2 = BasicConv(c(448), c(384), 3)
        self.branch3x3dbl_3a = BasicConv(c(384), c(384), (1, 3))
        self.branch3x3dbl_3b = BasicConv(c(384), c(384), (3, 1))
        self.branch_pool = BasicConv(cin, c(192), 1)

    def forward(self, x):
        b3 = self.branch3x3_1(x)
        bd = self.branch3x3dbl_2(self.branch3x3dbl_1(x))
        return torch.cat([self.branch1x1(x), self.branch3x3_2a(b3), self.branch3x3_2b(b3),
                          self.branch3x3dbl_3a(bd), self.branch3x3dbl_3b(bd),
                          self.branch_pool(_avg3(x))], 1)


@pytest.mark.parametrize("block", ["A", "E"])
def test_inception_blocks_match_torch(block):
    mult, cin = 0.25, 24
    c = lambda n: inception_fcn.scaled(n, mult)  # noqa: E731
    if block == "A":
        ours = inception_fcn.InceptionA(pool_features=32, width_mult=mult, dtype=jnp.float64)
        theirs = TorchInceptionA(cin, 32, c)
    else:
        ours = inception_fcn.InceptionE(width_mult=mult, dtype=jnp.float64)
        theirs = TorchInceptionE(cin, c)
    x = np.random.default_rng(6).normal(size=(2, 9, 11, cin))
    variables = jax.device_get(random_variables(ours, x, seed=7, dtype=np.float64))
    got = _forward64(ours, variables, x)
    want = _run(_twin(theirs, variables), x)
    assert got.shape == want.shape and np.abs(want).max() > 1.0
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
