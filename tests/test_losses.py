"""Losses against NumPy and PyTorch references (the BiSeNet ``OhemCELoss`` recipe)."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from sfs_jax.config import base_config
from sfs_jax.losses import (
    cross_entropy,
    kth_largest_nonnegative,
    ohem_cross_entropy,
    pixel_accuracy,
    segmentation_loss,
)

C = 5
# Jitted once per shape: far fewer compilations than eager op-by-op dispatch of the loop and cond.
ohem = jax.jit(ohem_cross_entropy, static_argnums=(2, 3))
ce = jax.jit(cross_entropy)


def _nll_ref(logits, labels, ignore=255):
    lg = logits.reshape(-1, logits.shape[-1]).astype(np.float64)
    lb = labels.ravel()
    valid = lb != ignore
    logp = lg - lg.max(1, keepdims=True)
    logp = logp - np.log(np.exp(logp).sum(1, keepdims=True))
    nll = np.zeros(lb.shape)
    nll[valid] = -logp[valid, lb[valid]]
    return nll, valid


def ce_ref(logits, labels, ignore=255):
    nll, valid = _nll_ref(logits, labels, ignore)
    return nll[valid].mean() if valid.any() else 0.0


def ohem_ref(logits, labels, thresh=0.7, div=16, ignore=255):
    """Returns (loss, regime) with regime 'hard' or 'topk', as in OhemCELoss."""
    nll, valid = _nll_ref(logits, labels, ignore)
    n_min = valid.sum() // div
    hard = nll[valid & (nll > -np.log(thresh))]
    if hard.size >= n_min:
        return (hard.mean() if hard.size else 0.0), "hard"
    return np.sort(nll)[::-1][:n_min].mean(), "topk"


def _data(seed, shape=(2, 12, 16), scale=1.0, easy=0.0, ignore_frac=0.2):
    """Random logits; ``easy`` adds a margin to the true class so most pixels become easy."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, C, shape)
    logits = rng.normal(size=(*shape, C)) * scale
    logits += easy * np.eye(C)[labels]
    labels = np.where(rng.random(shape) < ignore_frac, 255, labels)
    return logits.astype(np.float32), labels.astype(np.int32)


def test_cross_entropy_matches_numpy_with_ignore():
    logits, labels = _data(0)
    np.testing.assert_allclose(ce(logits, labels), ce_ref(logits, labels), rtol=1e-5)


def test_cross_entropy_all_ignored_is_zero_with_finite_grad():
    logits, labels = _data(1)
    labels = np.full_like(labels, 255)
    assert float(ce(logits, labels)) == 0.0
    assert float(ohem(logits, labels)) == 0.0
    for fn in (cross_entropy, ohem_cross_entropy):
        g = jax.jit(jax.grad(fn))(jnp.asarray(logits), labels)
        assert np.all(np.isfinite(g)) and float(jnp.abs(g).sum()) == 0.0


def test_cross_entropy_bfloat16_logits_computed_in_float32():
    logits, labels = _data(2)
    out = cross_entropy(jnp.asarray(logits, jnp.bfloat16), labels)
    assert out.dtype == jnp.float32
    ref = ce_ref(np.asarray(jnp.asarray(logits, jnp.bfloat16).astype(jnp.float32)), labels)
    np.testing.assert_allclose(out, ref, rtol=1e-5)


def test_shape_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match="labels"):
        cross_entropy(jnp.zeros((1, 4, 4, C)), jnp.zeros((1, 4, 5), jnp.int32))


@pytest.mark.parametrize("k", [1, 2, 7, 50, 99, 100])
def test_kth_largest_exact_with_ties_and_zeros(k):
    rng = np.random.default_rng(k)
    x = rng.exponential(size=100).astype(np.float32)
    x[:20] = 0.0
    x[20:30] = x[30]  # a block of ties
    assert float(kth_largest_nonnegative(jnp.asarray(x), k)) == np.sort(x)[::-1][k - 1]


@pytest.mark.parametrize(
    "kwargs, regime",
    [
        (dict(scale=1.0, easy=0.0), "hard"),  # p(true) ≈ 1/C: nearly every pixel is hard
        (dict(scale=1.0, easy=8.0), "topk"),  # almost all easy: fewer hard than n_min
        (dict(scale=1.0, easy=8.0, ignore_frac=0.6), "topk"),
    ],
)
def test_ohem_matches_numpy_reference(kwargs, regime):
    logits, labels = _data(3, **kwargs)
    ref, got_regime = ohem_ref(logits, labels)
    assert got_regime == regime  # the data really exercises the intended branch
    np.testing.assert_allclose(ohem(logits, labels), ref, rtol=1e-5)


