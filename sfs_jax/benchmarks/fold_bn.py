"""BatchNorm folded into the convolutions against the plain eval forward:
``python -m sfs_jax.benchmarks.fold_bn [--model bisenet --height 640 --width 1280]``.

Times three jitted eval forwards of one randomly initialised model (random BatchNorm statistics,
so that no BatchNorm is an identity), in rotating rounds in one process so that a shared
machine's drifts hit each alike: ``plain`` (``model.apply``), ``folded`` (:func:`fold.apply`:
pairs found and folded inside the traced function, the variables passed as arguments, what the
evaluation engines run) and ``prefolded`` (variables folded once beforehand,
:func:`fold.apply_folded`). Prints a table, then one JSON object: medians in ms, the ratios to
``plain`` and the largest logit difference.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sfs_jax import models
from sfs_jax.models import fold
from sfs_jax.timing import time_interleaved


def randomise_batch_norm(variables: Any, seed: int = 0) -> dict[str, Any]:
    """``variables`` with random BatchNorm statistics, scales and shifts (``var`` in [0.5, 2]),
    so that a folded BatchNorm is not the identity it is at initialisation."""
    key = jax.random.key(seed)

    def draw(path: tuple, x: jax.Array) -> jax.Array:
        name = getattr(path[-1], "key", "")
        k = jax.random.fold_in(key, hash(jax.tree_util.keystr(path)) % (1 << 30))
        if name == "var":
            return jax.random.uniform(k, x.shape, x.dtype, 0.5, 2.0)
        if name == "scale":
            return x + 0.3 * jax.random.normal(k, x.shape, x.dtype)
        if name in ("mean", "bias"):
            return x + 0.3 * jax.random.normal(k, x.shape, x.dtype)
        return x

    stats = jax.tree_util.tree_map_with_path(draw, variables["batch_stats"])
    params = jax.tree_util.tree_map_with_path(
        lambda p, x: draw(p, x) if getattr(p[-1], "key", "") == "scale" else x,
        variables["params"])
    return {**variables, "params": params, "batch_stats": stats}


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.benchmarks.fold_bn",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="bisenet", choices=models.model_names())
    p.add_argument("--height", type=int, default=640)
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--num-classes", type=int, default=11)
    p.add_argument("--dcrm", action="store_true", help="with DCRM (its default settings)")
    p.add_argument("--runs", type=int, default=10, help="timed rounds")
    p.add_argument("--warmup", type=int, default=2, help="untimed rounds")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    model = models.create(args.model, args.num_classes,
                          dcrm={"enabled": True} if args.dcrm else None)
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.integers(0, 256, (args.batch, args.height, args.width, 3)),
                         jnp.uint8)
    variables = jax.jit(lambda x: model.init(jax.random.key(0), x, train=False))(images)
    variables = randomise_batch_norm(dict(variables))
    pairs = fold.find_pairs(model, variables, images, train=False)
    prefolded = jax.jit(fold.fold_variables, static_argnums=1)(variables, pairs)

    plain = jax.jit(lambda v, x: model.apply(v, x, train=False))
    folded = jax.jit(fold.eval_apply(model, True))
    pre = jax.jit(lambda v, x: fold.apply_folded(model, v, pairs, x, train=False))
    candidates = {"plain": (plain, (variables, images)), "folded": (folded, (variables, images)),
                  "prefolded": (pre, (prefolded, images))}
    reference = plain(variables, images)
    diff = {name: float(jnp.max(jnp.abs(fn(*a) - reference)))
            for name, (fn, a) in candidates.items() if name != "plain"}
    times = time_interleaved(candidates, runs=args.runs, warmup=args.warmup)
    ms = {name: 1e3 * statistics.median(t) for name, t in times.items()}
    print(f"{args.model}{' + DCRM' if args.dcrm else ''}, batch {args.batch}, "
          f"{args.height}x{args.width}, {len(pairs)} BatchNorms folded, "
          f"{args.runs} rounds, {jax.devices()[0].platform}")
    for name, value in ms.items():
        print(f"  {name:<10} {value:9.1f} ms  x{value / ms['plain']:.3f}")
    result = {"model": args.model, "dcrm": bool(args.dcrm), "batch": args.batch,
              "height": args.height, "width": args.width, "pairs": len(pairs),
              "runs": args.runs, "device": jax.devices()[0].device_kind,
              "median_ms": {k: round(v, 2) for k, v in ms.items()},
              "ratio_to_plain": {k: round(v / ms["plain"], 4) for k, v in ms.items()},
              "max_abs_logit_diff": diff,
              "max_abs_logit": float(jnp.max(jnp.abs(reference)))}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
