"""The pure train / eval steps on a tiny Linen model that follows the model contract."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from sfs_jax.config import base_config
from sfs_jax.metrics import confusion_matrix
from sfs_jax.models.layers import ConvBNReLU, conv, normalize_images
from sfs_jax.optim import lr_schedule, make_optimizer
from sfs_jax.step import (
    TrainState,
    accumulate_gradients,
    create_train_state,
    eval_step,
    is_finite,
    train_step,
)

C = 3
SHAPE = (4, 8, 8, 3)


class TinySeg(nn.Module):
    """images uint8 → (logits, (aux,)) in training, logits otherwise; conv + BN (+ optional)."""

    num_classes: int = C
    use_bn: bool = True
    axis_name: str | None = None
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, images, train=False):
        x = normalize_images(images, self.dtype)
        if self.use_bn:
            x = ConvBNReLU(8, axis_name=self.axis_name, dtype=self.dtype, name="backbone")(x, train)
        else:
            x = nn.relu(conv(8, 3, use_bias=True, dtype=self.dtype, name="backbone")(x))
        logits = conv(self.num_classes, 1, use_bias=True, dtype=self.dtype, name="head")(x)
        logits = logits.astype(jnp.float32)
        if not train:
            return logits
        aux = conv(self.num_classes, 1, use_bias=True, dtype=self.dtype, name="aux")(x)
        return logits, (aux.astype(jnp.float32),)


def _cfg(**kw):
    base = dict(base_config().train.to_dict(), steps=50, warmup=2, lr=0.1)
    return ml_collections.ConfigDict({**base, **kw})


def _batch(seed=0, shape=SHAPE, ignore=True):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, shape, dtype=np.uint8)
    # A learnable target: the class is a function of the pixel's red channel.
    labels = (images[..., 0].astype(np.int32) * C) // 256
    if ignore:
        labels[:, :1] = 255
    return {"image": jnp.asarray(images), "label": jnp.asarray(labels)}


def _setup(model=None, **cfg):
    model = TinySeg() if model is None else model
    config = _cfg(**cfg)
    tx = make_optimizer(config)
    state = create_train_state(jax.random.PRNGKey(0), model, tx, SHAPE[1:])
    step = jax.jit(functools.partial(train_step, model=model, tx=tx, train_config=config))
    return model, config, tx, state, step


@pytest.fixture(scope="module")
def default():
    """One compiled OHEM train step shared by the tests below (compiling is the slow part)."""
    return _setup(loss="ohem")


def test_create_train_state_covers_aux_heads(default):
    _, _, tx, state, _ = default
    assert isinstance(state, TrainState) and int(state.step) == 0
    assert set(state.params) == {"backbone", "head", "aux"}  # aux exists only in train mode
    assert "BatchNorm_0" in state.batch_stats["backbone"]
    assert jax.tree_util.tree_structure(state.opt_state) == jax.tree_util.tree_structure(
        tx.init(state.params))
    with pytest.raises(ValueError, match="image_shape"):
        create_train_state(jax.random.PRNGKey(0), TinySeg(), tx, (8, 8))


def test_steps_on_a_fixed_batch_lower_the_loss(default):
    _, config, _, state, step = default
    batch = _batch()
    schedule = lr_schedule(config)
    losses = []
    stats0 = state.batch_stats
    for i in range(12):
        state, metrics = step(state, batch, jax.random.PRNGKey(i))
        assert bool(is_finite(metrics))
        assert float(metrics["lr"]) == pytest.approx(float(schedule(i)))
        losses.append(float(metrics["loss"]))
    assert int(state.step) == 12
    assert losses[-1] < 0.8 * losses[0], losses
    assert {"loss", "main_loss", "aux_loss", "pixel_accuracy", "ohem_kept", "lr",
            "grad_norm"} <= set(metrics)
    assert float(metrics["grad_norm"]) > 0
    moved = jax.tree_util.tree_map(lambda a, b: float(jnp.abs(a - b).max()), stats0,
                                   state.batch_stats)
    assert max(jax.tree_util.tree_leaves(moved)) > 0  # BatchNorm running stats were updated
    count = optax.tree_utils.tree_get(state.opt_state, "count")
    assert int(count) == int(state.step)  # the optimiser's schedule count and state.step agree


def test_is_finite_flags_nan_and_inf():
    assert bool(is_finite({"a": 1.0, "b": jnp.ones(3)}))
    assert not bool(is_finite({"a": 1.0, "b": jnp.array([1.0, jnp.nan])}))
    assert not bool(jax.jit(is_finite)({"a": jnp.inf, "n": jnp.int32(3)}))


def test_grad_accumulation_matches_full_batch_without_batchnorm():
    # Without BatchNorm and with CE over equal valid counts, the mean of micro-batch gradients
    # is the full-batch gradient.
    model = TinySeg(use_bn=False)
    config = _cfg(loss="ce")
    state = create_train_state(jax.random.PRNGKey(1), model, make_optimizer(config), SHAPE[1:])
    batch, rng = _batch(1), jax.random.PRNGKey(0)
    run = jax.jit(functools.partial(accumulate_gradients, model=model, train_config=config),
                  static_argnames="num_micro")
    g1, _, m1 = run(state.params, state.batch_stats, batch, rng, num_micro=1)
    g2, _, m2 = run(state.params, state.batch_stats, batch, rng, num_micro=2)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6),
                           g1, g2)
    np.testing.assert_allclose(m1["loss"], m2["loss"], rtol=1e-5)
    with pytest.raises(ValueError, match="grad_accum"):
        run(state.params, state.batch_stats, batch, rng, num_micro=3)


def test_grad_accumulation_updates_batchnorm_per_micro_batch():
    model = TinySeg()
    config = _cfg(loss="ce")
    state = create_train_state(jax.random.PRNGKey(1), model, make_optimizer(config), SHAPE[1:])
    batch, rng = _batch(2), jax.random.PRNGKey(0)
    run = jax.jit(functools.partial(accumulate_gradients, model=model, train_config=config),
                  static_argnames="num_micro")
    grads, stats, _ = run(state.params, state.batch_stats, batch, rng, num_micro=2)
    # Reference: the two halves one after the other, stats threaded through.
    halves = [{k: v[i * 2:(i + 1) * 2] for k, v in batch.items()} for i in range(2)]
    ga, sa, _ = run(state.params, state.batch_stats, halves[0], jax.random.fold_in(rng, 0))
    gb, sb, _ = run(state.params, sa, halves[1], jax.random.fold_in(rng, 1))
    ref = jax.tree_util.tree_map(lambda a, b: (a + b) / 2, ga, gb)
    for got, want in ((grads, ref), (stats, sb)):
        jax.tree_util.tree_map(
            lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), got, want)


def test_axis_name_step_equals_full_batch_step():
    # Two 'devices' via vmap: with BatchNorm synchronised over the axis and CE over equal valid
    # counts per shard, the data-parallel step is the single-device step on the whole batch.
    config = _cfg(loss="ce")
    tx = make_optimizer(config)
    single, synced = TinySeg(), TinySeg(axis_name="d")
    state = create_train_state(jax.random.PRNGKey(2), single, tx, SHAPE[1:])
    state_synced = create_train_state(jax.random.PRNGKey(2), synced, tx, SHAPE[1:])
    jax.tree_util.tree_map(np.testing.assert_array_equal, state.params, state_synced.params)
    batch, rng = _batch(3), jax.random.PRNGKey(0)

    ref_state, ref_metrics = jax.jit(functools.partial(
        train_step, model=single, tx=tx, train_config=config))(state, batch, rng)
    sharded = jax.tree_util.tree_map(lambda x: x.reshape(2, x.shape[0] // 2, *x.shape[1:]), batch)
    par = functools.partial(train_step, model=synced, tx=tx, train_config=config, axis_name="d")
    out_state, metrics = jax.jit(jax.vmap(par, in_axes=(None, 0, None), axis_name="d"))(
        state, sharded, rng)
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    for replica in range(2):
        got = jax.tree_util.tree_map(lambda x, r=replica: x[r], out_state)
        jax.tree_util.tree_map(close, got.params, ref_state.params)
        jax.tree_util.tree_map(close, got.batch_stats, ref_state.batch_stats)
        close(metrics["loss"][replica], ref_metrics["loss"])
        close(metrics["grad_norm"][replica], ref_metrics["grad_norm"])


def test_train_state_vmaps_over_seeds(default):
    model, config, tx, _, _ = default
    init = jax.vmap(lambda r: create_train_state(r, model, tx, SHAPE[1:]))
    states = init(jax.random.split(jax.random.PRNGKey(0), 2))
    assert states.step.shape == (2,)
    par = functools.partial(train_step, model=model, tx=tx, train_config=config)
    states, metrics = jax.jit(jax.vmap(par, in_axes=(0, None, 0)))(
        states, _batch(), jax.random.split(jax.random.PRNGKey(1), 2))
    assert metrics["loss"].shape == (2,) and float(metrics["loss"][0]) != float(metrics["loss"][1])
    np.testing.assert_array_equal(states.step, [1, 1])


def test_bfloat16_compute_keeps_float32_params_and_loss():
    model = TinySeg(dtype=jnp.bfloat16)
    _, _, _, state, step = _setup(model=model)
    state, metrics = step(state, _batch(), jax.random.PRNGKey(0))
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(state.params))
    assert metrics["loss"].dtype == jnp.float32 and bool(is_finite(metrics))


def test_eval_step_confusion_matches_argmax(default):
    model, _, _, state, _ = default
    batch = _batch(4)
    cm = jax.jit(functools.partial(eval_step, model=model, num_classes=C))(state, batch)
    logits = model.apply(state.variables, batch["image"], train=False)
    ref = confusion_matrix(jnp.argmax(logits, -1), batch["label"], C)
    np.testing.assert_array_equal(cm, ref)
    assert int(cm.sum()) == int((batch["label"] != 255).sum())


@pytest.mark.slow
def test_bisenet_smoke_step():
    models = pytest.importorskip("sfs_jax.models")
    if not hasattr(models, "create"):
        pytest.skip("sfs_jax.models.create not available")
    model = models.create("bisenet", num_classes=C, width=32)
    config = _cfg(loss="ohem")
    tx = make_optimizer(config)
    state = create_train_state(jax.random.PRNGKey(0), model, tx, (64, 64, 3))
    assert "backbone" in state.params["net"]  # what optim.backbone_mask keys on
    batch = _batch(5, shape=(2, 64, 64, 3))
    step = jax.jit(functools.partial(train_step, model=model, tx=tx, train_config=config))
    state, metrics = step(state, batch, jax.random.PRNGKey(0))
    assert bool(is_finite(metrics)) and int(state.step) == 1
    assert float(metrics["aux_loss"]) > 0  # BiSeNet's two auxiliary heads contribute
