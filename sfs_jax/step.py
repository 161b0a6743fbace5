"""The pure training and evaluation steps.

``TrainState`` holds only arrays (``step, params, batch_stats, opt_state``); the model and the
optax transformation are passed to the steps as keyword arguments and are meant to be bound with
``functools.partial`` before ``jax.jit`` (they are Python objects, not data). Keeping them out of
the state keeps it a plain pytree: ``jax.vmap`` maps it over seeds, orbax saves it as is, and a
state restored from disk needs nothing but a matching abstract tree.

Parallelism is the caller's business (``sfs_jax.parallel``): under ``pmap``/``shard_map`` pass the
mapped ``axis_name`` and the step averages gradients and metrics over it; BatchNorm statistics are
synchronised by the model's own ``axis_name`` (``models.create(..., axis_name=...)``). OHEM then
selects hard pixels within each device's local batch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from sfs_jax.losses import segmentation_loss
from sfs_jax.metrics import confusion_matrix
from sfs_jax.optim import lr_schedule

PyTree = Any
Batch = Mapping[str, jax.Array]


class TrainState(struct.PyTreeNode):
    """Everything that changes during training, and nothing else (all leaves are arrays)."""

    step: jax.Array  # int32 scalar: number of updates applied so far
    params: PyTree
    batch_stats: PyTree
    opt_state: optax.OptState

    @property
    def variables(self) -> dict[str, PyTree]:
        """The Flax variables ``{'params', 'batch_stats'}`` for ``model.apply``."""
        return {"params": self.params, "batch_stats": self.batch_stats}


def create_train_state(rng: jax.Array, model: nn.Module, tx: optax.GradientTransformation,
                       image_shape: Sequence[int]) -> TrainState:
    """Initialise the model on zero uint8 images of ``image_shape`` ([B,] H, W, 3), and ``tx``.

    The model is initialised in training mode so that every branch (auxiliary heads included)
    creates its parameters; if the model synchronises BatchNorm over an ``axis_name``, that axis is
    bound (size 1) for the initialisation. A small ``image_shape`` is enough for fully
    convolutional nets and compiles faster.
    """
    shape = tuple(int(s) for s in image_shape)
    if len(shape) == 3:
        shape = (1, *shape)
    if len(shape) != 4:
        raise ValueError(f"image_shape must be (H, W, 3) or (B, H, W, 3), got {tuple(image_shape)}")
    images = jnp.zeros(shape, jnp.uint8)
    params_rng, dropout_rng = jax.random.split(rng)

    def init(params_rng, dropout_rng):
        return model.init({"params": params_rng, "dropout": dropout_rng}, images, train=True)

    axis_name = getattr(model, "axis_name", None)
    if axis_name is not None:
        mapped = jax.vmap(init, in_axes=None, axis_size=1, axis_name=axis_name)
        init_fn = lambda p, d: jax.tree_util.tree_map(lambda a: a[0], mapped(p, d))
    else:
        init_fn = init

    def state_fn(params_rng, dropout_rng):
        variables = init_fn(params_rng, dropout_rng)
        params = variables["params"]
        return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                          batch_stats=variables.get("batch_stats", {}), opt_state=tx.init(params))

    # One program for the variables and the optimiser state: run eagerly, ``tx.init`` compiles a
    # small program per parameter shape (dozens per network, each a fresh compile per process).
    return jax.jit(state_fn)(params_rng, dropout_rng)


def _loss_and_grads(params: PyTree, batch_stats: PyTree, images: jax.Array, labels: jax.Array,
                    rng: jax.Array, *, model: nn.Module, train_config: Mapping[str, Any]
                    ) -> tuple[PyTree, PyTree, dict[str, jax.Array]]:
    """Gradients of ``segmentation_loss`` for one (micro-)batch, the updated BatchNorm statistics
    and the loss metrics. The loss is computed in float32 whatever the model's compute dtype."""

    def loss_fn(p):
        (logits, aux), new_vars = model.apply(
            {"params": p, "batch_stats": batch_stats}, images, train=True,
            mutable=["batch_stats"], rngs={"dropout": rng})
        logits = logits.astype(jnp.float32)
        aux = tuple(a.astype(jnp.float32) for a in aux)
        loss, metrics = segmentation_loss(logits, aux, labels, train_config)
        return loss, (metrics, new_vars.get("batch_stats", {}))

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    (_, (metrics, new_stats)), grads = grad_fn(params)
    return grads, new_stats, metrics


