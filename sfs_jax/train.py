"""Training: ``python -m sfs_jax.train [--config FILE] [--config.key=value …] [--workdir DIR]``.

With no argument it trains the built-in default (BiSeNet + DCRM on synthetic SFS scenes), which
finishes in a few minutes on a 2-core CPU. A workdir holding a checkpoint is resumed: same
loader position, same per-step randomness, hence the same final parameters as an uninterrupted run.

What a workdir holds: ``config.json``, ``metrics.jsonl`` (one JSON object per logged step), ``tb/``
(TensorBoard events), ``checkpoints/``, ``eval.json`` and ``plots/`` (curves, predictions,
per-class IoU).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from tqdm import tqdm

from sfs_jax import checkpoint as checkpoint_lib
from sfs_jax import config as config_lib
from sfs_jax import data as data_lib
from sfs_jax import evaluate as evaluate_lib
from sfs_jax import files, models, optim, parallel, viz
from sfs_jax import seeds as seeds_lib
from sfs_jax import step as step_lib
from sfs_jax.models import weights as weights_lib


class TrainingDiverged(RuntimeError):
    """The loss or the gradients stopped being finite; the last good checkpoint is kept."""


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


def compute_dtype(train_config: Any) -> Any:
    name = train_config.dtype
    if name not in ("float32", "bfloat16"):
        raise ValueError(f"config key 'train.dtype' must be float32 or bfloat16, got '{name}'")
    return jnp.bfloat16 if name == "bfloat16" else jnp.float32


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
    return state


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
                                      dtype=compute_dtype(config.train))
    tx = optim.make_optimizer(config.train)
    seeds = [config.seed] if seeds is None else list(seeds)
    if abstract:
        config = config_lib.apply_overrides(config, {"model.pretrained": ""})
        states = [jax.eval_shape(functools.partial(_init_state, config, model, tx, s))
                  for s in seeds]
    else:
        states = [_init_state(config, model, tx, s) for s in seeds]
    optim.make_optimizer(config.train, states[0].params)  # checks head_lr_mult against the tree
    if len(seeds) == 1:
        engine: Any = parallel.create_engine(config.parallel, model=model, tx=tx,
                                             train_config=config.train, num_classes=num_classes)
        state = states[0]
    else:
        engine = seeds_lib.create_seed_engine(len(seeds), model=model, tx=tx,
                                              train_config=config.train, num_classes=num_classes,
                                              grad_accum=int(config.parallel.grad_accum),
                                              batching=config.train.seed_batching)
        state = seeds_lib.stack_trees(states)
    if abstract:
        sharding = getattr(engine, "replicated", None)
        state = jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), state)
    else:
        state = engine.put_state(state)
    return Run(config=config, model=model, tx=tx, engine=engine, state=state, class_table=table)


def _check_resume_config(workdir: Path, config: ml_collections.ConfigDict) -> None:
    """A resumed run must be the same model on the same data; say which keys differ otherwise."""
    path = workdir / "config.json"
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from e
    new = json.loads(config_lib.to_json(config))
    diff = [f"{group}.{k}" for group in ("model", "data") for k in new[group]
            if old.get(group, {}).get(k) != new[group][k]]
    if diff:
        raise ValueError(f"{workdir} holds a run with a different config ({', '.join(diff)}); "
                         "use a new --workdir or the same config to resume")


def seed_configs(config: ml_collections.ConfigDict) -> list[ml_collections.ConfigDict]:
    """``train.num_seeds = S`` → S ordinary single-seed configs (seeds ``seed … seed + S − 1``)."""
    n = int(config.train.num_seeds)
    if n < 1:
        raise ValueError(f"config key 'train.num_seeds' must be >= 1, got {n}")
    return [config_lib.apply_overrides(config, {"seed": config.seed + k, "train.num_seeds": 1})
            for k in range(n)]


def run(config: ml_collections.ConfigDict, workdir: str | Path) -> dict:
    """Train (or resume) the run of ``config`` in ``workdir``; return the final evaluation.

    With ``train.num_seeds = S > 1`` the S seeds train at once (vmapped) into ordinary run folders
    ``workdir/seed=K``; the result then holds every seed's evaluation and their mean mIoU.
    """
    configs = seed_configs(config)
    if len(configs) == 1:
        return run_many(configs, [Path(workdir)])[0]
    workdirs = [Path(workdir) / f"seed={c.seed}" for c in configs]
    results = run_many(configs, workdirs)
    mious = [r["miou"] for r in results]
    summary = {"miou": float(np.mean(mious)), "miou_std": float(np.std(mious, ddof=1)),
               "num_images": results[0]["num_images"], "seeds": [c.seed for c in configs],
               "runs": [str(w) for w in workdirs]}
    if jax.process_index() == 0:
        files.write_json_atomic(Path(workdir) / "seeds.json", summary)
    return summary


def _restore_group(ckpts: list, engine: Any, state: Any, vmapped: bool
                   ) -> tuple[Any, list[dict], list[dict], int]:
    """Restore every seed at the newest step all of them hold (a kill between two seeds' saves
    leaves them one checkpoint apart)."""
    common = set(ckpts[0].all_steps())
    for c in ckpts[1:]:
        common &= set(c.all_steps())
    if not common:
        raise checkpoint_lib.CheckpointError(
            "the seed folders share no checkpoint step: "
            + ", ".join(f"{c.directory}: {c.all_steps()}" for c in ckpts))
    step = max(common)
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


def run_many(configs: Sequence[ml_collections.ConfigDict], workdirs: Sequence[Path]
             ) -> list[dict]:
    """Train runs that differ only in their seed together (one run: no vmap, any parallel mode)."""
    for c in configs:
        config_lib.check_keys(c)
    base = configs[0]
    if any(config_lib.apply_overrides(c, {"seed": base.seed}).to_dict() != base.to_dict()
           for c in configs[1:]):
        raise ValueError("runs trained together may differ only in 'seed'")
    vmapped = len(configs) > 1
    is_main = jax.process_index() == 0
    tc = base.train
    ckpts = [checkpoint_lib.Checkpointer(Path(w) / "checkpoints", keep=tc.keep) for w in workdirs]
    if is_main:
        for c, w, ck in zip(configs, workdirs, ckpts, strict=True):
            if ck.latest_step() is not None:
                _check_resume_config(Path(w), c)
            files.write_text_atomic(Path(w) / "config.json", config_lib.to_json(c))

    r = build_run(base, seeds=[c.seed for c in configs] if vmapped else None)
    engine, state = r.engine, r.state
    loaders = [data_lib.make_train_loader(c.data, c.seed, num_steps=tc.steps,
                                          process_index=jax.process_index(),
                                          process_count=jax.process_count()) for c in configs]
    start_step = 0
    best = [-1.0] * len(configs)
    if all(ck.latest_step() is not None for ck in ckpts):
        state, loader_states, metas, start_step = _restore_group(ckpts, engine, state, vmapped)
        for loader, ls in zip(loaders, loader_states, strict=True):
            loader.set_state(ls)
        best = [float(m.get("best_miou", -1.0)) for m in metas]
        if is_main:
            for w in workdirs:
                files.truncate_jsonl(Path(w) / "metrics.jsonl", start_step)
            print(f"resuming {', '.join(map(str, workdirs))} from step {start_step}")

    writers = [_tensorboard(Path(w)) for w in workdirs] if is_main else []
    step_keys = [jax.random.fold_in(jax.random.key(c.seed), 1) for c in configs]
    finite = jnp.array(True)
    last_val: list[float | None] = [None] * len(configs)
    bar = tqdm(total=tc.steps, initial=start_step, desc="train", unit="step",
               disable=not (tc.progress and is_main), dynamic_ncols=True)
    iterators = [iter(loader) for loader in loaders]
    tick, tick_step = time.perf_counter(), start_step
    try:
        for step in range(start_step, tc.steps):
            batches = [next(it) for it in iterators]
            keys = [jax.random.fold_in(k, step) for k in step_keys]
            if vmapped:
                state, m = engine.train_step(state, engine.put_batches(batches), jnp.stack(keys))
            else:
                state, m = engine.train_step(state, engine.put_batch(batches[0]), keys[0])
            finite = finite & jnp.all(jnp.isfinite(m["loss"]) & jnp.isfinite(m["grad_norm"]))
            done = step + 1
            last = done == tc.steps
            if done % tc.log_every == 0 or last:
                host_m = jax.device_get(m)
                _guard(finite, done, workdirs)
                now = time.perf_counter()
                speed = ((done - tick_step) * base.data.batch_size * len(configs)
                         / max(now - tick, 1e-9))
                tick, tick_step = now, done
                rows = [{k: float(np.asarray(v)[i] if vmapped else v) for k, v in host_m.items()}
                        for i in range(len(configs))]
                for i, row in enumerate(rows):
                    row.update(step=done, images_per_s=speed)
                    if is_main:
                        files.append_jsonl(Path(workdirs[i]) / "metrics.jsonl", row)
                        _scalars(writers[i], row, done)
                bar.set_postfix(loss=f"{rows[0]['loss']:.3f}", lr=f"{rows[0]['lr']:.2e}",
                                img_s=f"{speed:.1f}")
            if done % tc.eval_every == 0 or last:
                summaries, _ = evaluate_lib.evaluate_group(
                    engine, state, base, "val", r.class_names, num_seeds=len(configs),
                    num_images=base.eval.num_images)
                for i, summary in enumerate(summaries):
                    last_val[i] = float(summary["miou"])
                    best[i] = max(best[i], last_val[i])
                    if is_main:
                        files.append_jsonl(Path(workdirs[i]) / "metrics.jsonl",
                                           {"step": done, "val_miou": last_val[i]})
                        _scalars(writers[i], {"val_miou": last_val[i]}, done)
                bar.write(f"step {done}: val mIoU "
                          + " ".join(f"{100 * v:.2f}%" for v in last_val if v is not None))
            if done % tc.checkpoint_every == 0 or last:
                _guard(finite, done, workdirs)
                host_state = engine.get_state(state)
                for i, (ck, loader) in enumerate(zip(ckpts, loaders, strict=True)):
                    ck.save(done, seeds_lib.unstack_tree(host_state, i) if vmapped else host_state,
                            loader_state=loader.get_state(),
                            metrics={"miou": last_val[i] if last_val[i] is not None else -1.0,
                                     "best_miou": best[i]})
            bar.update(1)
    finally:
        bar.close()
        for ck in ckpts:
            ck.wait()
        for w in writers:
            if w is not None:
                w.close()

    results, examples = evaluate_lib.evaluate_group(
        engine, state, base, base.eval.split, r.class_names, num_seeds=len(configs),
        num_images=base.eval.num_images, num_vis=base.eval.num_vis)
    for result, vis, w in zip(results, examples, workdirs, strict=True):
        result.update(step=int(tc.steps), checkpoint="last")
        if is_main:
            _write_pictures(Path(w), result, vis, r.class_table)
            files.write_json_atomic(Path(w) / "eval.json", result)
            print(f"final {base.eval.split} mIoU {100 * result['miou']:.2f}% "
                  f"→ {Path(w) / 'eval.json'}")
    for ck in ckpts:
        ck.close()
    return results


def _guard(finite: jax.Array, step: int, workdirs: Sequence[Path]) -> None:
    if not bool(jax.device_get(finite)):
        where = ", ".join(str(Path(w) / "checkpoints") for w in workdirs)
        raise TrainingDiverged(
            f"loss or gradients became NaN/inf at or before step {step}; stopped without saving, "
            f"the last good checkpoint in {where} is kept (try a lower train.lr)")


def _tensorboard(workdir: Path) -> Any:
    try:
        from tensorboardX import SummaryWriter
    except ImportError:  # pragma: no cover - tensorboardX is a dependency
        return None
    return SummaryWriter(str(workdir / "tb"))


def _scalars(writer: Any, row: dict, step: int) -> None:
    if writer is None:
        return
    for key, value in row.items():
        if key != "step" and value is not None:
            writer.add_scalar(key, value, step)
    writer.flush()


def _write_pictures(workdir: Path, result: dict, examples: list, table: Any) -> None:
    plots = workdir / "plots"
    viz.plot_training_curves(workdir / "metrics.jsonl", plots / "training_curves.png")
    viz.plot_class_iou(result["iou"], plots / "class_iou.png", colors=table.colors,
                       title=f"{result['split']} IoU per class (mIoU {100 * result['miou']:.1f}%)")
    if examples:
        viz.plot_prediction_grid([e[0] for e in examples], [e[1] for e in examples],
                                 [e[2] for e in examples], table.colors,
                                 plots / "predictions.png")


def load_run(workdir: str | Path, *, checkpoint: str = "best",
             overrides: Sequence[str] = ()) -> Run:
    """Rebuild a run from its workdir (config.json) and restore ``best``, ``last`` or a step."""
    workdir = Path(workdir)
    path = workdir / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: is {workdir} a training workdir?")
    config = config_lib.apply_overrides(config_lib.from_json(path.read_text()), list(overrides))
    # The checkpoint holds every weight: no need for (or dependence on) the pretrained file, and
    # the restore target needs only shapes (no compiled initialisation).
    r = build_run(config, abstract=True)
    r.config = config
    which: Any = int(checkpoint) if str(checkpoint).isdigit() else checkpoint
    state, _, _ = checkpoint_lib.Checkpointer(workdir / "checkpoints").restore(which, r.state)
    r.state = r.engine.put_state(state)
    return r


def parse_args(argv: Sequence[str]) -> tuple[ml_collections.ConfigDict, Path]:
    """``--config FILE``, ``--config.a.b=v`` (or ``--config.a.b v``), ``--workdir DIR``."""
    config_path: str | None = None
    workdir: str | None = None
    overrides: list[str] = []
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        if arg in ("-h", "--help"):
            print(__doc__)
            raise SystemExit(0)
        key, eq, value = arg.partition("=")
        needs_value = not eq
        if needs_value and i + 1 < len(args):
            value = args[i + 1]
        if key == "--config":
            config_path, i = value, i + (2 if needs_value else 1)
        elif key == "--workdir":
            workdir, i = value, i + (2 if needs_value else 1)
        elif key.startswith("--config."):
            if needs_value and i + 1 >= len(args):
                raise SystemExit(f"{key} needs a value")
            overrides.append(f"{key[len('--config.'):]}={value}")
            i += 2 if needs_value else 1
        else:
            raise SystemExit(f"unknown argument '{arg}' (see --help)")
    config = (config_lib.load_config_file(config_path) if config_path
              else config_lib.base_config())
    try:
        config_lib.check_keys(config)
        config = config_lib.apply_overrides(config, overrides)
    except KeyError as e:
        raise SystemExit(f"error: {e.args[0]}") from None
    if workdir is None:
        name = Path(config_path).stem if config_path else "default"
        workdir = str(Path("workdirs") / name)
    return config, Path(workdir)


def main(argv: Sequence[str] | None = None) -> int:
    config, workdir = parse_args(sys.argv[1:] if argv is None else argv)
    parallel.initialize_distributed()
    try:
        result = run(config, workdir)
    except (TrainingDiverged, data_lib.DatasetError, checkpoint_lib.CheckpointError,
            FileNotFoundError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"workdir": str(workdir), "miou": result["miou"],
                      "num_images": result["num_images"]}))
    return 0


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    sys.exit(main())
