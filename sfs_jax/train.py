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
from sfs_jax import step as step_lib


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


def build_run(config: ml_collections.ConfigDict, *, seed: int | None = None) -> Run:
    """Model, optimiser, compiled steps and a freshly initialised (possibly pretrained) state."""
    config_lib.check_keys(config)
    table = data_lib.class_table(config.data)
    num_classes = len(table)
    axis_name = parallel.batch_norm_axis(config.parallel)
    model = models.create_from_config(config.model, num_classes, axis_name=axis_name,
                                      dtype=compute_dtype(config.train))
    seed = config.seed if seed is None else seed
    crop = tuple(config.data.crop)
    tx = optim.make_optimizer(config.train)
    state = step_lib.create_train_state(jax.random.key(seed), model, tx, (1, crop[0], crop[1], 3))
    optim.make_optimizer(config.train, state.params)  # checks head_lr_mult against the tree
    if config.model.pretrained:
        state = state.replace(**models.apply_pretrained(
            {"params": state.params, "batch_stats": state.batch_stats}, config.model))
    engine = parallel.create_engine(config.parallel, model=model, tx=tx, train_config=config.train,
                                    num_classes=num_classes)
    return Run(config=config, model=model, tx=tx, engine=engine, state=engine.put_state(state),
               class_table=table)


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


def run(config: ml_collections.ConfigDict, workdir: str | Path) -> dict:
    """Train (or resume) the run of ``config`` in ``workdir``; return the final evaluation."""
    config_lib.check_keys(config)
    workdir = Path(workdir)
    is_main = jax.process_index() == 0
    tc = config.train
    ckpt = checkpoint_lib.Checkpointer(workdir / "checkpoints", keep=tc.keep)
    if is_main:
        if ckpt.latest_step() is not None:
            _check_resume_config(workdir, config)
        files.write_text_atomic(workdir / "config.json", config_lib.to_json(config))

    r = build_run(config)
    state = r.state
    loader = data_lib.make_train_loader(config.data, config.seed, num_steps=tc.steps,
                                        process_index=jax.process_index(),
                                        process_count=jax.process_count())
    start_step = 0
    best_miou = -1.0
    if ckpt.latest_step() is not None:
        state, loader_state, meta = ckpt.restore("last", state)
        state = r.engine.put_state(state)
        loader.set_state(loader_state)
        start_step = int(jax.device_get(state.step))
        best_miou = float((meta or {}).get("best_miou", -1.0))
        if is_main:
            files.truncate_jsonl(workdir / "metrics.jsonl", start_step)
            print(f"resuming {workdir} from step {start_step}")

    writer = _tensorboard(workdir) if is_main else None
    step_rng = jax.random.fold_in(jax.random.key(config.seed), 1)
    finite = jnp.array(True)
    last_val: float | None = None
    bar = tqdm(total=tc.steps, initial=start_step, desc="train", unit="step",
               disable=not (tc.progress and is_main), dynamic_ncols=True)
    iterator = iter(loader)
    tick, tick_step = time.perf_counter(), start_step
    try:
        for step in range(start_step, tc.steps):
            batch = next(iterator)
            state, m = r.engine.train_step(state, r.engine.put_batch(batch),
                                           jax.random.fold_in(step_rng, step))
            finite = finite & jnp.isfinite(m["loss"]) & jnp.isfinite(m["grad_norm"])
            done = step + 1
            last = done == tc.steps
            if done % tc.log_every == 0 or last:
                row = {k: float(v) for k, v in jax.device_get(m).items()}
                _guard(finite, done, workdir)
                now = time.perf_counter()
                row.update(step=done, images_per_s=(done - tick_step) * config.data.batch_size
                           / max(now - tick, 1e-9))
                tick, tick_step = now, done
                if is_main:
                    files.append_jsonl(workdir / "metrics.jsonl", row)
                    _scalars(writer, row, done)
                bar.set_postfix(loss=f"{row['loss']:.3f}", lr=f"{row['lr']:.2e}",
                                img_s=f"{row['images_per_s']:.1f}")
            if done % tc.eval_every == 0 or last:
                summary, _ = evaluate_lib.evaluate_split(
                    r.engine, state, config, "val", r.class_names,
                    num_images=config.eval.num_images)
                last_val = float(summary["miou"])
                best_miou = max(best_miou, last_val)
                if is_main:
                    files.append_jsonl(workdir / "metrics.jsonl",
                                       {"step": done, "val_miou": last_val})
                    _scalars(writer, {"val_miou": last_val}, done)
                bar.write(f"step {done}: val mIoU {100 * last_val:.2f}%")
            if done % tc.checkpoint_every == 0 or last:
                _guard(finite, done, workdir)
                ckpt.save(done, r.engine.get_state(state), loader_state=loader.get_state(),
                          metrics={"miou": last_val if last_val is not None else -1.0,
                                   "best_miou": best_miou})
            bar.update(1)
    finally:
        bar.close()
        ckpt.wait()
        if writer is not None:
            writer.close()

    result, examples = evaluate_lib.evaluate_split(
        r.engine, state, config, config.eval.split, r.class_names,
        num_images=config.eval.num_images, num_vis=config.eval.num_vis)
    result.update(step=int(tc.steps), checkpoint="last")
    if is_main:
        _write_pictures(workdir, result, examples, r.class_table)
        files.write_json_atomic(workdir / "eval.json", result)
        print(f"final {config.eval.split} mIoU {100 * result['miou']:.2f}% "
              f"→ {workdir / 'eval.json'}")
    ckpt.close()
    return result


def _guard(finite: jax.Array, step: int, workdir: Path) -> None:
    if not bool(jax.device_get(finite)):
        raise TrainingDiverged(
            f"loss or gradients became NaN/inf at or before step {step}; stopped without saving, "
            f"the last good checkpoint in {workdir / 'checkpoints'} is kept (try a lower train.lr)")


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
    r = build_run(config)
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
