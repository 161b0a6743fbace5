"""Several seeds in one program: the pure step ``jax.vmap``-ed over a stacked training state.

A five-seed study is five small models; one compiled program that trains all of them keeps a big
accelerator busy where one small model cannot, and compiles once instead of five times. Every seed
keeps its own initialisation, data order and dropout stream, so seed ``k`` of a vmapped run computes
what a separate run with ``seed=k`` computes (up to float reassociation in batched kernels).

Two ways to run the seed axis (``train.seed_batching``): ``'vmap'`` batches the seeds into every
kernel (a convolution whose weights differ per seed becomes a grouped convolution), which is how an
accelerator fills up; ``'map'`` runs the seeds one after the other inside the same compiled program
(``jax.lax.map``), which keeps plain convolutions: on a CPU, whose grouped convolutions are slow,
that matches sequential runs' throughput while still compiling once. ``python -m sfs_jax.benchmark
--what seeds`` compares both with sequential runs.

``SeedEngine`` has the interface of ``parallel.Engine`` with a leading seed axis on the state, the
batch, the step's keys, the metrics, the confusion matrices and the predictions.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sfs_jax import step as step_lib
from sfs_jax.metrics import confusion_matrix
from sfs_jax.models import fold

PyTree = Any
SEED_BATCHING = ("vmap", "map")


def stack_trees(trees: Sequence[PyTree]) -> PyTree:
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def unstack_tree(tree: PyTree, index: int) -> PyTree:
    return jax.tree_util.tree_map(lambda x: x[index], tree)


@dataclasses.dataclass
class SeedEngine:
    """Compiled vmapped steps for ``num_seeds`` seeds on one device (``parallel.mode='jit'``)."""

    num_seeds: int
    train_step: Callable[..., Any]
    eval_step: Callable[..., Any]
    mode: str = "vmap"

    def put_state(self, state: PyTree) -> PyTree:
        return jax.device_put(state)

    def get_state(self, state: PyTree) -> PyTree:
        return jax.tree_util.tree_map(jnp.copy, state)

    def put_batches(self, batches: Sequence[dict]) -> dict:
        """One host batch per seed → ``{'image': [S, B, ...], 'label': [S, B, ...]}``."""
        if len(batches) != self.num_seeds:
            raise ValueError(f"expected {self.num_seeds} batches (one a seed), got {len(batches)}")
        return {k: jax.device_put(np.stack([np.asarray(b[k]) for b in batches]))
                for k in ("image", "label")}

    def put_batch(self, batch: dict) -> dict:
        """An evaluation batch shared by every seed."""
        return {k: jax.device_put(np.asarray(batch[k])) for k in ("image", "label")}


def init_states(rngs: jax.Array, model: Any, tx: Any, image_shape: Sequence[int]) -> PyTree:
    """``create_train_state`` for each key of ``rngs`` (stacked on a leading seed axis)."""
    return stack_trees([step_lib.create_train_state(k, model, tx, image_shape) for k in rngs])


def over_seeds(fn: Callable[..., Any], batching: str, in_axes: tuple = (0, 0, 0)
               ) -> Callable[..., Any]:
    """``fn`` applied per seed along the leading axis of the arguments whose ``in_axes`` is 0."""
    if batching not in SEED_BATCHING:
        raise ValueError(f"config key 'train.seed_batching' must be one of {SEED_BATCHING}, "
                         f"got '{batching}'")
    if batching == "vmap":
        return jax.vmap(fn, in_axes=in_axes)

    def mapped(*args):
        per_seed = tuple(a for a, ax in zip(args, in_axes, strict=True) if ax == 0)

        def one(xs):
            it = iter(xs)
            return fn(*(next(it) if ax == 0 else a for a, ax in zip(args, in_axes, strict=True)))

        return jax.lax.map(one, per_seed)

    return mapped


def create_seed_engine(num_seeds: int, *, model: Any, tx: Any, train_config: Any,
                       num_classes: int, grad_accum: int = 1,
                       batching: str = "vmap", fold_batch_norm: bool = False) -> SeedEngine:
    """Vmapped (or mapped) train and eval steps of ``num_seeds`` seeds; ``fold_batch_norm``
    folds BatchNorms into their convolutions in the eval step only."""
    if getattr(model, "axis_name", None) is not None:
        raise ValueError("train.num_seeds > 1 needs parallel.mode='jit' (no BatchNorm axis_name)")
    step = functools.partial(step_lib.train_step, model=model, tx=tx, train_config=train_config,
                             grad_accum=grad_accum)

    forward = fold.eval_apply(model, fold_batch_norm)

    def evaluate(state, batch):
        logits = forward(state.variables, batch["image"])
        pred = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        return confusion_matrix(pred, batch["label"], num_classes), pred

    return SeedEngine(
        num_seeds=num_seeds,
        train_step=jax.jit(over_seeds(step, batching), donate_argnums=(0,)),
        eval_step=jax.jit(over_seeds(evaluate, batching, in_axes=(0, None))),
        mode=batching,
    )
