"""Inference speed: ``python -m sfs_jax.benchmark [--config configs/X.py] [--config.key=value …]``.

Options: ``--model NAME`` (overrides model.name), ``--height 640 --width 1280 --batch 1`` (the
paper's setting), ``--runs N --warmup W``, ``--dtype float32|bfloat16``, ``--compare-vanilla``
(the same network without DCRM, timed in the same rounds), ``--workdir DIR`` (the model of a
training run: its config.json and, when it has one, its best checkpoint), ``--matmul-size S``.

What is measured, and why that way:

* the jitted eval-mode forward pass on random uint8 images, compiled once before timing (the compile
  time is reported apart) and waited for with ``block_until_ready`` (JAX dispatch is asynchronous);
* median / min / max latency over ``--runs`` timed calls after ``--warmup`` untimed ones; FPS is
  ``batch / median``;
* the forward pass's FLOPs from XLA's cost analysis and the achieved GFLOP/s, against the rate of a
  float32 S×S @ S×S matrix product timed the same way in the same run: the machine's practical
  ceiling, so the fraction says how far from compute-bound the model is;
* with ``--compare-vanilla``, every round times DCRM, vanilla and the matmul in a rotating order, so
  slow drifts of a shared machine (other processes, clock changes) hit all of them alike.

``--what loader`` measures the training input pipeline instead: loader batches/s against the
training step's steps/s at the config's batch and crop (a ratio below 1 means the step waits;
``latency_ms`` / ``fps`` are then the training step's).

``--what seeds --seeds S`` measures ``train.num_seeds = S``: one training step of S seeds in one
program, with ``train.seed_batching`` 'vmap' and 'map', against S steps of one seed (what S
sequential runs do), timed in rotating rounds; the ratios are the throughput gains
(``latency_ms`` / ``fps`` are then the faster batching's, images of all seeds counted).

``--what dcrm-train`` times one training step of the config's network with DCRM against the
same network without it (same batch, rotating rounds; ``dcrm_tiled`` says whether the size rule
ran DCRM in bands): what DCRM costs a training run at this size. ``--what dtype-train`` times
the config's training step with float32 and with bfloat16 compute in the same way.

It prints a table, then ONE JSON object as the last line (``model``, ``height``, ``width``,
``batch``, ``latency_ms``, ``fps`` and the rest; ``vanilla`` and ``dcrm_overhead`` with
``--compare-vanilla``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sfs_jax import cli
from sfs_jax import config as config_lib
from sfs_jax.benchmarks import training
from sfs_jax.models.dcrm import parse_dcrm
from sfs_jax.models.layers import DTYPES as DTYPE_NAMES
from sfs_jax.models.summary import count_params
from sfs_jax.timing import latency_stats, time_interleaved

DTYPES = {k: DTYPE_NAMES[k] for k in ("float32", "bfloat16")}
# A config file whose get_config(path) reads a workdir's config.json (``FILE:path``).
WORKDIR_CONFIG_FILE = str(Path(__file__).resolve().parents[1] / "workdir_config.py")


def parse_args(argv: Sequence[str]) -> tuple[argparse.Namespace, ml_collections.ConfigDict]:
    """The options and the config (``--config FILE`` / ``--config.a.b=v``, via :mod:`sfs_jax.cli`;
    ``--workdir`` takes the run's config.json instead of a file)."""
    config_args, rest = cli.split_config_args(argv)
    p = argparse.ArgumentParser(prog="python -m sfs_jax.benchmark",
                                description=__doc__.split("\n")[0])
    p.add_argument("--workdir", help="benchmark the model of this training run")
    p.add_argument("--model", help="network name (overrides model.name)")
    p.add_argument("--height", type=int, default=640)
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--runs", type=int, default=10, help="timed calls (per model)")
    p.add_argument("--warmup", type=int, default=2, help="untimed calls before timing")
    p.add_argument("--dtype", choices=sorted(DTYPES), default="float32",
                   help="compute dtype (parameters stay float32)")
    p.add_argument("--compare-vanilla", action="store_true",
                   help="time the network with DCRM (enabled if the config has it off) and "
                        "without it, in the same rounds")
    p.add_argument("--matmul-size", type=int, default=2048,
                   help="size of the float32 matmul timed as the machine's ceiling (0: skip)")
    p.add_argument("--num-classes", type=int, help="default: the config's class table")
    p.add_argument("--what", default="model",
                   choices=("model", "loader", "seeds", "dcrm-train", "dtype-train"))
    p.add_argument("--seeds", type=int, default=5, help="seeds trained at once (--what seeds)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(rest)
    if args.seeds < 2:
        p.error("--seeds must be >= 2")
    if args.runs < 1 or args.warmup < 0 or args.batch < 1 or args.height < 1 or args.width < 1:
        p.error("--runs, --batch, --height and --width must be >= 1 and --warmup >= 0")
    if args.workdir:
        workdir_file = Path(args.workdir) / "config.json"
        if not workdir_file.is_file():
            raise FileNotFoundError(f"{workdir_file} not found: "
                                    f"is {args.workdir} a training workdir?")
        config_args = ["--config", f"{WORKDIR_CONFIG_FILE}:{workdir_file}",
                       *[a for a in config_args if not a.startswith("--config=")]]
    config, _ = cli.load_config(config_args)
    if args.model:
        config = config_lib.apply_overrides(config, {"model.name": args.model})
    return args, config


# ----------------------------------------------------------------------------- measuring


def flops_of(compiled: Any) -> float | None:
    """FLOPs of a compiled computation by XLA's cost analysis (None where the backend has none)."""
    try:
        cost = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - some backends do not implement it
        return None
    if isinstance(cost, list | tuple):
        cost = cost[0] if cost else {}
    flops = (cost or {}).get("flops")
    return float(flops) if flops is not None and flops >= 0 else None


def build_model(config: ml_collections.ConfigDict, num_classes: int, dtype: Any,
                shape: tuple[int, int, int, int], seed: int = 0) -> tuple[Any, Any]:
    """The model and randomly initialised variables for input ``shape`` (B, H, W, 3).

    Parameters are initialised on a small image when the variable shapes do not depend on the
    input size (checked with ``jax.eval_shape`` at the real size), which saves compiling the
    initialiser at 640×1280.
    """
    from sfs_jax import models

    model = models.create_from_config(config.model, num_classes, dtype=dtype)
    # The 'rbg' generator compiles several times faster than threefry on CPU; the benchmark needs
    # random values, not a particular stream.
    key = jax.random.key(seed, impl="rbg")

    def init(size: tuple[int, int, int, int]) -> Any:
        return model.init(key, jnp.zeros(size, jnp.uint8), train=False)

    small = (1, min(shape[1], 64), min(shape[2], 64), 3)
    full_shapes = jax.eval_shape(lambda: init(shape))
    small_shapes = jax.eval_shape(lambda: init(small))
    same = jax.tree.structure(full_shapes) == jax.tree.structure(small_shapes) and all(
        a.shape == b.shape for a, b in zip(jax.tree.leaves(full_shapes),
                                           jax.tree.leaves(small_shapes), strict=True))
    variables = jax.jit(lambda: init(small if same else shape))()
    return model, variables


def compile_forward(model: Any, variables: Any, images: jax.Array) -> tuple[Any, float]:
    """The eval-mode forward pass, compiled ahead of timing; returns (compiled, seconds)."""
    start = time.perf_counter()
    compiled = jax.jit(lambda v, x: model.apply(v, x, train=False)).lower(variables,
                                                                         images).compile()
    return compiled, time.perf_counter() - start


def _dcrm_info(config: ml_collections.ConfigDict) -> dict[str, Any]:
    dcrm, placement = parse_dcrm(config.model.dcrm)
    if dcrm is None:
        return {"enabled": False}
    return {"enabled": True, **dataclasses.asdict(dcrm), "placement": placement}


def benchmark_model(config: ml_collections.ConfigDict, args: argparse.Namespace,
                    num_classes: int, variables: Any = None) -> dict[str, Any]:
    """Time the config's model (and its vanilla twin with ``--compare-vanilla``): a JSON dict."""
    shape = (args.batch, args.height, args.width, 3)
    dtype = DTYPES[args.dtype]
    images = jnp.asarray(np.random.default_rng(args.seed).integers(0, 256, shape, np.uint8))
    variants = {"main": config}
    if args.compare_vanilla:
        with_dcrm = config_lib.apply_overrides(config, {"model.dcrm.enabled": True})
        variants = {"main": with_dcrm,
                    "vanilla": config_lib.apply_overrides(config, {"model.dcrm.enabled": False})}
    candidates: dict[str, tuple[Callable[..., Any], tuple]] = {}
    info: dict[str, dict[str, Any]] = {}
    for key, cfg in variants.items():
        model, v = build_model(cfg, num_classes, dtype, shape, args.seed)
        if key == "main" and variables is not None:
            if jax.tree.structure(variables) != jax.tree.structure(v):
                raise ValueError("the checkpoint's variables do not fit the benchmarked model "
                                 "(was the run trained with another model.dcrm.enabled?)")
            v = variables
        compiled, compile_s = compile_forward(model, v, images)
        out_shape = jax.eval_shape(lambda v, x, m=model: m.apply(v, x, train=False),
                                   v, images).shape
        candidates[key] = (compiled, (v, images))
        info[key] = {"model": cfg.model.name, "dcrm": _dcrm_info(cfg),
                     "weights": "checkpoint" if key == "main" and variables is not None
                     else "random", "params": count_params(v),
                     "flops": flops_of(compiled), "compile_s": compile_s,
                     "output_shape": list(out_shape)}
    matmul = None
    if args.matmul_size > 0:
        n = args.matmul_size
        rng = np.random.default_rng(1)
        a = jnp.asarray(rng.standard_normal((n, n), np.float32))
        b = jnp.asarray(rng.standard_normal((n, n), np.float32))
        mm = jax.jit(jnp.matmul).lower(a, b).compile()
        candidates["matmul"] = (mm, (a, b))
        matmul = {"size": n, "dtype": "float32", "flops": 2.0 * n**3}
    times = time_interleaved(candidates, args.runs, args.warmup)

    if matmul is not None:
        med = statistics.median(times["matmul"])
        matmul.update(latency_ms=1e3 * med, gflop_per_s=matmul["flops"] / med / 1e9)
    for key in variants:
        stats = latency_stats(times[key], args.batch)
        flops = info[key]["flops"]
        gflops = flops / (stats["latency_ms"] / 1e3) / 1e9 if flops else None
        info[key].update(stats, gflop_per_s=gflops, gflop=flops / 1e9 if flops else None)
        if matmul is not None and gflops is not None:
            info[key]["fraction_of_matmul"] = gflops / matmul["gflop_per_s"]

    dev = jax.devices()[0]
    result = {"model": info["main"]["model"], "height": args.height, "width": args.width,
              "batch": args.batch, "dtype": args.dtype, "num_classes": num_classes,
              **{k: v for k, v in info["main"].items() if k != "model"},
              "runs": args.runs, "warmup": args.warmup, "matmul": matmul,
              "device": {"platform": dev.platform, "kind": dev.device_kind,
                         "count": jax.device_count(), "host_cpus": os.cpu_count()}}
    if args.compare_vanilla:
        van = info["vanilla"]
        result["vanilla"] = {k: v for k, v in van.items() if k != "model"}
        result["dcrm_overhead"] = result["latency_ms"] / van["latency_ms"] - 1.0
        result["fps_drop"] = van["fps"] - result["fps"]
        result["fps_drop_fraction"] = 1.0 - result["fps"] / van["fps"]
        result["dcrm_params"] = result["params"] - van["params"]
        if result["flops"] and van["flops"]:
            result["dcrm_flop_overhead"] = result["flops"] / van["flops"] - 1.0
    return result


def _fmt(x: Any, spec: str) -> str:
    return "–" if x is None else format(x, spec)


def format_table(result: dict[str, Any]) -> str:
    """A few human-readable lines (the JSON line that follows holds everything)."""
    if result.get("what") == "loader":
        return (f"loader {result['loader_images_per_s']:.1f} img/s, train step "
                f"{result['step_images_per_s']:.1f} img/s (batch {result['batch']}, "
                f"{result['height']}×{result['width']}): loader/step throughput ratio "
                f"{result['loader_to_step_ratio']:.2f} (below 1: the step waits for data)")
    if result.get("what") == "seeds":
        lines = [f"{result['seeds']} seeds, batch {result['batch']}, {result['height']}×"
                 f"{result['width']}, ms per step of all seeds:",
                 f"  sequential runs {result['sequential_ms_per_step']:8.0f} ms "
                 f"({result['sequential_images_per_s']:.1f} img/s)"]
        for b in ("vmap", "map"):
            lines.append(f"  seed_batching={b:4s} {result[f'{b}_ms_per_step']:6.0f} ms "
                         f"({result[f'{b}_images_per_s']:.1f} img/s, "
                         f"{result[f'{b}_speedup']:.2f}× sequential)")
        return "\n".join(lines)
    if result.get("what") == "dcrm-train":
        return (f"{result['model']} training step, batch {result['batch']}, {result['height']}×"
                f"{result['width']}: vanilla {result['vanilla_ms_per_step']:.0f} ms, + DCRM "
                f"({'tiled' if result['dcrm_tiled'] else 'untiled'}) "
                f"{result['dcrm_ms_per_step']:.0f} ms ({result['dcrm_to_vanilla']:.2f}×)")
    if result.get("what") == "dtype-train":
        return (f"{result['model']}{' + DCRM' if result['dcrm'] else ''} training step, batch "
                f"{result['batch']}, {result['height']}×{result['width']}: float32 "
                f"{result['float32_ms_per_step']:.0f} ms, bfloat16 "
                f"{result['bfloat16_ms_per_step']:.0f} ms ({result['bfloat16_to_float32']:.2f}×)")
    rows = [("DCRM" if result["dcrm"]["enabled"] else "vanilla", result)]
    if "vanilla" in result:
        rows.append(("vanilla", result["vanilla"]))
    head = (f"{result['model']} {result['batch']}×{result['height']}×{result['width']} "
            f"{result['dtype']} on {result['device']['kind']}")
    lines = [head, f"{'variant':8s} {'median ms':>10s} {'min':>8s} {'max':>8s} {'FPS':>8s} "
             f"{'GFLOP':>8s} {'GFLOP/s':>8s} {'of mm':>6s} {'params':>11s}"]
    for name, r in rows:
        frac = r.get("fraction_of_matmul")
        lines.append(f"{name:8s} {r['latency_ms']:10.2f} {r['latency_min_ms']:8.2f} "
                     f"{r['latency_max_ms']:8.2f} {r['fps']:8.2f} {_fmt(r.get('gflop'), '8.2f')} "
                     f"{_fmt(r.get('gflop_per_s'), '8.1f')} "
                     f"{'–' if frac is None else f'{100 * frac:5.1f}%'} {r['params']:11,d}")
    mm = result.get("matmul")
    if mm:
        lines.append(f"matmul {mm['size']}² f32: {mm['latency_ms']:.2f} ms, "
                     f"{mm['gflop_per_s']:.1f} GFLOP/s (the ceiling above)")
    if "dcrm_overhead" in result:
        lines.append(f"DCRM overhead: latency {100 * result['dcrm_overhead']:+.1f}%, FPS "
                     f"{result['vanilla']['fps']:.2f} → {result['fps']:.2f} "
                     f"({-result['fps_drop']:+.2f})")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args, config = parse_args(sys.argv[1:] if argv is None else argv)
        if args.what == "loader":
            result = training.benchmark_loader(config, args)
        elif args.what == "seeds":
            result = training.benchmark_seeds(config, args)
        elif args.what == "dcrm-train":
            result = training.benchmark_dcrm_train(config, args)
        elif args.what == "dtype-train":
            result = training.benchmark_dtype_train(config, args)
        else:
            from sfs_jax import classes

            num_classes = args.num_classes or len(classes.get_class_table(config.data.classes))
            variables = _checkpoint_variables(args.workdir) if args.workdir else None
            result = benchmark_model(config, args, num_classes, variables)
    except (FileNotFoundError, KeyError, ValueError) as e:  # cli.ConfigArgError is a ValueError
        print(f"error: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    print(format_table(result))
    print(json.dumps(result, sort_keys=False))
    return 0


def _checkpoint_variables(workdir: str) -> Any | None:
    """The trained variables of ``workdir`` (None when it has no checkpoint yet)."""
    from sfs_jax import run as run_lib

    ckpt_dir = Path(workdir) / "checkpoints"
    if not ckpt_dir.is_dir() or not any(ckpt_dir.iterdir()):
        return None
    run = run_lib.load_run(workdir, checkpoint="best")
    state = jax.device_get(run.state)
    return {"params": state.params, "batch_stats": state.batch_stats}


if __name__ == "__main__":
    sys.exit(main())
