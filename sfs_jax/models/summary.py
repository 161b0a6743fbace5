"""Model size and cost: parameters, compiled FLOPs and DCRM's footprint (reused by the benchmark).

FLOPs are XLA's own count (``compiled.cost_analysis()['flops']``) of the jitted eval-mode forward,
so they include every resize and normalisation, and count a multiply-add as two FLOPs. Nothing is
executed: variables may be ``jax.ShapeDtypeStruct`` trees from ``jax.eval_shape``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sfs_jax.models import SegmentationModel, create
from sfs_jax.models.dcrm import DCRM, parse_dcrm
from sfs_jax.models.layers import normalize_images


def count_params(variables: Mapping[str, Any]) -> int:
    """Number of trainable parameters (the ``params`` collection; BatchNorm statistics excluded)."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(variables.get("params", {}))))


def _cost(compiled: Any) -> dict[str, float]:
    cost = compiled.cost_analysis()
    if isinstance(cost, Sequence):  # older jax: one dict per computation
        cost = cost[0] if cost else {}
    return dict(cost or {})


def init_shapes(model: Any, shape: Sequence[int], dtype: Any = jnp.uint8) -> Any:
    """The model's variables as shapes only (no compile, no random numbers)."""
    return jax.eval_shape(model.init, jax.random.key(0), jax.ShapeDtypeStruct(tuple(shape), dtype))


def model_flops(model: Any, variables: Mapping[str, Any], shape: Sequence[int],
                dtype: Any = jnp.uint8) -> float:
    """XLA's FLOP count of ``model.apply(variables, x, train=False)`` for an input of ``shape``."""
    x = jax.ShapeDtypeStruct(tuple(shape), dtype)
    compiled = jax.jit(lambda v, x: model.apply(v, x, train=False)).lower(variables, x).compile()
    return float(_cost(compiled).get("flops", float("nan")))


def native_logits_shape(model: SegmentationModel, variables: Mapping[str, Any],
                        shape: Sequence[int]) -> tuple[int, ...]:
    """Shape of the net's logits before the wrapper's upsampling (where 'head' DCRM runs)."""
    x = jax.ShapeDtypeStruct(tuple(shape), jnp.uint8)
    out = jax.eval_shape(
        lambda v, x: model.apply(v, x, method=lambda m, x: m.net(normalize_images(x), False)[0]),
        variables, x)
    return tuple(out.shape)


def dcrm_cost(num_classes: int, shape: Sequence[int], dcrm: Any = None,
              dtype: Any = jnp.float32) -> dict[str, float]:
    """Compiled cost of the DCRM forward alone on scores of ``shape`` (B, H, W, C).

    ``filter_bytes`` is the per-pixel C×C filter tensor the dynamic filter materialises;
    ``temp_bytes`` is XLA's scratch allocation for the whole forward (its peak working set beyond
    the arguments and the output).
    """
    cfg, _ = parse_dcrm({} if dcrm is None else dcrm)
    module = DCRM(num_classes, filter=cfg.filter, asn=cfg.asn, pool=cfg.pool,
                  upsample=cfg.upsample, hidden=cfg.hidden, dtype=dtype)
    z = jax.ShapeDtypeStruct(tuple(shape), jnp.float32)
    variables = jax.eval_shape(module.init, jax.random.key(0), z)
    compiled = jax.jit(module.apply).lower(variables, z).compile()
    mem = compiled.memory_analysis()
    b, h, w, c = shape
    itemsize = jnp.dtype(dtype).itemsize
    return {
        "shape": list(shape),
        "params": count_params(variables),
        "flops": float(_cost(compiled).get("flops", float("nan"))),
        "filter_bytes": float(b * h * w * c * c * itemsize) if cfg.filter == "dynamic" else 0.0,
        "temp_bytes": float(mem.temp_size_in_bytes) if mem is not None else float("nan"),
        "argument_bytes": float(mem.argument_size_in_bytes) if mem is not None else float("nan"),
        "output_bytes": float(mem.output_size_in_bytes) if mem is not None else float("nan"),
    }


def summarize(name: str, num_classes: int, height: int, width: int, dcrm: Any = None,
              dtype: Any = jnp.float32) -> dict[str, Any]:
    """Parameters and FLOPs of ``name`` with and without DCRM (at ``dcrm``'s placement, default
    'output'), and the standalone DCRM cost at the output and at the net's native stride."""
    dcrm = {"enabled": True} if dcrm is None else dict(dcrm)
    shape = (1, height, width, 3)
    vanilla = create(name, num_classes, dcrm=None, dtype=dtype)
    refined = create(name, num_classes, dcrm=dcrm, dtype=dtype)
    v_vars, r_vars = init_shapes(vanilla, shape), init_shapes(refined, shape)
    p0, p1 = count_params(v_vars), count_params(r_vars)
    f0, f1 = model_flops(vanilla, v_vars, shape), model_flops(refined, r_vars, shape)
    native = native_logits_shape(vanilla, v_vars, shape)
    dcrm_only = {k: v for k, v in dcrm.items() if k not in ("enabled", "placement")}
    return {
        "model": name,
        "placement": refined.placement,
        "params": p0,
        "params_dcrm": p1,
        "dcrm_param_share": (p1 - p0) / p1,
        "flops": f0,
        "flops_dcrm": f1,
        "dcrm_flop_share": (f1 - f0) / f1,
        "dcrm_output": dcrm_cost(num_classes, (1, height, width, num_classes), dcrm_only, dtype),
        "dcrm_head": dcrm_cost(num_classes, native, dcrm_only, dtype),
    }


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A plain-text table of :func:`summarize` rows."""
    head = (f"{'model':<10} {'params':>12} {'+DCRM':>12} {'DCRM%':>7} {'GFLOPs':>9} "
            f"{'+DCRM':>9} {'DCRM%':>7} | {'DCRM@out MB':>11} {'DCRM@head MB':>12}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['model']:<10} {r['params']:>12,} {r['params_dcrm']:>12,} "
            f"{100 * r['dcrm_param_share']:>6.3f}% {r['flops'] / 1e9:>9.2f} "
            f"{r['flops_dcrm'] / 1e9:>9.2f} {100 * r['dcrm_flop_share']:>6.2f}% | "
            f"{r['dcrm_output']['temp_bytes'] / 1e6:>11.1f} "
            f"{r['dcrm_head']['temp_bytes'] / 1e6:>12.1f}")
    lines.append("DCRM% = DCRM's share of the refined model; DCRM@out/head MB = XLA temp memory of "
                 "the DCRM forward alone at the output / the net's native stride.")
    return "\n".join(lines)
