"""Training-side benchmarks: the input pipeline against the step (``--what loader``), several
seeds in one program against sequential runs (``--what seeds``), the training step with
DCRM against without (``--what dcrm-train``) and in bfloat16 against float32 (``--what
dtype-train``); all are reached through
``python -m sfs_jax.benchmark``."""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from typing import Any

import jax
import ml_collections

from sfs_jax import config as config_lib


def benchmark_loader(config: ml_collections.ConfigDict, args: argparse.Namespace
                     ) -> dict[str, Any]:
    """Loader batches/s vs training steps/s at the config's batch size and crop."""
    from sfs_jax import data as data_lib
    from sfs_jax import run as run_lib

    n = args.warmup + args.runs
    loader = data_lib.make_train_loader(config.data, config.seed, num_steps=n)
    iterator = iter(loader)
    batches = [next(iterator) for _ in range(args.warmup)]
    start = time.perf_counter()
    for _ in range(args.runs):
        batches.append(next(iterator))
    loader_s = (time.perf_counter() - start) / args.runs

    run = run_lib.build_run(config)
    state, rng = run.state, jax.random.key(0)
    placed = [run.engine.put_batch(b) for b in batches]
    step_times = []
    for i, batch in enumerate(placed):
        t = time.perf_counter()
        state, metrics = run.engine.train_step(state, batch, jax.random.fold_in(rng, i))
        jax.block_until_ready(metrics)
        if i >= args.warmup:
            step_times.append(time.perf_counter() - t)
    step_s = statistics.median(step_times)
    bs = int(config.data.batch_size)
    return {"what": "loader", "model": config.model.name, "batch": bs,
            "height": int(config.data.crop[0]), "width": int(config.data.crop[1]),
            "loader_batches_per_s": 1.0 / loader_s, "loader_images_per_s": bs / loader_s,
            "step_per_s": 1.0 / step_s, "step_images_per_s": bs / step_s,
            "loader_to_step_ratio": step_s / loader_s, "num_workers": int(config.data.num_workers),
            "latency_ms": 1e3 * step_s, "fps": bs / step_s, "runs": args.runs}


def benchmark_seeds(config: ml_collections.ConfigDict, args: argparse.Namespace
                    ) -> dict[str, Any]:
    """One vmapped step of S seeds vs S single-seed steps, on the config's batch and crop."""
    from sfs_jax import data as data_lib
    from sfs_jax import run as run_lib
    from sfs_jax import seeds as seeds_lib

    num_seeds = args.seeds
    iterator = iter(data_lib.make_train_loader(config.data, config.seed, num_steps=num_seeds))
    batches = [next(iterator) for _ in range(num_seeds)]
    single = run_lib.build_run(config)
    one_batches = [single.engine.put_batch(b) for b in batches]
    states = {"single": single.state}
    key = jax.random.key(args.seed)
    keys = jax.random.split(key, num_seeds)
    together = {}
    for batching in seeds_lib.SEED_BATCHING:
        cfg = config_lib.apply_overrides(config, {"train.seed_batching": batching})
        run = run_lib.build_run(cfg, seeds=[config.seed + k for k in range(num_seeds)])
        together[batching] = (run.engine, run.engine.put_batches(batches))
        states[batching] = run.state

    def run_single() -> float:  # S steps: the work S sequential runs do per step
        start = time.perf_counter()
        for k in range(num_seeds):
            states["single"], m = single.engine.train_step(states["single"], one_batches[k],
                                                           keys[k])
        jax.block_until_ready(m)
        return time.perf_counter() - start

    def run_together(batching: str) -> float:
        engine, stacked = together[batching]
        start = time.perf_counter()
        states[batching], m = engine.train_step(states[batching], stacked, keys)
        jax.block_until_ready(m)
        return time.perf_counter() - start

    candidates = {"single": run_single, **{b: functools.partial(run_together, b)
                                           for b in seeds_lib.SEED_BATCHING}}
    times: dict[str, list[float]] = {name: [] for name in candidates}
    names = list(candidates)
    for r in range(args.warmup + args.runs):
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:
            t = candidates[name]()
            if r >= args.warmup:
                times[name].append(t)
    seconds = {name: statistics.median(ts) for name, ts in times.items()}
    bs = int(config.data.batch_size)
    images = num_seeds * bs
    result: dict[str, Any] = {
        "what": "seeds", "model": config.model.name, "seeds": num_seeds, "batch": bs,
        "height": int(config.data.crop[0]), "width": int(config.data.crop[1]),
        "sequential_ms_per_step": 1e3 * seconds["single"],
        "sequential_images_per_s": images / seconds["single"]}
    for b in seeds_lib.SEED_BATCHING:
        result[f"{b}_ms_per_step"] = 1e3 * seconds[b]
        result[f"{b}_images_per_s"] = images / seconds[b]
        result[f"{b}_speedup"] = seconds["single"] / seconds[b]
    best = min(seeds_lib.SEED_BATCHING, key=seconds.__getitem__)
    result.update(best_batching=best, latency_ms=1e3 * seconds[best], fps=images / seconds[best],
                  runs=args.runs, device={"platform": jax.devices()[0].platform,
                                          "count": jax.device_count()})
    return result


