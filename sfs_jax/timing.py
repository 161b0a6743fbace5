"""The one timing helper: wall-clock seconds of JAX calls, waited for, summarised the same way by
every benchmark and command that reports a latency.

JAX dispatch is asynchronous, so every call is waited for with ``jax.block_until_ready``; without
it one would time the dispatch. Warm-up calls absorb compilation and are not counted.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax


class Timer:
    """Context manager measuring wall-clock seconds; call ``jax.block_until_ready`` inside it."""

    def __enter__(self) -> Timer:
        self.start = time.perf_counter()
        self.seconds = float("nan")
        return self

    def __exit__(self, *exc: object) -> None:
        self.seconds = time.perf_counter() - self.start


def sync_call(fn: Callable[..., Any], *args: Any,
              clock: Callable[[], float] = time.perf_counter) -> float:
    """Seconds of one call of ``fn(*args)``, waited for."""
    start = clock()
    jax.block_until_ready(fn(*args))
    return clock() - start


def time_fn(fn: Callable[..., Any], *args: Any, warmup: int = 2, runs: int = 10,
            clock: Callable[[], float] = time.perf_counter) -> dict[str, float]:
    """Seconds per call of ``fn(*args)``: ``{"median", "mean", "min", "max", "runs"}``.

    ``clock=time.process_time`` measures CPU seconds instead of wall-clock ones: on a CPU shared
    with other jobs and with single-threaded XLA, that is the stable measure of work.
    """
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = [sync_call(fn, *args, clock=clock) for _ in range(runs)]
    return {"median": statistics.median(times), "mean": statistics.fmean(times),
            "min": min(times), "max": max(times), "runs": float(runs)}


def time_interleaved(candidates: dict[str, tuple[Callable[..., Any], tuple]], runs: int,
                     warmup: int) -> dict[str, list[float]]:
    """Seconds per call of each candidate, timed round-robin with the order rotating each round,
    so slow drifts of a shared machine hit every candidate alike."""
    names = list(candidates)
    times: dict[str, list[float]] = {n: [] for n in names}
    for r in range(warmup + runs):
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:
            fn, args = candidates[name]
            t = sync_call(fn, *args)
            if r >= warmup:
                times[name].append(t)
    return times


def latency_stats(seconds: Sequence[float], batch: int = 1) -> dict[str, float]:
    """Median / min / max / mean latency in ms and FPS (``batch / median``)."""
    med = statistics.median(seconds)
    return {"latency_ms": 1e3 * med, "latency_min_ms": 1e3 * min(seconds),
            "latency_max_ms": 1e3 * max(seconds),
            "latency_mean_ms": 1e3 * statistics.fmean(seconds), "fps": batch / med,
            "runs": len(seconds)}


def time_calls(fn: Callable[[], Any], runs: int, warmup: int = 2) -> dict[str, float]:
    """:func:`latency_stats` of ``fn()`` (a call that returns host data or blocks itself)."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    return latency_stats([sync_call(fn) for _ in range(max(1, runs))])
