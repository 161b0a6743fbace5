"""Helpers shared by the model tests: cheap variables, odd-size shapes, gradient flow, a stand-in.

Not a conftest: test modules import what they use (``from _model_helpers import …``), so each
test still reads as one place.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

import sfs_jax.models


def filled_variables(net: nn.Module, *args) -> dict:
    """Variables of the net's shapes filled from NumPy (He-normal kernels, unit BN): much cheaper
    than compiling ``init``, and all a gradient-flow check needs."""
    rng = np.random.default_rng(0)

    def fill(path, s):
        name = path[-1].key
        if name == "kernel":
            std = math.sqrt(2.0 / math.prod(s.shape[:-1]))
            return jnp.asarray(rng.normal(size=s.shape).astype(np.float32) * std)
        return jnp.ones(s.shape) if name in ("scale", "var") else jnp.zeros(s.shape)

    shapes = jax.eval_shape(net.init, jax.random.key(0), *args)
    return jax.tree_util.tree_map_with_path(fill, shapes)


def random_variables(shapes: Any, seed: int = 0, spread: float = 0.1,
                     var_range: tuple[float, float] = (0.5, 1.5)) -> Any:
    """Realistic random values for a variables tree of shapes: He-scaled kernels, BatchNorm
    scales 1 ± ``spread``, variances in ``var_range``, biases and means ± ``spread``.

    Filling ``jax.eval_shape(model.init, …)`` this way avoids compiling ``init`` (slow on CPU) and
    makes every parameter non-zero, DCRM's zero-initialised last layer included (and no
    BatchNorm an identity).
    """
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name, shape = path[-1].key, leaf.shape
        if name == "kernel":
            value = rng.standard_normal(shape) * np.sqrt(2.0 / max(1, np.prod(shape[:-1])))
        elif name == "scale":
            value = 1.0 + spread * rng.standard_normal(shape)
        elif name == "var":
            value = rng.uniform(*var_range, shape)
        else:  # bias, mean, static_filter
            value = spread * rng.standard_normal(shape)
        return jnp.asarray(value, jnp.float32)

    return jax.tree_util.tree_map_with_path(fill, shapes)


def created_at_odd_size(name: str, dcrm: Any, rngs: Any = None) -> tuple:
    """``((logits, aux), variables)`` shapes of ``create(name, 11, dcrm=dcrm)`` initialised in
    train mode on a 2×67×93 uint8 batch (a size no network stride divides), by ``eval_shape``."""
    model = sfs_jax.models.create(name, 11, dcrm=dcrm)
    x = jnp.zeros((2, 67, 93, 3), jnp.uint8)
    rngs = jax.random.key(0) if rngs is None else rngs
    return jax.eval_shape(lambda k: model.init_with_output(k, x, True), rngs)


def assert_every_parameter_gets_a_gradient(
        net: nn.Module, x: jax.Array, objective: Callable[[jax.Array, tuple], jax.Array],
        **apply_kw) -> None:
    """Differentiate ``objective(logits, aux)`` of a train-mode forward w.r.t. every parameter
    (variables from :func:`filled_variables`) and require each gradient non-zero and finite:
    a zero one means a parameter is disconnected from the output."""
    variables = filled_variables(net, x)

    def loss(params):
        (logits, aux), _ = net.apply({"params": params, "batch_stats": variables["batch_stats"]},
                                     x, True, mutable=["batch_stats"], **apply_kw)
        return objective(logits, aux)

    grads = jax.jit(jax.grad(loss))(variables["params"])
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    dead = [jax.tree_util.keystr(p) for p, g in flat if not np.any(np.asarray(g) != 0)]
    assert not dead, f"parameters without gradient: {dead}"
    assert all(np.all(np.isfinite(np.asarray(g))) for _, g in flat)


class StandInNet(nn.Module):
    """The fields ``sfs_jax.models.create`` passes every registered factory; subclasses add a
    cheap ``__call__`` to stand in for a real network."""

    num_classes: int
    backbone: str = "resnet18"
    width: int = 8
    axis_name: str | None = None
    dtype: jnp.dtype = jnp.float32
