"""Extending a run: the learning-rate schedule of a run whose ``train.steps`` was raised after it
had started decaying, as a named choice (``train.extend``).

The poly schedule is a function of ``train.steps``: raising it on a run past its warm-up moves
every later learning rate (at step 120 of a 120-step run 1.5e-4, at step 130 of the same run
raised to 240 steps 1.8e-3), which nobody asked for. So an extension says what it wants:

- ``continue``: the rate goes on decaying from the last one used (step ``A − 1``), with the
  same power, to 0 at the new ``train.steps``. Continuous; a finished run goes on at its end rate.
- ``restart``: a new schedule over the added steps: ``train.warmup`` steps of warm-up, then poly
  from ``train.lr`` to 0 at the new ``train.steps`` (a warm restart; momentum is kept).

Each extension is recorded in the run's config as ``train.extensions`` entries ``"A:H:mode"``: at
step ``A`` the schedule of horizon ``H`` (the ``train.steps`` before) gave way to ``mode``. The
steps before ``A`` keep the schedule they were trained with, so a resume inside an extension, an
evaluation or an export rebuilds exactly the same run.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax

from sfs_jax import optim

MODES = ("continue", "restart")

Entry = tuple[int, int, str]  # (step A, horizon H before it, mode)


def parse_extensions(train_config: Mapping[str, Any]) -> list[Entry]:
    """``train.extensions`` as ``(A, H, mode)`` tuples; a malformed entry names the key."""
    out = []
    for text in train_config.get("extensions", ()) or ():
        parts = str(text).split(":")
        if len(parts) != 3 or not parts[0].isdigit() or not parts[1].isdigit() \
                or parts[2] not in MODES:
            raise ValueError(f"config key 'train.extensions': cannot read {text!r} "
                             "(expected 'STEP:STEPS_BEFORE:continue|restart')")
        out.append((int(parts[0]), int(parts[1]), parts[2]))
    return out


def entry(at: int, steps_before: int, mode: str) -> str:
    return f"{at}:{steps_before}:{mode}"


def check_mode(mode: str) -> None:
    if mode not in ("", *MODES):
        raise ValueError(f"config key 'train.extend' must be one of {MODES} (or empty), "
                         f"got {mode!r}")


def _poly(train_config: Mapping[str, Any], **changes: Any) -> optax.Schedule:
    return optim.lr_schedule({**_plain(train_config), **changes})


def _plain(train_config: Mapping[str, Any]) -> dict[str, Any]:
    return dict(train_config.to_dict() if hasattr(train_config, "to_dict") else train_config)


def lr_fn(train_config: Mapping[str, Any]) -> Callable[[Any], jax.Array]:
    """The learning rate of update ``t`` (0-based) over the whole run, extensions included."""
    extensions = parse_extensions(train_config)
    if not extensions:
        return optim.lr_schedule(train_config)
    ends = [a for a, _, _ in extensions[1:]] + [int(train_config["steps"])]
    pieces: list[tuple[int, optax.Schedule]] = [(0, _poly(train_config,
                                                          steps=extensions[0][1]))]
    for (start, _, mode), end in zip(extensions, ends, strict=True):
        if end <= start:
            raise ValueError(f"config key 'train.extensions': the extension at step {start} "
                             f"ends at step {end}")
        previous = _combine(pieces)
        pieces.append((start, _segment(train_config, mode, start, end, previous)))
    return _combine(pieces)


def _segment(train_config: Mapping[str, Any], mode: str, start: int, end: int,
             previous: Callable[[Any], jax.Array]) -> Callable[[Any], jax.Array]:
    if mode == "restart":
        warmup = int(train_config["warmup"])
        if warmup >= end - start:
            raise ValueError(f"train.extend=restart: train.warmup={warmup} must be shorter than "
                             f"the {end - start} added steps")
        poly = _poly(train_config, steps=end - start)
        return lambda t: poly(jnp.asarray(t, jnp.float32) - start)
    anchor = float(previous(start - 1)) if start > 0 else float(train_config["lr"])
    poly = _poly(train_config, lr=anchor, warmup=0, steps=end - start + 1)
    return lambda t: poly(jnp.asarray(t, jnp.float32) - (start - 1))


def _combine(pieces: list[tuple[int, Callable[[Any], jax.Array]]]
             ) -> Callable[[Any], jax.Array]:
    def schedule(count: Any) -> jax.Array:
        t = jnp.asarray(count, jnp.float32)
        out = pieces[0][1](t)
        for start, fn in pieces[1:]:
            out = jnp.where(t >= start, fn(t), out)
        return out

    return schedule


def is_extended(train_config: Mapping[str, Any]) -> bool:
    return bool(train_config.get("extensions", ()))


def _update_count(opt_state: Any) -> jax.Array:
    """The update count the SGD learning rate is scheduled on (optax keeps it in its state)."""
    found = [s for s in jax.tree_util.tree_leaves(
        opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByScheduleState))
        if isinstance(s, optax.ScaleByScheduleState)]
    if not found:  # pragma: no cover - the optimiser always schedules its rate
        raise ValueError("the optimiser state holds no schedule count")
    return found[0].count


def make_optimizer(train_config: Mapping[str, Any], params: Any = None
                   ) -> optax.GradientTransformation:
    """``optim.make_optimizer``; for an extended run the same optimiser (same state tree, so its
    checkpoints restore) at a constant ``train.lr``, its updates scaled to :func:`lr_fn`."""
    if not is_extended(train_config):
        return optim.make_optimizer(train_config, params)
    lr = float(train_config["lr"])
    base = optim.make_optimizer({**_plain(train_config), "warmup": 0, "power": 0.0}, params)
    schedule = lr_fn(train_config)

    def update(updates, state, params=None):
        count = _update_count(state)
        updates, state = base.update(updates, state, params)
        factor = schedule(count) / lr if lr else jnp.zeros(())
        return jax.tree_util.tree_map(lambda u: u * factor.astype(u.dtype), updates), state

    return optax.GradientTransformation(base.init, update)


def describe_choice(at: int, steps_before: int, steps: int, train_config: Mapping[str, Any]
                    ) -> str:
    """The two ways to extend, with the learning rates each would start from."""
    last = float(lr_fn(train_config)(at - 1)) if at > 0 else float(train_config["lr"])
    warmup = int(train_config["warmup"])
    return (f"--config.train.extend=continue (the learning rate goes on decaying from "
            f"{last:.3g} to 0 at step {steps}) or --config.train.extend=restart (a new "
            f"warm-up of {warmup} step{'' if warmup == 1 else 's'} and poly decay from train.lr="
            f"{float(train_config['lr']):g} over steps {at}–{steps})")
