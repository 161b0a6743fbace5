"""Faults injected into training: a run killed at a chosen step, a loss that turns NaN.

Every engine that ``parallel.create_engine`` builds while the patch holds runs the wrapped step,
so the trainer meets the fault where a real one would strike. Use inside
``monkeypatch.context()`` when the same test trains again without the fault.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from sfs_jax import parallel

Step = Callable[..., tuple[Any, dict]]


def wrap_train_steps(monkeypatch: Any, wrap: Callable[[Step], Step]) -> None:
    real = parallel.create_engine

    def create(*args, **kwargs):
        engine = real(*args, **kwargs)
        engine.train_step = wrap(engine.train_step)
        return engine

    monkeypatch.setattr(parallel, "create_engine", create)


def interrupt_at_call(n: int) -> Callable[[Step], Step]:
    """``KeyboardInterrupt`` at the ``n``-th step call (counted over every engine built)."""
    calls = {"n": 0}

    def wrap(step_fn: Step) -> Step:
        def step(*args, **kwargs):
            calls["n"] += 1
            if calls["n"] == n:
                raise KeyboardInterrupt
            return step_fn(*args, **kwargs)

        return step

    return wrap


def nan_loss_from_step(first: int) -> Callable[[Step], Step]:
    """The reported loss becomes NaN once the state has taken ``first`` steps."""

    def wrap(step_fn: Step) -> Step:
        def step(state, batch, rng):
            state, metrics = step_fn(state, batch, rng)
            if int(jax.device_get(state.step)) >= first:
                metrics = dict(metrics, loss=metrics["loss"] * np.nan)
            return state, metrics

        return step

    return wrap
