"""The GPU benchmark that ``benchmarks/gpu.sh`` runs: ``python -m sfs_jax.benchmarks.gpu``.

On one accelerator (meant for an NVIDIA GPU with JAX's CUDA build): the 640×1280 batch-1 eval
forward of every registered network with and without DCRM (paper placement: the full-resolution
output) in float32 and bfloat16, then the training step (OHEM + auxiliary heads, SGD momentum) of
BiSeNet + DCRM at the paper's batch 12, crop 640×640, in both dtypes. Each entry: compile, a few
warm-up calls, then the median of ``runs`` timed calls (``jax.block_until_ready``). One JSON line
per entry as it finishes, and one JSON object with everything as the last line.

A time budget (``SFS_GPU_BUDGET_S``, default 420 s) keeps the whole run under 8 minutes: entries
that would start after it are listed as skipped. ``SFS_GPU_TINY=1`` shrinks every size (forward
64×128, train batch 2 at 64×64, 2 runs) so that the script can be checked on a CPU;
``SFS_GPU_NETS=bisenet,swiftnet`` limits the networks.
"""

from __future__ import annotations

import functools
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _settings() -> dict[str, Any]:
    tiny = os.environ.get("SFS_GPU_TINY", "") not in ("", "0")
    from sfs_jax import models

    nets = [n for n in os.environ.get("SFS_GPU_NETS", "").split(",") if n]
    unknown = [n for n in nets if n not in models.MODELS]
    if unknown:
        raise SystemExit(f"error: SFS_GPU_NETS names unknown network(s) {unknown} "
                         f"(known: {', '.join(models.model_names())})")
    return {
        "tiny": tiny,
        "forward": (1, 64, 128) if tiny else (1, 640, 1280),
        "train": (2, 64, 64) if tiny else (12, 640, 640),
        "runs": 2 if tiny else 10,
        "warmup": 1 if tiny else 2,
        "budget_s": float(os.environ.get("SFS_GPU_BUDGET_S", "420")),
        "nets": nets or list(models.model_names()),
    }


def _time(fn: Callable[[], Any], warmup: int, runs: int) -> dict[str, float]:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(1e3 * (time.perf_counter() - start))
    return {"median_ms": round(statistics.median(times), 3), "min_ms": round(min(times), 3)}


def forward_entry(name: str, dcrm: bool, dtype: str, shape: tuple[int, int, int],
                  warmup: int, runs: int) -> dict[str, Any]:
    from sfs_jax import config as config_lib
    from sfs_jax import models

    cfg = config_lib.base_config().model
    model = models.create(name, 11, dcrm=cfg.dcrm if dcrm else None, dtype=dtype)
    b, h, w = shape
    x = jnp.zeros((b, h, w, 3), jnp.uint8)
    variables = jax.jit(lambda: model.init(jax.random.key(0), x))()
    start = time.perf_counter()
    compiled = jax.jit(lambda v, x: model.apply(v, x, train=False)).lower(variables, x).compile()
    compile_s = time.perf_counter() - start
    stats = _time(lambda: compiled(variables, x), warmup, runs)
    return {"what": "forward", "model": name, "dcrm": dcrm, "dtype": dtype, "batch": b,
            "height": h, "width": w, "compile_s": round(compile_s, 2), **stats,
            "fps": round(1e3 * b / stats["median_ms"], 2)}


def train_entry(dtype: str, shape: tuple[int, int, int], warmup: int, runs: int
                ) -> dict[str, Any]:
    from sfs_jax import config as config_lib
    from sfs_jax import models, optim
    from sfs_jax import step as step_lib

    cfg = config_lib.base_config()
    cfg.train.dtype = dtype
    model = models.create_from_config(cfg.model, 11, dtype=dtype)
    tx = optim.make_optimizer(cfg.train)
    b, h, w = shape
    state = step_lib.create_train_state(jax.random.key(0), model, tx, (1, h, w, 3))
    rng = np.random.default_rng(0)
    batch = {"image": jnp.asarray(rng.integers(0, 256, (b, h, w, 3), dtype=np.uint8)),
             "label": jnp.asarray(rng.integers(0, 11, (b, h, w)).astype(np.int32))}
    fn = jax.jit(functools.partial(step_lib.train_step, model=model, tx=tx,
                                   train_config=cfg.train), donate_argnums=(0,))
    key = jax.random.key(1)
    start = time.perf_counter()
    compiled = fn.lower(state, batch, key).compile()
    compile_s = time.perf_counter() - start
    holder = {"state": state}

    def step() -> Any:
        holder["state"], metrics = compiled(holder["state"], batch, key)
        return holder["state"], metrics

    stats = _time(step, warmup, runs)
    mem = compiled.memory_analysis()
    return {"what": "train_step", "model": "bisenet", "dcrm": True, "placement": "output",
            "dtype": dtype, "batch": b, "height": h, "width": w,
            "compile_s": round(compile_s, 2), **stats,
            "images_per_s": round(1e3 * b / stats["median_ms"], 2),
            "temp_mb": round(getattr(mem, "temp_size_in_bytes", 0) / 1e6, 1)}


def main() -> int:
    s = _settings()
    t0 = time.perf_counter()
    dev = jax.devices()[0]
    result: dict[str, Any] = {"device": str(getattr(dev, "device_kind", dev.platform)),
                              "platform": dev.platform, "jax": jax.__version__,
                              "tiny": s["tiny"], "entries": [], "skipped": [], "errors": []}
    plan: list[tuple[str, Callable[[], dict[str, Any]]]] = []
    for dtype in ("float32", "bfloat16"):
        for name in s["nets"]:
            for dcrm in (False, True):
                plan.append((f"forward {name} dcrm={dcrm} {dtype}", functools.partial(
                    forward_entry, name, dcrm, dtype, s["forward"], s["warmup"], s["runs"])))
    for dtype in ("float32", "bfloat16"):
        plan.append((f"train_step bisenet+dcrm {dtype}", functools.partial(
            train_entry, dtype, s["train"], s["warmup"], s["runs"])))
    # The train steps first: they are the entries a short budget must not lose.
    plan = plan[-2:] + plan[:-2]
    for label, entry in plan:
        if time.perf_counter() - t0 > s["budget_s"]:
            result["skipped"].append(label)
            continue
        try:
            row = entry()
        except Exception as e:  # noqa: BLE001 - one failing network must not lose the rest
            result["errors"].append({"entry": label, "error": f"{type(e).__name__}: {e}"[:500]})
            print(json.dumps(result["errors"][-1]), flush=True)
            continue
        result["entries"].append(row)
        print(json.dumps(row), flush=True)
    result["total_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result))
    return 0 if not result["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
