"""Our SwiftNet against a PyTorch SwiftNet written from the published design in the layout of
the authors' code (:mod:`sfs_jax.benchmarks.torch_swiftnet`) with the same random weights and
non-trivial BatchNorm statistics: logits in eval mode and in one training-mode forward, running
means, parameter counts. A non-square input whose 1/32 map is 3×5 makes the SPP grids (8, 13),
(4, 7), (2, 3) non-trivial (overlapping adaptive-pooling bins, aspect-ratio rounding, bilinear
resizing both ways).

Float64 on both sides as in ``test_bisenet_parity.py``, plus one float32 eval forward at an odd
size.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _parity import jax_forwards, max_abs, nchw, nhwc, random_variables

from sfs_jax.models.swiftnet import SwiftNet, spp_grids

torch = pytest.importorskip("torch")
ts = pytest.importorskip("sfs_jax.benchmarks.torch_swiftnet")

C, WIDTH, SHAPE = 5, 32, (2, 96, 160, 3)
TOL = 1e-5  # absolute, on logits of magnitude ~10-100


def _torch_forward(tnet, x, train: bool):
    tnet.train(train)
    with torch.no_grad():
        return nhwc(tnet(torch.from_numpy(nchw(x))))


@pytest.fixture(scope="module")
def float64_pair():
    with jax.enable_x64(True):
        net = SwiftNet(C, width=WIDTH, dtype=jnp.float64)
        x = np.random.default_rng(1).standard_normal(SHAPE).astype(np.float32).astype(np.float64)
        variables = random_variables(net, x, seed=0, dtype=np.float64)
        (evaluated, _), (trained, _), new_stats = jax_forwards(net, variables, jnp.asarray(x))
        variables, evaluated, trained, new_stats = jax.device_get(
            (variables, evaluated, trained, new_stats))
    tnet = ts.load_flax_variables(ts.build_swiftnet(C, width=WIDTH), variables).double()
    return dict(evaluated=evaluated, trained=trained, new_stats=new_stats,
                t_eval=_torch_forward(tnet, x, False), t_train=_torch_forward(tnet, x, True),
                tnet=tnet)


def test_spp_grids_are_not_trivial_here():
    assert spp_grids(SHAPE[1] // 32, SHAPE[2] // 32) == ((8, 13), (4, 7), (2, 3))


def test_eval_logits_match_torch(float64_pair):
    p = float64_pair
    assert p["evaluated"].shape == p["t_eval"].shape == (2, 24, 40, C)
    assert np.abs(p["t_eval"]).max() > 1.0
    # Float64 everywhere but the adaptive-pooling weights (built in float32): ~1e-7 here.
    assert max_abs(p["evaluated"], p["t_eval"]) <= TOL


def test_train_forward_matches_torch(float64_pair):
    p = float64_pair
    assert max_abs(p["trained"], p["t_train"]) <= TOL
    assert max_abs(p["trained"], p["evaluated"]) > 1e-2


def test_running_means_update_like_torch(float64_pair):
    p = float64_pair
    state = p["tnet"].state_dict()
    checked = 0
    for key, (_, path, _) in ts.swiftnet_key_map().items():
        if key.endswith("running_mean"):
            ours = p["new_stats"]
            for k in path:
                ours = ours[k]
            np.testing.assert_allclose(ours, state[key].numpy(), rtol=0, atol=1e-7, err_msg=key)
            checked += 1
    # Every BatchNorm: 20 in ResNet-18, 5 in the SPP, 2 per upsampling block, 1 before the logits.
    assert checked == sum(isinstance(m, torch.nn.BatchNorm2d) for m in p["tnet"].modules()) == 32


def test_float32_eval_matches_torch_at_an_odd_size():
    """float32 at 70×90: every stage size is odd or not half the next (70→18→9→5→3 rows)."""
    net = SwiftNet(C, width=WIDTH)
    x = np.random.default_rng(2).standard_normal((1, 70, 90, 3)).astype(np.float32)
    variables = random_variables(net, x, seed=3)
    ours, _ = jax.device_get(jax.jit(lambda v, x: net.apply(v, x))(variables, x))
    theirs = _torch_forward(ts.load_flax_variables(ts.build_swiftnet(C, width=WIDTH), variables),
                            x, False)
    assert max_abs(ours, theirs) <= TOL * np.abs(theirs).max()


def test_parameter_counts_equal():
    shapes = jax.eval_shape(SwiftNet(C, width=WIDTH).init, jax.random.key(0), jnp.zeros(SHAPE))
    ours = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(shapes["params"]))
    tnet = ts.build_swiftnet(C, width=WIDTH)
    assert ours == ts.parameter_count(tnet) == 11_240_481
    n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in tnet.modules())
    assert n_bn == len(jax.tree.leaves(shapes["batch_stats"])) // 2


def test_full_output_is_the_bilinear_upsampling(float64_pair):
    """``output='full'`` (what the speed benchmark times) = the native logits upsampled."""
    tnet = float64_pair["tnet"].eval()
    x = torch.randn(1, 3, 64, 96, dtype=torch.float64)
    with torch.no_grad():
        native = tnet(x)
        tnet.output = "full"
        up = tnet(x)
        tnet.output = "native"
    assert tuple(native.shape) == (1, C, 16, 24) and tuple(up.shape) == (1, C, 64, 96)
    torch.testing.assert_close(up, ts.upsample(native, (64, 96)))
