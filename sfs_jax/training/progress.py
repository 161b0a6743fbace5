"""What a training says before and while it runs: a start-up summary (data, classes, model,
devices) and an honest pace.

The first step of an attempt compiles the training program, which can take longer than a
hundred ordinary steps; a rate that counts it predicts hours for a run of minutes. So the pace
and the ETA come from the steps after it, and the first step is announced as compilation.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from typing import Any

import jax

from sfs_jax.models import summary as model_summary

clock = time.perf_counter


def cpu_threads() -> int:
    """CPU cores this process may run on (what XLA's CPU thread pool sizes itself to)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _devices_line() -> str:
    devices = jax.devices()
    kinds = sorted({d.device_kind for d in devices})
    hosts = f" on {jax.process_count()} processes" if jax.process_count() > 1 else ""
    return (f"devices: {len(devices)} × {jax.default_backend()} ({', '.join(kinds)}){hosts}; "
            f"{cpu_threads()} CPU threads")


def startup_lines(config: Any, sizes: Mapping[str, int | None], class_names: list[str],
                  params: Any, start: int, num_seeds: int = 1) -> list[str]:
    """The summary printed once before training: what the run reads, trains and runs on."""
    splits = ", ".join(f"{split} {'unbounded' if n is None else n}" for split, n in sizes.items())
    data = config.data
    model = config.model
    dcrm = " + DCRM" if model.dcrm.enabled else ""
    n_params = model_summary.count_params({"params": params}) // max(num_seeds, 1)
    seeds = f" × {num_seeds} seeds" if num_seeds > 1 else ""
    tc = config.train
    where = f"resuming at step {start}" if start else "from step 0"
    return [
        f"data: {data.source} ({splits} images); batch {data.batch_size}, crop "
        f"{tuple(data.crop)}",
        f"classes: {len(class_names)} ({', '.join(class_names)})",
        f"model: {model.name}{dcrm}, {n_params:,} parameters{seeds}; "
        f"{'pretrained ' + model.pretrained if model.pretrained else 'from scratch'}"
        f"{'; init from ' + model.init_from if model.init_from else ''}",
        _devices_line(),
        f"training: {tc.steps} steps {where}; validation every {tc.eval_every}, checkpoint "
        f"every {tc.checkpoint_every}"
        + (f"; stops after {tc.max_minutes:g} min" if tc.max_minutes else ""),
    ]


def format_seconds(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Pace:
    """Seconds per step from the steps after the first of this attempt (which compiles)."""

    def __init__(self, start: int, total: int) -> None:
        self.start, self.total = start, total
        self.began = clock()
        self.first_seconds: float | None = None
        self._after_first: tuple[float, int] | None = None  # (clock, step) after step 1
        self._last: tuple[float, int] = (self.began, start)  # the newest step done

    def step_done(self, step: int) -> float | None:
        """Record that ``step`` is done; returns the first step's seconds once, else None."""
        now = clock()
        self._last = (now, step)
        if self._after_first is None:
            self.first_seconds = now - self.began
            self._after_first = (now, step)
            return self.first_seconds
        return None

    def seconds_per_step(self) -> float | None:
        """The measured pace, ``None`` until a step after the first is done."""
        (t0, s0), (t1, s1) = self._after_first or self._last, self._last
        return None if s1 <= s0 else (t1 - t0) / (s1 - s0)

    def eta(self) -> float | None:
        rate = self.seconds_per_step()
        return None if rate is None else rate * (self.total - self._last[1])

    def postfix(self) -> str:
        """``6.52 s/step, eta 1:43:00`` (or ``eta ?`` before the pace is known)."""
        rate, eta = self.seconds_per_step(), self.eta()
        if rate is None or eta is None:
            return "eta ?"
        shown = f"{rate:.2f} s/step" if rate >= 0.5 else f"{1 / rate:.1f} step/s"
        return f"{shown}, eta {format_seconds(eta)}"


#: tqdm's line without its own rate and remaining time (they would count the compilation).
BAR_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]"
