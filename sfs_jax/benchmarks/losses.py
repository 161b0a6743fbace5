"""How much of a train step OHEM costs: ``python -m sfs_jax.benchmarks.losses [--model bisenet]``.

Times value-and-gradient of the losses on BiSeNet-size logits (default 8×96×128×11) in both OHEM
regimes (most pixels hard; fewer hard pixels than n_min, where the n_min-th largest loss must be
found), against plain cross-entropy and two selection alternatives (a full ``jnp.sort``, and
``lax.top_k`` with the static bound k = N // min_kept_div). With ``--model`` it also times a whole
train step with 'ce' and with 'ohem' so OHEM's share of the step can be read off. Prints one JSON
object (milliseconds, medians of ``--runs``).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sfs_jax.config import base_config
from sfs_jax.losses import _pixel_losses, cross_entropy, ohem_cross_entropy
from sfs_jax.timing import time_fn

CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def _ohem_sorted(logits, labels, thresh=0.7, div=16):
    """Reference alternative: always sort all losses once, take the mean of the top n_min."""
    nll, valid = _pixel_losses(logits, labels, 255)
    n_valid = valid.sum()
    n_min = n_valid // div
    hard = valid & (nll > -math.log(thresh))
    n_hard = hard.sum()
    desc = jnp.sort(jax.lax.stop_gradient(nll.ravel()))[::-1]
    kth = desc[jnp.maximum(n_min, 1) - 1]
    w_top = (nll >= kth).astype(jnp.float32)  # ties are rare for float losses; fine for timing
    w = jax.lax.stop_gradient(jnp.where(n_hard >= n_min, hard.astype(jnp.float32), w_top))
    return (w * nll).sum() / jnp.maximum(w.sum(), 1.0)


def _ohem_top_k(logits, labels, thresh=0.7, div=16):
    """Reference alternative: ``lax.top_k`` with the static upper bound k = N // div."""
    nll, valid = _pixel_losses(logits, labels, 255)
    n_min = valid.sum() // div
    hard = valid & (nll > -math.log(thresh))
    n_hard = hard.sum()
    k_max = max(nll.size // div, 1)
    vals, _ = jax.lax.top_k(nll.ravel(), k_max)
    keep = jnp.arange(k_max) < n_min
    top_mean = jnp.where(keep, vals, 0.0).sum() / jnp.maximum(n_min, 1)
    hard_mean = (hard * nll).sum() / jnp.maximum(n_hard, 1)
    return jnp.where(n_hard >= n_min, hard_mean, top_mean)


def _data(shape, classes, easy, seed=0):
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, classes, shape)
    logits = rng.normal(size=(*shape, classes)) + easy * np.eye(classes)[labels]
    labels[:, :4] = 255
    return jnp.asarray(logits, jnp.float32), jnp.asarray(labels, jnp.int32)


def bench_losses(shape, classes, runs, clock):
    out = {}
    fns = {"ce": cross_entropy, "ohem": ohem_cross_entropy, "ohem_sort": _ohem_sorted,
           "ohem_top_k": _ohem_top_k}
    for regime, easy in (("hard", 0.0), ("topk", 8.0)):
        logits, labels = _data(shape, classes, easy)
        for name, fn in fns.items():
            if name == "ce" and regime == "topk":
                continue
            f = jax.jit(jax.value_and_grad(fn))
            t = time_fn(f, logits, labels, runs=runs, clock=clock)
            out[f"{name}_{regime}_ms"] = 1e3 * t["median"]
    return out


def bench_step(model_name, shape, classes, runs, clock):
    from sfs_jax.models import create
    from sfs_jax.optim import make_optimizer
    from sfs_jax.step import create_train_state, train_step

    model = create(model_name, classes)
    rng = np.random.default_rng(0)
    batch = {"image": jnp.asarray(rng.integers(0, 256, (*shape, 3)), jnp.uint8),
             "label": jnp.asarray(rng.integers(0, classes, shape), jnp.int32)}
    out = {}
    for loss in ("ce", "ohem"):
        cfg = ml_collections.ConfigDict({**base_config().train.to_dict(), "loss": loss})
        tx = make_optimizer(cfg)
        state = create_train_state(jax.random.PRNGKey(0), model, tx, (*shape[1:], 3))
        step = jax.jit(functools.partial(train_step, model=model, tx=tx, train_config=cfg))
        key = jax.random.PRNGKey(1)
        t = time_fn(step, state, batch, key, warmup=1, runs=runs, clock=clock)
        out[f"step_{loss}_ms"] = 1e3 * t["median"]
    (_, aux), _ = jax.eval_shape(
        lambda v: model.apply(v, batch["image"], train=True, mutable=["batch_stats"]),
        state.variables)
    out["loss_calls_per_step"] = 1 + len(aux)  # the main head and every auxiliary head
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--height", type=int, default=96)
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--classes", type=int, default=11)
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--model", default="", help="also time a whole train step of this model")
    p.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                   help="'cpu': process CPU time, stable on a shared machine when XLA runs "
                        "single-threaded (XLA_FLAGS='--xla_cpu_multi_thread_eigen=false "
                        "intra_op_parallelism_threads=1')")
    args = p.parse_args(argv)
    shape = (args.batch, args.height, args.width)
    clock = CLOCKS[args.clock]
    result = {"shape": [*shape, args.classes], "backend": jax.default_backend(),
              "clock": args.clock}
    result.update(bench_losses(shape, args.classes, args.runs, clock))
    if args.model:
        result["model"] = args.model
        result.update(bench_step(args.model, shape, args.classes, max(args.runs // 5, 2), clock))
        calls, step_ms = result["loss_calls_per_step"], result["step_ohem_ms"]
        for regime in ("hard", "topk"):
            loss_ms = calls * result[f"ohem_{regime}_ms"]
            extra_ms = calls * (result[f"ohem_{regime}_ms"] - result["ce_hard_ms"])
            result[f"ohem_{regime}_share_of_step"] = loss_ms / step_ms
            result[f"ohem_{regime}_extra_over_ce_share_of_step"] = extra_ms / step_ms
        result["step_ohem_minus_ce_share"] = (step_ms - result["step_ce_ms"]) / step_ms
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
