"""Loader throughput (images/s) with the training augmentation, per number of grain workers.

A 'plain' row runs the same source reads and augmentations in a Python loop without grain, so
the cost of grain itself (and what its workers buy) can be read off next to it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import ml_collections
import numpy as np

from sfs_jax.data.transforms import AugmentConfig, augment


def _with(data_config: Any, **values: Any) -> ml_collections.ConfigDict:
    cfg = ml_collections.ConfigDict(data_config.to_dict())
    with cfg.unlocked():
        for k, v in values.items():
            cfg[k] = v
    return cfg


def bench_plain(data_config: Any, steps: int, seed: int = 0, source=None) -> dict[str, Any]:
    """The same stream as the loader with 0 workers, produced by a plain loop."""
    from sfs_jax.data import build_source
    from sfs_jax.data.loader import record_rng, stream_record

    source = source if source is not None else build_source(data_config, "train")
    cfg = AugmentConfig.from_data_config(data_config)
    b = int(data_config.batch_size)
    n = 0 if getattr(source, "unbounded", False) else len(source)  # 0: no epochs
    perms: dict = {}  # each epoch's permutation once, as the loader's sampler keeps them
    start = time.perf_counter()
    for step in range(steps):
        items = []
        for j in range(b):
            g = step * b + j
            key = stream_record(seed, g, n, perms)
            items.append(augment(source[key], record_rng(seed, g), cfg))
        np.stack([it["image"] for it in items])
        np.stack([it["label"] for it in items]).astype(np.int32)
    seconds = time.perf_counter() - start
    return {"loader": "plain", "workers": 0, "steps": steps, "batch": b,
            "seconds": round(seconds, 3), "images_per_s": round(steps * b / seconds, 2)}


def bench_loader(data_config: Any, workers: int, steps: int, warmup: int = 2,
                 seed: int = 0, source=None) -> dict[str, Any]:
    """Images/s of ``make_train_loader`` after ``warmup`` batches (worker start-up excluded)."""
    from sfs_jax.data.loader import make_train_loader

    cfg = _with(data_config, num_workers=int(workers))
    loader = make_train_loader(cfg, seed, num_steps=warmup + steps, source=source)
    t0 = time.perf_counter()
    for _ in range(warmup):
        next(loader)
    startup = time.perf_counter() - t0
    start = time.perf_counter()
    for _ in range(steps):
        batch = next(loader)
    seconds = time.perf_counter() - start
    loader.close()
    b = batch["image"].shape[0]
    return {"loader": "grain", "workers": int(workers), "steps": steps, "batch": b,
            "crop": list(batch["image"].shape[1:3]), "warmup_seconds": round(startup, 2),
            "seconds": round(seconds, 3), "images_per_s": round(steps * b / seconds, 2)}


def run(data_config: Any, workers: Sequence[int] = (0, 1, 2), steps: int = 10,
        warmup: int = 2, plain: bool = True) -> list[dict[str, Any]]:
    """One row per loader; every row builds its own source, so no row profits from another's
    cache (synthetic sources keep rendered scenes)."""
    rows = [bench_plain(data_config, steps)] if plain else []
    rows += [bench_loader(data_config, w, steps, warmup) for w in workers]
    return rows
