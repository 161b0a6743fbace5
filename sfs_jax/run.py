"""The run layer: build a run from a config, restore one from its workdir, and the one rule for
"the same experiment" that resume and sweeps share.

Everything a command needs between a config and compiled steps lives here, so the tools
(training, evaluation, prediction, export, benchmarks, sweeps) never reach into each other.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import ml_collections

from sfs_jax import checkpoint as checkpoint_lib
from sfs_jax import config as config_lib
from sfs_jax import data as data_lib
from sfs_jax import files, models, optim, parallel, schedule
from sfs_jax import seeds as seeds_lib
from sfs_jax import step as step_lib
from sfs_jax.data import verify
from sfs_jax.models import layers
from sfs_jax.models import weights as weights_lib

# Keys a finished or resumed run may change without becoming a different experiment: where data
# lives, how it is read, and how often the run logs, evaluates and saves. ``train.steps`` may grow
# (a run is extended), see :func:`experiment_diff`.
NEUTRAL_KEYS = frozenset({
    "data.root", "data.num_workers", "data.prefetch", "data.read_threads",
    "train.progress", "train.log_every", "train.eval_every", "train.checkpoint_every",
    "train.keep", "train.max_minutes", "train.extend", "train.extensions", "eval.num_vis",
    "eval.fold_batch_norm",
    "model.scratch_warning",
})


@dataclasses.dataclass
class Run:
    """Everything a command needs to use a trained (or freshly initialised) run."""

    config: ml_collections.ConfigDict
    model: Any
    tx: Any
    engine: parallel.Engine
    state: Any
    class_table: Any

    @property
    def class_names(self) -> list[str]:
        return list(self.class_table.names)


def fold_batch_norm(config: Any) -> bool:
    """``eval.fold_batch_norm`` (absent from configs written before it: the schema's default)."""
    value = config.eval.get("fold_batch_norm", config_lib.base_config().eval.fold_batch_norm)
    return bool(value)


def compute_dtype(train_config: Any) -> Any:
    """``train.dtype`` as a JAX dtype (float32 | bfloat16), an error naming the key otherwise."""
    return layers.dtype_from_name(train_config.dtype, key="train.dtype")


def _init_state(config: ml_collections.ConfigDict, model: Any, tx: Any, seed: int) -> Any:
    crop = tuple(config.data.crop)
    # 'rbg' keys: initialising with the default (partitionable threefry) keys compiles 2-3x slower
    # on CPU; initialisation needs no cross-backend reproducibility.
    init_key = jax.random.key(seed, impl="rbg")
    state = step_lib.create_train_state(init_key, model, tx, (1, crop[0], crop[1], 3))
    if config.model.pretrained:
        loaded = weights_lib.apply_pretrained(
            {"params": state.params, "batch_stats": state.batch_stats}, config.model)
        state = state.replace(params=loaded["params"], batch_stats=loaded["batch_stats"])
    if config.model.init_from:
        state = init_from_workdir(state, config.model.init_from)
    return state


def warn_scratch(model_config: Any) -> None:
    """One line on stderr when a config that expects pretrained weights (its
    ``model.scratch_warning``) trains from scratch because ``model.pretrained`` is empty."""
    if model_config.scratch_warning and not str(model_config.pretrained).strip():
        print(f"warning: model.pretrained is empty, the backbone starts from random weights; "
              f"{model_config.scratch_warning}", file=sys.stderr)


def init_from_workdir(state: Any, workdir: str | Path) -> Any:
    """``state`` with every parameter and BatchNorm statistic that the trained ``workdir``'s best
    checkpoint holds (same path, same shape) taken from it; only DCRM's may be missing there."""
    trained = jax.device_get(load_run(workdir).state)
    out = {}
    for part in ("params", "batch_stats"):
        source = {jax.tree_util.keystr(k): v
                  for k, v in jax.tree_util.tree_leaves_with_path(getattr(trained, part))}

        def take(path, leaf, source=source, part=part):
            key = jax.tree_util.keystr(path)
            if key in source and source[key].shape == leaf.shape:
                return source[key]
            if "'dcrm'" not in key:
                raise ValueError(f"model.init_from: {workdir} has no {part}{key} of shape "
                                 f"{leaf.shape}: not the same network")
            return leaf

        out[part] = jax.tree_util.tree_map_with_path(take, getattr(state, part))
    return state.replace(**out)


def build_run(config: ml_collections.ConfigDict, *, seeds: Sequence[int] | None = None,
              abstract: bool = False) -> Run:
    """Model, optimiser, compiled steps and a freshly initialised (possibly pretrained) state.

    With several ``seeds`` the state is stacked over them and the engine is a vmapped
    ``seeds.SeedEngine``; otherwise a ``parallel.Engine`` for ``parallel.mode``. ``abstract=True``
    gives the state as ``jax.ShapeDtypeStruct``s (placed like ``engine.put_state`` would place a
    single copy) without compiling the initialisation: the target for restoring a checkpoint.
    """
    config_lib.check_keys(config)
    table = data_lib.class_table(config.data)
    num_classes = len(table)
    axis_name = parallel.batch_norm_axis(config.parallel)
    model = models.create_from_config(config.model, num_classes, axis_name=axis_name,
                                      dtype=compute_dtype(config.train),
                                      freeze_net=config.train.trainable == "dcrm")
    tx = schedule.make_optimizer(config.train)
    seeds = [config.seed] if seeds is None else list(seeds)
    if abstract:
        config = config_lib.apply_overrides(config, {"model.pretrained": "", "model.init_from": ""})
        states = [jax.eval_shape(functools.partial(_init_state, config, model, tx, s))
                  for s in seeds]
    else:
        warn_scratch(config.model)
        states = [_init_state(config, model, tx, s) for s in seeds]
    optim.check_head_lr(config.train, states[0].params)
    if config.train.trainable == "dcrm" and "dcrm" not in states[0].params:
        raise ValueError("train.trainable='dcrm' needs model.dcrm.enabled=True")
    if len(seeds) == 1:
        engine: Any = parallel.create_engine(config.parallel, model=model, tx=tx,
                                             train_config=config.train, num_classes=num_classes,
                                             fold_batch_norm=fold_batch_norm(config))
        state = states[0]
    else:
        engine = seeds_lib.create_seed_engine(len(seeds), model=model, tx=tx,
                                              train_config=config.train, num_classes=num_classes,
                                              grad_accum=int(config.parallel.grad_accum),
                                              batching=config.train.seed_batching,
                                              fold_batch_norm=fold_batch_norm(config))
        state = seeds_lib.stack_trees(states)
    if abstract:
        sharding = getattr(engine, "replicated", None)
        state = jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), state)
    else:
        state = engine.put_state(state)
    return Run(config=config, model=model, tx=tx, engine=engine, state=state, class_table=table)