def accumulate_gradients(params: PyTree, batch_stats: PyTree, batch: Batch, rng: jax.Array, *,
                         model: nn.Module, train_config: Mapping[str, Any], num_micro: int = 1
                         ) -> tuple[PyTree, PyTree, dict[str, jax.Array]]:
    """Mean gradient over ``num_micro`` equal slices of the batch, run one after another
    (``lax.scan``) so that only one micro-batch's activations are alive at a time.

    Returns ``(grads, batch_stats, metrics)`` with metrics averaged over micro-batches. What
    differs from one big batch: BatchNorm normalises each micro-batch with its own statistics and
    updates the running statistics once per micro-batch (``num_micro`` momentum steps per update);
    OHEM selects hard pixels within each micro-batch; each micro-batch's mean loss weighs equally,
    whatever its number of valid pixels.
    """
    images, labels = batch["image"], batch["label"]
    if num_micro == 1:
        return _loss_and_grads(params, batch_stats, images, labels, rng, model=model,
                               train_config=train_config)
    b = images.shape[0]
    if num_micro < 1 or b % num_micro:
        raise ValueError(f"parallel.grad_accum={num_micro} must be >= 1 and divide the batch {b}")
    split = lambda x: x.reshape(num_micro, b // num_micro, *x.shape[1:])

    def body(carry, xs):
        grad_sum, stats = carry
        i, imgs, lbls = xs
        grads, stats, metrics = _loss_and_grads(params, stats, imgs, lbls,
                                                jax.random.fold_in(rng, i), model=model,
                                                train_config=train_config)
        grad_sum = jax.tree_util.tree_map(jnp.add, grad_sum, grads)
        return (grad_sum, stats), metrics

    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    xs = (jnp.arange(num_micro), split(images), split(labels))
    (grad_sum, stats), metrics = jax.lax.scan(body, (zeros, batch_stats), xs)
    grads = jax.tree_util.tree_map(lambda g: g / num_micro, grad_sum)
    return grads, stats, jax.tree_util.tree_map(lambda m: m.mean(0), metrics)


def train_step(state: TrainState, batch: Batch, rng: jax.Array, *, model: nn.Module,
               tx: optax.GradientTransformation, train_config: Mapping[str, Any],
               axis_name: str | None = None, grad_accum: int = 1
               ) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimiser update on ``batch = {'image': uint8 [B,H,W,3], 'label': int [B,H,W]}``.

    ``rng`` feeds the model's 'dropout' stream (models without dropout ignore it). Metrics
    (scalars): the loss metrics of ``segmentation_loss`` plus 'lr' (the schedule at ``state.step``,
    before any ``head_lr_mult``) and 'grad_norm' (global L2 norm of the averaged gradient, before
    weight decay).
    With ``axis_name`` gradients and metrics are ``pmean``-ed over it; under ``shard_map`` the
    parameters must enter as device-varying (or ``check_vma=False``), otherwise their gradients come
    back already summed over the axis.
    """
    grads, batch_stats, metrics = accumulate_gradients(
        state.params, state.batch_stats, batch, rng, model=model, train_config=train_config,
        num_micro=grad_accum)
    if axis_name is not None:
        grads = jax.lax.pmean(grads, axis_name)
        metrics = jax.lax.pmean(metrics, axis_name)
    with jax.named_scope("optimizer"):  # profiles group by scope
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
    metrics = dict(metrics)
    metrics["lr"] = lr_schedule(train_config)(state.step)
    metrics["grad_norm"] = optax.tree.norm(grads)
    new_state = state.replace(step=state.step + 1, params=params, batch_stats=batch_stats,
                              opt_state=opt_state)
    return new_state, metrics


def eval_step(state: TrainState, batch: Batch, *, model: nn.Module, num_classes: int,
              axis_name: str | None = None) -> jax.Array:
    """``[C, C]`` int32 confusion matrix (rows: truth) of the argmax prediction on ``batch``.

    Pixels labelled 255 are not counted. With ``axis_name`` the matrices are summed over it.
    """
    logits = model.apply(state.variables, batch["image"], train=False)
    pred = jnp.argmax(logits, axis=-1)
    cm = confusion_matrix(pred, batch["label"], num_classes)
    if axis_name is not None:
        cm = jax.lax.psum(cm, axis_name)
    return cm


def is_finite(metrics: PyTree) -> jax.Array:
    """True when every (floating) leaf of ``metrics`` is finite: the trainer's NaN guard.

    Works inside ``jit`` (returns a bool array) and on the host (``bool(is_finite(m))``).
    """
    leaves = [jnp.asarray(x) for x in jax.tree_util.tree_leaves(metrics)]
    checks = [jnp.all(jnp.isfinite(x)) for x in leaves if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(checks)) if checks else jnp.asarray(True)
