"""Scale-out benchmarks: ``python -m sfs_jax.benchmarks.parallel --bench`` times the train step
of a small BiSeNet + DCRM on 1 and 8 (simulated, on CPU) devices in every ``parallel.mode``;
``--memory`` prints XLA's memory estimate of a one-device step per ``grad_accum`` (see
docs/SCALING.md)."""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sfs_jax import config as config_lib
from sfs_jax import models, optim
from sfs_jax import step as step_lib
from sfs_jax.models.layers import dtype_from_name
from sfs_jax.parallel import MODES, batch_norm_axis, create_engine, make_mesh


def _bench_worker(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Time the train step of every mode on the first ``args.num_devices`` devices."""
    devices = jax.devices()[: args.num_devices]
    if len(devices) < args.num_devices:
        raise SystemExit(f"asked for {args.num_devices} devices, {jax.default_backend()} has "
                         f"{len(devices)}")
    tc = config_lib.base_config().train
    num_classes = 11
    dcrm = dict(config_lib.base_config().model.dcrm)
    rng = np.random.default_rng(0)
    batch = {"image": rng.integers(0, 256, (args.batch, args.size, args.size, 3), np.uint8),
             "label": rng.integers(0, num_classes, (args.batch, args.size, args.size), np.int32)}
    state = tx = None
    results = []
    for mode in args.modes.split(","):
        pc = ml_collections.ConfigDict({"mode": mode, "grad_accum": int(args.grad_accum)})
        model = models.create(args.model, num_classes, dcrm=dcrm, width=args.width,
                              axis_name=batch_norm_axis(pc))
        if state is None:
            tx = optim.make_optimizer(tc)
            state = jax.device_get(step_lib.create_train_state(
                jax.random.key(0), model, tx, (1, args.size, args.size, 3)))
        engine = create_engine(pc, model=model, tx=tx, train_config=tc,
                               num_classes=num_classes, mesh=make_mesh(devices))
        s = engine.put_state(state)
        start = time.perf_counter()
        s, m = engine.train_step(s, engine.put_batch(batch), jax.random.key(0))
        jax.block_until_ready(m)
        compile_s = time.perf_counter() - start
        times = []
        for i in range(args.steps):
            start = time.perf_counter()
            s, m = engine.train_step(s, engine.put_batch(batch), jax.random.key(i))
            jax.block_until_ready((s, m))
            times.append(time.perf_counter() - start)
        step_s = statistics.median(times)
        results.append({
            "mode": mode, "devices": len(devices), "platform": devices[0].platform,
            "model": args.model, "size": args.size, "global_batch": args.batch,
            "grad_accum": int(args.grad_accum), "first_step_s": round(compile_s, 2),
            "step_ms": round(1e3 * step_s, 1), "images_per_s": round(args.batch / step_s, 2),
            "loss": float(m["loss"])})
    return results


def _memory(args: argparse.Namespace) -> int:
    """Compile (without running) the one-device train step for a per-device batch and print XLA's
    memory analysis for each ``--grad-accum`` value: will it fit a card?"""
    tc = config_lib.apply_overrides(config_lib.base_config(), {"train.dtype": args.dtype}).train
    dtype = dtype_from_name(args.dtype, key="--dtype")
    model = models.create(args.model, 11, dcrm=dict(config_lib.base_config().model.dcrm),
                          width=args.width, dtype=dtype)
    tx = optim.make_optimizer(tc)
    key = jax.random.key(0)
    state = jax.eval_shape(functools.partial(step_lib.create_train_state, model=model, tx=tx,
                                             image_shape=(1, 64, 64, 3)), key)
    shape = (args.batch, args.size, args.size)
    batch = {"image": jax.ShapeDtypeStruct((*shape, 3), jnp.uint8),
             "label": jax.ShapeDtypeStruct(shape, jnp.int32)}
    for accum in (int(k) for k in str(args.grad_accum).split(",")):
        fn = jax.jit(functools.partial(step_lib.train_step, model=model, tx=tx,
                                       train_config=tc, grad_accum=accum), donate_argnums=(0,))
        start = time.perf_counter()
        mem = fn.lower(state, batch, key).compile().memory_analysis()
        gib = lambda b: round(b / 2**30, 3)
        print(json.dumps({
            "model": args.model, "platform": jax.default_backend(), "dtype": args.dtype,
            "per_device_batch": args.batch, "size": args.size, "grad_accum": accum,
            "temp_gib": gib(mem.temp_size_in_bytes), "argument_gib": gib(
                mem.argument_size_in_bytes), "output_gib": gib(mem.output_size_in_bytes),
            "alias_gib": gib(mem.alias_size_in_bytes),
            "compile_s": round(time.perf_counter() - start, 1)}), flush=True)
    return 0


def _bench(args: argparse.Namespace) -> int:
    """One worker process per device count (simulated CPU devices need their own process)."""
    rows = []
    for count in (int(c) for c in args.devices.split(",")):
        env = dict(os.environ)
        flags = env.get("XLA_FLAGS", "")
        env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()
        cmd = [sys.executable, "-m", "sfs_jax.benchmarks.parallel", "--bench-worker",
               "--num-devices", str(count), "--modes", args.modes, "--model", args.model,
               "--width", str(args.width), "--size", str(args.size), "--batch", str(args.batch),
               "--steps", str(args.steps), "--grad-accum", str(args.grad_accum)]
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        if done.returncode:
            print(done.stderr[-2000:], file=sys.stderr)
            return done.returncode
        for line in done.stdout.splitlines():
            if line.startswith("{"):
                rows.append(json.loads(line))
                print(line, flush=True)
    print(f"{'mode':<10} {'devices':>7} {'step ms':>9} {'img/s':>8} {'first step s':>13}")
    for r in rows:
        print(f"{r['mode']:<10} {r['devices']:>7} {r['step_ms']:>9.1f} {r['images_per_s']:>8.2f} "
              f"{r['first_step_s']:>13.1f}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.benchmarks.parallel", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bench", action="store_true", help="time the step on --devices counts")
    p.add_argument("--bench-worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--memory", action="store_true",
                   help="print XLA's memory analysis of the one-device step (--batch per device)")
    p.add_argument("--dtype", default="float32", help="--memory: float32 | bfloat16")
    p.add_argument("--devices", default="1,8", help="device counts to compare (default 1,8)")
    p.add_argument("--num-devices", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--model", default="bisenet")
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--size", type=int, default=64, help="square crop size")
    p.add_argument("--batch", type=int, default=8, help="global batch")
    p.add_argument("--steps", type=int, default=5, help="timed steps (median reported)")
    p.add_argument("--grad-accum", default="1", help="micro-batches (--memory: a list, 1,2,4)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.bench_worker:
        for row in _bench_worker(args):
            print(json.dumps(row), flush=True)
        return 0
    if args.memory:
        return _memory(args)
    if args.bench:
        return _bench(args)
    p.print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
