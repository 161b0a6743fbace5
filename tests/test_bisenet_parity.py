"""Our BiSeNet V1 against a PyTorch BiSeNet V1 written from the published design
(:mod:`sfs_jax.benchmarks.torch_bisenet`, the reference module names) with the same random weights
and non-trivial BatchNorm statistics: main and both auxiliary logits in eval mode and in one
training-mode forward (batch statistics), the updated running statistics, parameter counts, for
both FFM attentions (``model.ffm``).

Parity runs in float64 on both sides (values drawn in float32, so both hold the same numbers):
a training-mode BatchNorm over a batch of 2 at 1×1 (the attention vectors) amplifies float32
rounding to ~1e-4, which would hide a real difference of that size. One float32 eval forward
checks the dtype the library trains in, at an odd size.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _parity import jax_forwards, max_abs, nchw, nhwc, random_variables

from sfs_jax import config as config_lib
from sfs_jax import models
from sfs_jax.models.bisenet import BiSeNet

torch = pytest.importorskip("torch")
tb = pytest.importorskip("sfs_jax.benchmarks.torch_bisenet")

C, WIDTH, SHAPE = 5, 32, (2, 64, 64, 3)  # batch 2: train-mode BN needs two values per channel
TOL = 1e-5  # absolute, on logits of magnitude ~10-100


def _torch_forward(tnet, x, train: bool):
    tnet.train(train)
    with torch.no_grad():
        logits, (aux8, aux16) = tnet(torch.from_numpy(nchw(x)))
    return nhwc(logits), (nhwc(aux8), nhwc(aux16))


@pytest.fixture(scope="module", params=["v1", "bn"])
def float64_pair(request):
    """Both networks' eval and train outputs (and updated running statistics), float64."""
    ffm = request.param
    with jax.enable_x64(True):
        net = BiSeNet(C, width=WIDTH, ffm=ffm, dtype=jnp.float64)
        x = np.random.default_rng(1).standard_normal(SHAPE).astype(np.float32).astype(np.float64)
        variables = random_variables(net, x, seed=0, dtype=np.float64)
        evaluated, trained, new_stats = jax_forwards(net, variables, jnp.asarray(x))
        variables, evaluated, trained, new_stats = jax.device_get(  # NumPy float64 from here
            (variables, evaluated, trained, new_stats))
    tnet = tb.load_flax_variables(tb.build_bisenet(C, width=WIDTH, ffm=ffm), variables).double()
    t_eval = _torch_forward(tnet, x, False)
    t_train = _torch_forward(tnet, x, True)  # also updates tnet's running statistics
    return dict(ffm=ffm, variables=variables, evaluated=evaluated, trained=trained,
                new_stats=new_stats, t_eval=t_eval, t_train=t_train, tnet=tnet)


def _assert_outputs_match(ours, theirs):
    (logits, (aux8, aux16)), (t_logits, (t_aux8, t_aux16)) = ours, theirs
    for name, a, b in (("main", logits, t_logits), ("aux 1/8", aux8, t_aux8),
                       ("aux 1/16", aux16, t_aux16)):
        assert a.shape == b.shape, name
        assert np.abs(b).max() > 1.0, name  # the comparison is not between near-zero maps
        assert max_abs(a, b) <= TOL, (name, max_abs(a, b))


def test_eval_logits_match_torch(float64_pair):
    p = float64_pair
    assert p["evaluated"][0].shape == (2, 8, 8, C) and p["evaluated"][1][1].shape == (2, 4, 4, C)
    _assert_outputs_match(p["evaluated"], p["t_eval"])


def test_train_forward_matches_torch(float64_pair):
    p = float64_pair
    _assert_outputs_match(p["trained"], p["t_train"])
    # With batch statistics the outputs differ from eval mode (the running ones are random).
    assert max_abs(p["trained"][0], p["evaluated"][0]) > 1e-2


def test_running_statistics_update_like_torch(float64_pair):
    """Running means follow PyTorch exactly (momentum 0.1). Running variances differ by design
    of the two libraries: Flax averages the biased batch variance, PyTorch the unbiased one
    (× n/(n−1), n = values per channel); undoing that factor, they agree."""
    p = float64_pair
    key_map = tb.bisenet_key_map(18, p["ffm"])
    state = p["tnet"].state_dict()
    stats = {"batch_stats": p["new_stats"]}
    old = {"batch_stats": p["variables"]["batch_stats"]}
    counts = values_per_channel(p["tnet"], SHAPE)
    assert min(counts.values()) == 2  # the 1×1 attention BNs: the factor n/(n-1) is 2 there
    n_checked = 0
    for key, (coll, path, _) in key_map.items():
        if coll != "batch_stats":
            continue
        ours, before = stats, old
        for k in (coll, *path):
            ours, before = ours[k], before[k]
        theirs = state[key].numpy()
        if key.endswith("running_mean"):
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-10, err_msg=key)
        else:
            n = counts[key.rsplit(".", 1)[0]]
            np.testing.assert_allclose(ours - 0.9 * before, (theirs - 0.9 * before) * (n - 1) / n,
                                       rtol=1e-9, atol=1e-12, err_msg=key)
        n_checked += 1
    assert n_checked == sum(1 for v in key_map.values() if v[0] == "batch_stats")