def test_ohem_threshold_and_divisor_are_honoured():
    logits, labels = _data(4, scale=2.0, easy=2.0)
    for thresh, div in [(0.5, 16), (0.9, 4), (0.3, 2)]:
        ref, _ = ohem_ref(logits, labels, thresh, div)
        np.testing.assert_allclose(ohem(logits, labels, thresh, div), ref, rtol=1e-5)


@pytest.mark.parametrize("easy", [0.0, 8.0])
def test_ohem_matches_pytorch_loss_and_gradient(easy):
    torch = pytest.importorskip("torch")
    logits, labels = _data(5, easy=easy)

    def torch_ohem(lg, lb, thresh=0.7):  # BiSeNet's OhemCELoss, verbatim in spirit
        crit = torch.nn.CrossEntropyLoss(ignore_index=255, reduction="none")
        n_min = lb[lb != 255].numel() // 16
        loss = crit(lg, lb).view(-1)
        hard = loss[loss > -torch.log(torch.tensor(thresh))]
        if hard.numel() < n_min:
            hard, _ = loss.topk(n_min)
        return hard.mean()

    t_logits = torch.tensor(logits.transpose(0, 3, 1, 2), requires_grad=True)
    t_loss = torch_ohem(t_logits, torch.tensor(labels, dtype=torch.long))
    t_loss.backward()
    loss, grad = jax.jit(jax.value_and_grad(ohem_cross_entropy))(jnp.asarray(logits), labels)
    np.testing.assert_allclose(loss, t_loss.item(), rtol=1e-5)
    np.testing.assert_allclose(grad, t_logits.grad.numpy().transpose(0, 2, 3, 1), atol=1e-7)


def test_ohem_jits_and_vmaps():
    logits, labels = _data(6, easy=6.0)
    jitted = jax.jit(ohem_cross_entropy)(logits, labels)
    np.testing.assert_allclose(jitted, ohem_ref(logits, labels)[0], rtol=1e-5)
    stacked = jax.vmap(ohem_cross_entropy)(jnp.stack([logits, logits]), jnp.stack([labels] * 2))
    np.testing.assert_allclose(stacked, [jitted, jitted], rtol=1e-6)


def _train_config(loss, aux_weight):
    c = base_config().train
    return ml_collections.ConfigDict({**c.to_dict(), "loss": loss, "aux_weight": aux_weight})


@pytest.mark.parametrize("loss", ["ce", "ohem"])
def test_segmentation_loss_combines_aux_heads(loss):
    logits, labels = _data(7, easy=3.0)
    aux = [_data(8 + i, easy=1.0)[0] for i in range(2)]
    ref = ce_ref if loss == "ce" else lambda lg, lb: ohem_ref(lg, lb)[0]
    total, metrics = segmentation_loss(logits, aux, labels, _train_config(loss, 0.4))
    main = ref(logits, labels)
    aux_sum = sum(ref(a, labels) for a in aux)
    np.testing.assert_allclose(metrics["main_loss"], main, rtol=1e-5)
    np.testing.assert_allclose(metrics["aux_loss"], aux_sum, rtol=1e-5)
    np.testing.assert_allclose(total, main + 0.4 * aux_sum, rtol=1e-5)
    assert float(metrics["loss"]) == float(total)
    valid = labels != 255
    acc = (logits.argmax(-1) == labels)[valid].mean()
    np.testing.assert_allclose(metrics["pixel_accuracy"], acc, rtol=1e-6)
    assert ("ohem_kept" in metrics) == (loss == "ohem")


def test_segmentation_loss_without_aux_and_bad_loss_name():
    logits, labels = _data(9)
    total, metrics = segmentation_loss(logits, (), labels, _train_config("ce", 1.0))
    assert float(metrics["aux_loss"]) == 0.0
    np.testing.assert_allclose(total, ce_ref(logits, labels), rtol=1e-5)
    with pytest.raises(ValueError, match="train.loss"):
        segmentation_loss(logits, (), labels, _train_config("focal", 1.0))


def test_pixel_accuracy_ignores_invalid():
    logits = np.eye(C, dtype=np.float32)[[[0, 1, 2, 3]]]
    labels = np.array([[0, 1, 255, 0]])
    assert float(pixel_accuracy(logits, labels)) == pytest.approx(2 / 3)
