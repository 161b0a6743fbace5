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
    """Variables (NumPy) of ``net``'s shapes (``x``: its input or a tuple of inputs), every leaf
    random: He-normal kernels, normal biases,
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
        return v.astype(np.float32).astype(dtype)  # NumPy: keeps float64 outside enable_x64

    inputs = x if isinstance(x, tuple) else (x,)
    with jax.enable_x64(True):  # a float64 module traces without truncation warnings
        shapes = jax.eval_shape(net.init, jax.random.key(0),
                                *(jnp.zeros(a.shape, jnp.float32) for a in inputs))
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


_TORCH_LEAF = {"kernel": "weight", "scale": "weight", "bias": "bias", "mean": "running_mean",
               "var": "running_var"}


def named_key_map(variables: dict, prefix: str = "") -> dict:
    """torch state_dict key → (collection, Flax path, transpose?) for a torch module whose
    submodules carry the Flax module names (``enc1_1.Conv_0.weight`` ↔
    ``params/enc1_1/Conv_0/kernel``): the layout of the reference modules in these tests."""
    out = {}
    for coll in ("params", "batch_stats"):
        for path, _ in jax.tree_util.tree_flatten_with_path(variables.get(coll, {}))[0]:
            names = tuple(str(k.key) for k in path)
            key = prefix + ".".join((*names[:-1], _TORCH_LEAF[names[-1]]))
            out[key] = (coll, names, names[-1] == "kernel")
    return out