def values_per_channel(tnet, shape) -> dict[str, int]:
    """B·H·W each BatchNorm of ``tnet`` sees on an input of NHWC ``shape`` (by forward hooks)."""
    seen, handles = {}, []
    for name, module in tnet.named_modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            def hook(module, inputs, output, name=name):  # returns None: output unchanged
                seen.setdefault(name, inputs[0][:, 0].numel())

            handles.append(module.register_forward_hook(hook))
    tnet.eval()
    with torch.no_grad():
        tnet(torch.zeros((shape[0], 3, shape[1], shape[2]), dtype=torch.float64))
    for handle in handles:
        handle.remove()
    return seen


def test_float32_eval_matches_torch_at_an_odd_size():
    """float32, the dtype the library trains in, at 70×90: the 1/32 map (3×3) is not half the
    1/16 one (5×6), so the context path resizes (nearest, half-pixel) instead of repeating."""
    net = BiSeNet(C, width=WIDTH)
    x = np.random.default_rng(2).standard_normal((1, 70, 90, 3)).astype(np.float32)
    variables = random_variables(net, x, seed=3)
    ours = jax.device_get(jax.jit(lambda v, x: net.apply(v, x))(variables, x))
    theirs = _torch_forward(tb.load_flax_variables(tb.build_bisenet(C, width=WIDTH), variables),
                            x, False)
    assert ours[1][1].shape == (1, 5, 6, C)
    for a, b in ((ours[0], theirs[0]), *zip(ours[1], theirs[1], strict=True)):
        assert max_abs(a, b) <= TOL * np.abs(b).max()  # relative to the logits' range


@pytest.mark.parametrize("ffm,count", [("v1", 11_601_999), ("bn", 11_604_175)])
def test_parameter_counts_equal(ffm, count):
    shapes = jax.eval_shape(BiSeNet(C, width=WIDTH, ffm=ffm).init, jax.random.key(0),
                            jnp.zeros(SHAPE))
    ours = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(shapes["params"]))
    assert ours == tb.parameter_count(tb.build_bisenet(C, width=WIDTH, ffm=ffm)) == count
    # 'bn' replaces 256→64→256 (2·256·64 weights) by 256→256 + BN scale and bias.
    if ffm == "bn":
        assert count - 11_601_999 == (2 * WIDTH) ** 2 + 2 * (2 * WIDTH) - 2 * (2 * WIDTH) ** 2 // 4


def test_loading_the_other_ffm_is_refused():
    shapes = jax.eval_shape(BiSeNet(C, width=WIDTH, ffm="bn").init, jax.random.key(0),
                            jnp.zeros(SHAPE))
    variables = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    with pytest.raises(ValueError,
                       match=r"not mapped: .*ffm/att_bn/scale.*absent: .*ffm/att_conv1/kernel"):
        tb.load_flax_variables(tb.build_bisenet(C, width=WIDTH, ffm="v1"), variables)


def test_model_ffm_config_key_reaches_the_network():
    config = config_lib.base_config()
    assert config.model.ffm == "v1"
    assert models.create_from_config(config.model, C).net.ffm == "v1"
    config = config_lib.apply_overrides(config, {"model.ffm": "bn"})
    model = models.create_from_config(config.model, C)
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 64, 64, 3), jnp.uint8))
    assert set(shapes["params"]["net"]["ffm"]) == {"conv", "att_conv", "att_bn"}
    assert set(shapes["batch_stats"]["net"]["ffm"]) == {"conv", "att_bn"}
    with pytest.raises(ValueError, match="model.ffm must be one of"):
        models.create("bisenet", C, ffm="mlp")
    with pytest.raises(ValueError, match="model.ffm='bn' does not apply to model 'swiftnet'"):
        models.create("swiftnet", C, ffm="bn")
    assert models.create("swiftnet", C, ffm="v1").net.width == 128  # the default is accepted
