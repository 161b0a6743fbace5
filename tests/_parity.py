"""Helpers shared by the PyTorch parity tests: random variables with non-trivial BatchNorm
statistics, NHWC ↔ NCHW, and one JAX forward in eval and in train mode.

No torch here: the test modules that need it call ``pytest.importorskip("torch")`` first.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def random_variables(net: nn.Module, x, seed: int = 0, dtype=np.float32) -> dict:
    """Variables of ``net``'s shapes with every leaf random: He-normal kernels, normal biases,
    BN scale in [0.5, 1.5], running mean N(0, 0.2²) and running variance in [0.5, 2].

    Values are drawn in float32 and then cast to ``dtype``, so float32 and float64 copies of one
    seed hold the same numbers (and a torch module loaded from either holds them exactly)."""
    rng = np.random.default_rng(seed)

    def fill(path, s):
        name = path[-1].key
        if name == "kernel":
            v = rng.normal(size=s.shape) * math.sqrt(2.0 / math.prod(s.shape[:-1]))
        elif name == "scale":
            v = rng.uniform(0.5, 1.5, s.shape)
        elif name == "var":
            v = rng.uniform(0.5, 2.0, s.shape)
        else:  # biases and running means
            v = rng.normal(0.0, 0.2, s.shape)
        return jnp.asarray(v.astype(np.float32).astype(dtype))

    shapes = jax.eval_shape(net.init, jax.random.key(0), jnp.zeros(x.shape, jnp.float32))
    return jax.tree_util.tree_map_with_path(fill, shapes)


def nchw(x) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x).transpose(0, 3, 1, 2))


def nhwc(t) -> np.ndarray:
    return t.detach().numpy().transpose(0, 2, 3, 1)


def jax_forwards(net: nn.Module, variables: dict, x) -> tuple:
    """``(eval output, train output, updated batch_stats)`` of ``net`` on ``x``."""
    evaluated = jax.jit(lambda v, x: net.apply(v, x, False))(variables, x)
    trained, updates = jax.jit(
        lambda v, x: net.apply(v, x, True, mutable=["batch_stats"]))(variables, x)
    return evaluated, trained, updates["batch_stats"]


def max_abs(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))