def seed_configs(config: ml_collections.ConfigDict) -> list[ml_collections.ConfigDict]:
    """``train.num_seeds = S`` → S ordinary single-seed configs (seeds ``seed … seed + S − 1``)."""
    n = int(config.train.num_seeds)
    if n < 1:
        raise ValueError(f"config key 'train.num_seeds' must be >= 1, got {n}")
    return [config_lib.apply_overrides(config, {"seed": config.seed + k, "train.num_seeds": 1})
            for k in range(n)]


# ----------------------------------------------------------------------------- pre-flight

def run_splits(config: ml_collections.ConfigDict) -> list[str]:
    """The splits a training run reads: train, val (validation) and the final ``eval.split``."""
    return list(dict.fromkeys(["train", "val", str(config.eval.split)]))


def preflight(config: ml_collections.ConfigDict, splits: Sequence[str] | None = None
              ) -> dict[str, int | None]:
    """Before anything compiles: every split the run will read exists and is non-empty, the
    class table loads, and every pair of a folder/CamVid split is read (image header and end,
    the whole mask and its label ids: ``data.verify.preflight``, on a thread pool). Raises
    ``data.DatasetError`` / ``ValueError`` / ``FileNotFoundError`` naming the split, file or key,
    one error listing every problem. Returns the images per split (``None``: unbounded)."""
    splits = list(dict.fromkeys(run_splits(config) if splits is None else splits))
    for split in splits:
        try:
            source = data_lib.build_source(config.data, split)
        except (data_lib.DatasetError, FileNotFoundError, ValueError) as e:
            raise type(e)(f"split '{split}' (needed by this run) cannot be read: {e}") from None
        if len(source) == 0:
            raise data_lib.DatasetError(f"split '{split}' (needed by this run) has no images")
    return verify.preflight(config.data, splits)


# ----------------------------------------------------------------------------- same experiment


def experiment_diff(old: Mapping[str, Any], new: ml_collections.ConfigDict, *,
                    allow_longer: bool = True) -> list[str]:
    """Every key where the stored config ``old`` (a ``config.json`` dict) and ``new`` describe
    different experiments, as ``'key: old → new'``.

    Keys in :data:`NEUTRAL_KEYS` never count; ``train.steps`` counts only when it shrinks (a run
    may be extended, not cut short after the fact), or always with ``allow_longer=False`` (a
    finished run's result is for its own budget). A key absent from ``old`` (written by an
    older version) counts only when ``new`` moves it off the schema's default.
    """
    old_flat = config_lib.flatten(old)
    new_flat = config_lib.flatten(json.loads(config_lib.to_json(new)))
    defaults = config_lib.flatten(json.loads(config_lib.to_json(config_lib.base_config())))
    out = []
    for key, value in new_flat.items():
        if key in NEUTRAL_KEYS:
            continue
        before = old_flat.get(key, defaults.get(key))
        if key == "train.steps" and allow_longer and before is not None and value >= before:
            continue
        if before != value:
            out.append(f"{key}: {before!r} → {value!r}")
    return out