def time_train_variants(config: ml_collections.ConfigDict,
                        variants: dict[str, dict[str, Any]], args: argparse.Namespace
                        ) -> dict[str, float]:
    """Median seconds of one training step of each variant (``{name: config overrides}``) on the
    same batch, in rotating rounds, so that the machine's load drifts evenly over them all."""
    from sfs_jax import data as data_lib
    from sfs_jax import run as run_lib
    from sfs_jax.timing import time_interleaved

    batch = next(iter(data_lib.make_train_loader(config.data, config.seed, num_steps=1)))
    candidates, states = {}, {}
    for name, overrides in variants.items():
        run = run_lib.build_run(config_lib.apply_overrides(config, overrides))
        placed, key = run.engine.put_batch(batch), jax.random.key(args.seed)
        states[name] = run.state

        def step(name=name, engine=run.engine, placed=placed, key=key) -> Any:
            states[name], metrics = engine.train_step(states[name], placed, key)
            return metrics

        candidates[name] = (step, ())
    times = time_interleaved(candidates, runs=args.runs, warmup=args.warmup)
    return {name: statistics.median(ts) for name, ts in times.items()}


def benchmark_dcrm_train(config: ml_collections.ConfigDict, args: argparse.Namespace
                         ) -> dict[str, Any]:
    """One training step of the config's network with DCRM against the same network without it,
    on the same batch, in rotating rounds: what DCRM costs a training run at this size."""
    from sfs_jax import data as data_lib
    from sfs_jax import run as run_lib
    from sfs_jax.models import dcrm_tiled

    seconds = time_train_variants(config, {"dcrm": {"model.dcrm.enabled": True},
                                           "vanilla": {"model.dcrm.enabled": False}}, args)
    bs = int(config.data.batch_size)
    shape = (bs, int(config.data.crop[0]), int(config.data.crop[1]),
             len(data_lib.class_table(config.data)))
    return {"what": "dcrm-train", "model": config.model.name, "batch": bs,
            "height": shape[1], "width": shape[2],
            "dcrm_tiled": dcrm_tiled.use_tiles(shape, None, run_lib.compute_dtype(config.train),
                                               train=True),
            "dcrm_ms_per_step": 1e3 * seconds["dcrm"],
            "vanilla_ms_per_step": 1e3 * seconds["vanilla"],
            "dcrm_to_vanilla": seconds["dcrm"] / seconds["vanilla"],
            "latency_ms": 1e3 * seconds["dcrm"], "fps": bs / seconds["dcrm"], "runs": args.runs}


def benchmark_dtype_train(config: ml_collections.ConfigDict, args: argparse.Namespace
                          ) -> dict[str, Any]:
    """One training step of the config's network (its DCRM setting as it is) with float32 and
    with bfloat16 compute (``train.dtype``; parameters stay float32), same batch, rotating
    rounds: whether this machine's bf16 units make training faster at this size."""
    seconds = time_train_variants(config, {dt: {"train.dtype": dt}
                                           for dt in ("float32", "bfloat16")}, args)
    bs = int(config.data.batch_size)
    return {"what": "dtype-train", "model": config.model.name,
            "dcrm": bool(config.model.dcrm.enabled), "batch": bs,
            "height": int(config.data.crop[0]), "width": int(config.data.crop[1]),
            "float32_ms_per_step": 1e3 * seconds["float32"],
            "bfloat16_ms_per_step": 1e3 * seconds["bfloat16"],
            "bfloat16_to_float32": seconds["bfloat16"] / seconds["float32"],
            "latency_ms": 1e3 * seconds["bfloat16"], "fps": bs / seconds["bfloat16"],
            "runs": args.runs}


# ----------------------------------------------------------------------------- output
