"""The paper's optimiser: SGD + momentum, coupled weight decay on kernels, warm-up + poly schedule.

The update reproduces PyTorch's ``torch.optim.SGD(weight_decay=wd, momentum=m)`` exactly:
``buf = m·buf + (g + wd·p)``, ``p -= lr·buf`` (decay added to the gradient *before* momentum, i.e.
coupled, not AdamW-style decoupled). Parameter groups with a learning-rate multiplier only scale
the final step, which is what PyTorch's per-group ``lr`` does too (the momentum buffer holds
gradients, not steps).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax

PyTree = Any


def lr_schedule(train_config: Mapping[str, Any], warmup_init: float = 0.0) -> optax.Schedule:
    """Linear warm-up then polynomial decay, as a function of the update count ``t`` (0-based).

    - ``t < warmup``:  ``lr · (warmup_init + (1 − warmup_init) · t / warmup)`` — starts at
      ``warmup_init · lr`` (0 by default: the first update then only fills the momentum buffer).
    - ``t >= warmup``: ``lr · (1 − (t − warmup) / (steps − warmup)) ** power``, reaching exactly 0
      at ``t = steps`` (one past the last update, ``t = steps − 1``) and staying 0 afterwards.
    """
    lr = float(train_config["lr"])
    steps = int(train_config["steps"])
    warmup = int(train_config["warmup"])
    power = float(train_config["power"])
    if steps < 1:
        raise ValueError(f"train.steps must be >= 1, got {steps}")
    if not 0 <= warmup < steps:
        raise ValueError(f"train.warmup must be in [0, train.steps={steps}), got {warmup}")

    def schedule(count: jax.Array) -> jax.Array:
        t = jnp.asarray(count, jnp.float32)
        ramp = lr * (warmup_init + (1.0 - warmup_init) * t / max(warmup, 1))
        # (steps - t) / (steps - warmup) == 1 - (t - warmup) / (steps - warmup), written so that
        # float32 does not cancel catastrophically near the end of training.
        remaining = jnp.clip((steps - t) / (steps - warmup), 0.0, 1.0)
        decay = lr * remaining**power
        return jnp.where(t < warmup, ramp, decay)

    return schedule


def _path_names(path: tuple) -> list[str]:
    return [str(getattr(k, "key", getattr(k, "name", k))) for k in path]


def weight_decay_mask(params: PyTree) -> PyTree:
    """True for convolution / dense kernels (Flax leaves named 'kernel'), False for everything else.

    BatchNorm scales and biases, all biases, and any other parameter (e.g. DCRM's static filter
    matrix, if not a Flax kernel) are not decayed, as in the paper's recipe.
    """
    return jax.tree_util.tree_map_with_path(lambda p, _: _path_names(p)[-1] == "kernel", params)


def backbone_mask(params: PyTree) -> PyTree:
    """True for parameters whose path contains a component with 'backbone' in its name."""
    return jax.tree_util.tree_map_with_path(
        lambda p, _: any("backbone" in n.lower() for n in _path_names(p)), params
    )


def check_head_lr(train_config: Mapping[str, Any], params: PyTree) -> None:
    """A ``train.head_lr_mult`` other than 1 needs backbone parameters to tell apart."""
    head_mult = float(train_config["head_lr_mult"])
    if head_mult != 1.0 and not any(jax.tree_util.tree_leaves(backbone_mask(params))):
        raise ValueError(
            f"train.head_lr_mult={head_mult} needs backbone parameters, but no parameter path "
            "contains 'backbone'"
        )


def make_optimizer(train_config: Mapping[str, Any],
                   params: PyTree | None = None) -> optax.GradientTransformation:
    """SGD + momentum (``train.momentum``) with coupled weight decay (``train.weight_decay``) on
    kernels only, under ``lr_schedule``; ``train.head_lr_mult`` scales the step of every parameter
    outside the backbone (those whose path has no 'backbone' component).

    ``params`` is only used to check the config against the tree (a multiplier with no backbone to
    tell apart is an error); masks are computed from the tree handed to ``init``/``update``, so the
    same optimiser works on a seed-vmapped parameter tree. NaN handling is the trainer's job.
    """
    momentum = float(train_config["momentum"])
    wd = float(train_config["weight_decay"])
    head_mult = float(train_config["head_lr_mult"])
    parts = []
    if wd:
        parts.append(optax.add_decayed_weights(wd, mask=weight_decay_mask))
    parts.append(optax.sgd(lr_schedule(train_config), momentum=momentum or None))
    if params is not None:
        check_head_lr(train_config, params)
    if head_mult != 1.0:
        head_mask = lambda p: jax.tree_util.tree_map(lambda b: not b, backbone_mask(p))
        parts.append(optax.masked(optax.scale(head_mult), head_mask))
    tx = optax.chain(*parts)
    trainable = str(train_config.get("trainable", "all"))
    if trainable not in TRAINABLE:
        raise ValueError(f"train.trainable must be one of {TRAINABLE}, got '{trainable}'")
    if trainable == "dcrm":  # the probe: every other parameter gets no update, not even decay
        tx = optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, dcrm_labels)
    return tx


TRAINABLE = ("all", "dcrm")


def dcrm_labels(params: PyTree) -> PyTree:
    """'train' for DCRM's parameters (a path component named 'dcrm'), 'frozen' for the rest."""
    return jax.tree_util.tree_map_with_path(
        lambda p, _: "train" if "dcrm" in _path_names(p) else "frozen", params)
