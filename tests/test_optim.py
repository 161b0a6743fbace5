"""Schedule values, weight-decay mask and SGD steps against hand-computed PyTorch-style updates."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from sfs_jax.config import base_config
from sfs_jax.models.layers import ConvBNReLU, conv
from sfs_jax.optim import backbone_mask, lr_schedule, make_optimizer, weight_decay_mask


def _cfg(**kw):
    return ml_collections.ConfigDict({**base_config().train.to_dict(), **kw})


def test_schedule_values_follow_the_formula():
    lr, steps, warmup, power = 0.01, 1000, 100, 0.9
    s = lr_schedule(_cfg(lr=lr, steps=steps, warmup=warmup, power=power))
    assert float(s(0)) == 0.0
    assert float(s(50)) == pytest.approx(lr * 0.5, rel=1e-6)
    assert float(s(warmup)) == pytest.approx(lr, rel=1e-6)  # end of warm-up: the peak
    mid = warmup + (steps - warmup) // 2
    assert float(s(mid)) == pytest.approx(lr * 0.5**power, rel=1e-6)
    last = steps - 1  # the last update
    assert float(s(last)) == pytest.approx(lr * (1 / (steps - warmup)) ** power, rel=1e-5)
    assert float(s(steps)) == 0.0 and float(s(steps + 10)) == 0.0
    # jit-able on a traced int32 step, as train_step uses it
    np.testing.assert_allclose(jax.jit(s)(jnp.int32(mid)), lr * 0.5**power, rtol=1e-6)


def test_schedule_warmup_init_and_no_warmup():
    s = lr_schedule(_cfg(lr=0.1, steps=10, warmup=4), warmup_init=0.1)
    assert float(s(0)) == pytest.approx(0.01)
    assert float(s(2)) == pytest.approx(0.1 * (0.1 + 0.9 * 0.5))
    s = lr_schedule(_cfg(lr=0.1, steps=10, warmup=0, power=1.0))
    assert float(s(0)) == pytest.approx(0.1) and float(s(5)) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="train.warmup"):
        lr_schedule(_cfg(steps=10, warmup=10))


class Net(nn.Module):
    """conv (no bias) + BN, a conv with bias, a Dense: the leaf kinds a real net has."""

    @nn.compact
    def __call__(self, x, train=False):
        x = ConvBNReLU(4, name="backbone")(x, train)
        x = conv(3, 1, use_bias=True, name="head")(x)
        return nn.Dense(2, name="fc")(x.mean((1, 2)))


@functools.lru_cache(maxsize=1)
def _params():
    return Net().init(jax.random.PRNGKey(0), jnp.zeros((1, 6, 6, 3)))["params"]


def test_weight_decay_mask_only_kernels():
    mask = weight_decay_mask(_params())
    flat = {"/".join(k): v for k, v in _flatten(mask).items()}
    assert flat == {
        "backbone/Conv_0/kernel": True,
        "backbone/BatchNorm_0/scale": False,
        "backbone/BatchNorm_0/bias": False,
        "head/kernel": True,
        "head/bias": False,
        "fc/kernel": True,
        "fc/bias": False,
    }
    bb = {"/".join(k): v for k, v in _flatten(backbone_mask(_params())).items()}
    assert bb["backbone/Conv_0/kernel"] and not bb["head/kernel"] and not bb["fc/bias"]


def _flatten(tree):
    from flax.traverse_util import flatten_dict

    return flatten_dict(jax.tree_util.tree_map(bool, tree))


@pytest.mark.parametrize("head_mult", [1.0, 10.0])
def test_update_equals_hand_computed_sgd_momentum_coupled_decay(head_mult):
    lr, m, wd, steps, warmup = 0.1, 0.9, 0.01, 20, 2
    cfg = _cfg(lr=lr, momentum=m, weight_decay=wd, steps=steps, warmup=warmup, power=0.9,
               head_lr_mult=head_mult)
    params = _params()
    tx = make_optimizer(cfg, params)
    state = tx.init(params)
    mask = weight_decay_mask(params)
    head = jax.tree_util.tree_map(lambda b: not b, backbone_mask(params))
    rng = np.random.default_rng(0)

    ref_p = jax.tree_util.tree_map(np.asarray, params)
    buf = jax.tree_util.tree_map(np.zeros_like, ref_p)
    p = params
    for t in range(4):  # across the warm-up boundary
        grads = jax.tree_util.tree_map(lambda x: rng.normal(size=x.shape).astype(np.float32), p)
        updates, state = tx.update(grads, state, p)
        p = optax.apply_updates(p, updates)
        # PyTorch SGD: d = g + wd·p (decayed leaves); buf = m·buf + d; p -= lr_t·mult·buf
        lr_t = lr * t / warmup if t < warmup else lr * (1 - (t - warmup) / (steps - warmup)) ** 0.9
        buf = jax.tree_util.tree_map(lambda b, g, x, d: m * b + g + (wd * x if d else 0.0),
                                     buf, jax.tree_util.tree_map(np.asarray, grads), ref_p, mask)
        ref_p = jax.tree_util.tree_map(
            lambda x, b, h, lr_t=lr_t: x - lr_t * (head_mult if h else 1.0) * b, ref_p, buf, head)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
                           p, ref_p)


def test_head_lr_mult_needs_a_backbone():
    params = {"head": {"kernel": jnp.ones((2, 2))}}
    with pytest.raises(ValueError, match="backbone"):
        make_optimizer(_cfg(head_lr_mult=10.0), params)