def read_config_json(workdir: str | Path) -> dict[str, Any] | None:
    """``workdir/config.json`` as a dict, ``None`` when there is none; bad JSON names the file."""
    return files.read_json(Path(workdir) / "config.json")


def check_same_experiment(workdir: str | Path, config: ml_collections.ConfigDict) -> None:
    """Refuse to continue ``workdir`` with a config that is a different experiment, naming every
    differing key with both values; nothing on disk is touched."""
    old = read_config_json(workdir)
    if old is None:
        return
    diff = experiment_diff(old, config)
    if diff:
        raise ValueError(f"{workdir} holds a run with a different config ({'; '.join(diff)}); "
                         f"use a new --workdir, or resume with only --workdir {workdir} "
                         "(its config.json is used)")


def extend_config(workdir: str | Path, config: ml_collections.ConfigDict
                  ) -> tuple[ml_collections.ConfigDict, str | None]:
    """``config`` with the stored run's ``train.extensions``, and the new entry when this start
    raises ``train.steps`` (``None`` otherwise). Raising it on a run whose schedule has begun to
    decay needs ``train.extend``; the refusal names both choices."""
    schedule.check_mode(config.train.extend)
    old = read_config_json(workdir)
    if old is None:
        return config, None
    old_train = config_lib.from_dict(old).train
    stored = tuple(old_train.extensions)
    config = config_lib.apply_overrides(config, {"train.extensions": stored})
    folder = Path(workdir) / "checkpoints"
    steps = checkpoint_lib.Checkpointer(folder).all_steps() if folder.is_dir() else []
    if config.train.steps <= old_train.steps or not steps:
        return config, None
    at, mode = max(steps), config.train.extend
    if not mode:
        if not stored and at <= old_train.warmup:  # still warming up: nothing has decayed
            return config, None
        raise ValueError(
            f"{workdir} holds a run trained to step {at} of train.steps={old_train.steps}, past "
            f"its warm-up: raising train.steps to {config.train.steps} changes the learning "
            f"rate of every later step; say how to extend it: "
            + schedule.describe_choice(at, old_train.steps, config.train.steps, old_train))
    new = schedule.entry(at, old_train.steps, mode)
    config = config_lib.apply_overrides(config, {"train.extensions": (*stored, new)})
    schedule.lr_fn(config.train)  # a restart too short for its warm-up fails here
    return config, new


# ----------------------------------------------------------------------------- restoring


def restore_group(ckpts: Sequence[checkpoint_lib.Checkpointer], engine: Any, state: Any,
                  vmapped: bool) -> tuple[Any, list[dict], list[dict], int]:
    """Restore every seed at the newest step all of them hold intact (a kill between two seeds'
    saves leaves them one checkpoint apart; a corrupt checkpoint is reported and skipped)."""
    common = set(ckpts[0].all_steps())
    for c in ckpts[1:]:
        common &= set(c.all_steps())
    if not common:
        raise checkpoint_lib.CheckpointError(
            "the seed folders share no checkpoint step: "
            + ", ".join(f"{c.directory}: {c.all_steps()}" for c in ckpts))
    step, skipped = None, []
    for candidate in sorted(common, reverse=True):
        problems = [f"{c.step_path(candidate)}: {why}" for c in ckpts
                    if (why := c.verify(candidate))]
        if not problems:
            step = candidate
            break
        skipped += problems
    if step is None:
        raise checkpoint_lib.CheckpointError("no good checkpoint to resume from: "
                                             + "; ".join(skipped))
    for problem in skipped:
        checkpoint_lib.warn(f"corrupt checkpoint {problem}; resuming from step {step}")
    host = engine.get_state(state)
    restored, loader_states, metas = [], [], []
    for i, c in enumerate(ckpts):
        target = seeds_lib.unstack_tree(host, i) if vmapped else host
        st, loader_state, meta = c.restore(step, target)
        restored.append(st)
        loader_states.append(loader_state)
        metas.append(meta or {})
    state = seeds_lib.stack_trees(restored) if vmapped else restored[0]
    return engine.put_state(state), loader_states, metas, step


def load_run(workdir: str | Path, *, checkpoint: str | int = "best",
             overrides: Sequence[str] = ()) -> Run:
    """Rebuild a run from its workdir (config.json) and restore ``best``, ``last`` or a step."""
    workdir = Path(workdir)
    stored = read_config_json(workdir)
    if stored is None:
        raise FileNotFoundError(f"{workdir / 'config.json'} not found: "
                                f"is {workdir} a training workdir?")
    config = config_lib.apply_overrides(config_lib.from_dict(stored), list(overrides))
    # The checkpoint holds every weight: no need for (or dependence on) the pretrained file, and
    # the restore target needs only shapes (no compiled initialisation).
    r = build_run(config, abstract=True)
    r.config = config
    which: Any = int(checkpoint) if str(checkpoint).isdigit() else checkpoint
    state, _, _ = checkpoint_lib.Checkpointer(workdir / "checkpoints").restore(which, r.state)
    r.state = r.engine.put_state(state)
    return r
