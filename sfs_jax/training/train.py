"""Training: ``python -m sfs_jax.train [--config FILE] [--config.key=value …] [--workdir DIR]``.

With no argument it trains the built-in default (BiSeNet + DCRM on synthetic SFS scenes), which
finishes in a few minutes on a 2-core CPU. A workdir holding a checkpoint is resumed: same
loader position, same per-step randomness, hence the same final parameters as an uninterrupted run.

What a workdir holds: ``config.json``, ``metrics.jsonl`` (one JSON object per logged step), ``tb/``
(TensorBoard events), ``checkpoints/``, ``eval.json`` and ``plots/`` (curves, predictions,
per-class IoU).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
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
from sfs_jax import cli, evaluation, files, parallel, schedule, viz, workdir_config, workdir_lock
from sfs_jax import config as config_lib
from sfs_jax import data as data_lib
from sfs_jax import run as run_lib
from sfs_jax import seeds as seeds_lib
from sfs_jax.training import progress, signals, writers
from sfs_jax.training.signals import EXIT_STOPPED, TrainingStopped  # noqa: F401 (API)

clock = time.perf_counter  # what train_seconds is measured with (a test may stop it)


class TrainingDiverged(RuntimeError):
    """The loss or the gradients stopped being finite; the run stopped without saving."""


def run(config: ml_collections.ConfigDict, workdir: str | Path) -> dict:
    """Train (or resume) the run of ``config`` in ``workdir``; return the final evaluation.

    With ``train.num_seeds = S > 1`` the S seeds train at once (vmapped) into ordinary run folders
    ``workdir/seed=K``; the result then holds every seed's evaluation and their mean mIoU.
    """
    configs = run_lib.seed_configs(config)
    if len(configs) == 1:
        return run_many(configs, [Path(workdir)])[0]
    workdirs = [Path(workdir) / f"seed={c.seed}" for c in configs]
    with workdir_lock.hold(workdir if jax.process_index() == 0 else []):
        _check_seed_group(Path(workdir), [c.seed for c in configs])
        results = run_many(configs, workdirs)
        mious = [r["miou"] for r in results]
        summary = {"miou": float(np.mean(mious)), "miou_std": float(np.std(mious, ddof=1)),
                   "num_images": results[0]["num_images"], "seeds": [c.seed for c in configs],
                   "runs": [str(w) for w in workdirs]}
        if jax.process_index() == 0:
            files.write_json_atomic(Path(workdir) / "seeds.json", summary)
    return summary


def _check_seed_group(workdir: Path, seeds: list[int]) -> None:
    """A seed group's folder holds one group: other seeds' runs there are another experiment."""
    held = sorted(int(p.parent.name.split("=", 1)[1]) for p in workdir.glob("seed=*/config.json")
                  if p.parent.name.split("=", 1)[1].isdigit())
    if held and held != sorted(seeds):
        raise ValueError(f"{workdir} holds the runs of seeds {held}, this group trains seeds "
                         f"{sorted(seeds)} (seed: {held[0]} → {seeds[0]}, train.num_seeds: "
                         f"{len(held)} → {len(seeds)}); use a new --workdir or the same seeds")


@dataclasses.dataclass
class _Group:
    """Runs trained together (one, or several seeds vmapped) and what the loop keeps for them."""

    configs: list[ml_collections.ConfigDict]
    workdirs: list[Path]
    ckpts: list[checkpoint_lib.Checkpointer]
    is_main: bool
    best: list[float]
    last_val: list[float | None]
    val_step: int | None = None  # the step the values in last_val were measured at
    writers: list[Any] = dataclasses.field(default_factory=list)
    loaders: list[Any] = dataclasses.field(default_factory=list)
    # Seconds of training behind the newest state: earlier attempts' (from the checkpoint) plus
    # this one's; None when resumed from a checkpoint that did not record them.
    train_seconds: float | None = 0.0
    attempt_start: float = 0.0  # clock() when this attempt's first step began
    postfix: str = ""  # the progress bar's loss / lr / speed of the last logged step
    split_sizes: dict[str, int | None] = dataclasses.field(default_factory=dict)
    extensions: list[str | None] = dataclasses.field(default_factory=list)  # new this start

    def seconds_trained(self) -> float | None:
        if self.train_seconds is None:
            return None
        return self.train_seconds + clock() - self.attempt_start

    @property
    def base(self) -> ml_collections.ConfigDict:
        return self.configs[0]

    @property
    def vmapped(self) -> bool:
        return len(self.configs) > 1


def _open_group(configs: Sequence[ml_collections.ConfigDict], workdirs: Sequence[Path]) -> _Group:
    """Check everything first (keys, the same experiment as any run already in the workdirs,
    the data the run will read, the seeds' checkpoints agreeing), then write the configs: a
    refused run changes nothing on disk."""
    for c in configs:
        config_lib.check_keys(c)
    base = configs[0]
    if any(config_lib.apply_overrides(c, {"seed": base.seed}).to_dict() != base.to_dict()
           for c in configs[1:]):
        raise ValueError("runs trained together may differ only in 'seed'")
    workdirs = [Path(w) for w in workdirs]
    for c, w in zip(configs, workdirs, strict=True):
        run_lib.check_same_experiment(w, c)
    held = [checkpoint_lib.Checkpointer(w / "checkpoints").all_steps()
            if (w / "checkpoints").is_dir() else [] for w in workdirs]
    if any(held) and not all(held):
        raise checkpoint_lib.CheckpointError(
            "the seeds trained together must all be new or all resume: "
            + ", ".join(f"{w / 'checkpoints'}: {h or 'none'}"
                        for w, h in zip(workdirs, held, strict=True)))
    extended = [run_lib.extend_config(w, c) for c, w in zip(configs, workdirs, strict=True)]
    configs = [c for c, _ in extended]
    base = configs[0]
    schedule.lr_fn(base.train)  # a schedule that cannot run (warm-up past the end) stops here
    sizes = run_lib.preflight(base)
    ckpts = [checkpoint_lib.Checkpointer(w / "checkpoints", keep=base.train.keep)
             for w in workdirs]
    group = _Group(list(configs), workdirs, ckpts, is_main=jax.process_index() == 0,
                   best=[-1.0] * len(configs), last_val=[None] * len(configs),
                   split_sizes=sizes, extensions=[e for _, e in extended])
    if group.is_main:
        for c, w in zip(configs, workdirs, strict=True):
            files.write_text_atomic(w / "config.json", config_lib.to_json(c))
    return group


def _restore(group: _Group, r: run_lib.Run) -> tuple[Any, int]:
    """The state to start from: the checkpoints' (with loader positions) or the fresh one."""
    group.loaders = [data_lib.make_train_loader(c.data, c.seed, num_steps=c.train.steps,
                                                process_index=jax.process_index(),
                                                process_count=jax.process_count())
                     for c in group.configs]
    if not all(ck.latest_step() is not None for ck in group.ckpts):
        if group.is_main:  # rows of an earlier attempt killed before its first checkpoint
            for w in group.workdirs:
                files.truncate_jsonl(w / "metrics.jsonl", 0)
        return r.state, 0
    state, loader_states, metas, start = run_lib.restore_group(group.ckpts, r.engine, r.state,
                                                               group.vmapped)
    for loader, ls in zip(group.loaders, loader_states, strict=True):
        loader.set_state(ls)
    group.best = [float(m.get("best_miou", -1.0)) for m in metas]
    seconds = metas[0].get("train_seconds")
    group.train_seconds = float(seconds) if seconds is not None else None
    if group.is_main:
        for ck in group.ckpts:  # corrupt ones (or one seed's step ahead): written again below
            for later in [s for s in ck.all_steps() if s > start]:
                print(f"checkpoint step {later} set aside to {ck.set_aside(later)}",
                      file=sys.stderr)
        for w in group.workdirs:
            files.truncate_jsonl(w / "metrics.jsonl", start)
        print(f"resuming {', '.join(map(str, group.workdirs))} from step {start}")
    return state, start


class _Speed:
    """Images per second between two logged steps."""

    def __init__(self, step: int) -> None:
        self.time, self.step = time.perf_counter(), step

    def update(self, step: int, images_per_step: int) -> float:
        now = time.perf_counter()
        speed = (step - self.step) * images_per_step / max(now - self.time, 1e-9)
        self.time, self.step = now, step
        return speed


def _record_extensions(group: _Group) -> None:
    """A metrics.jsonl row for an extension made by this start (``train.extend``)."""
    for w, new in zip(group.workdirs, group.extensions, strict=False):
        if new is not None:
            at, before, mode = schedule.parse_extensions({"extensions": (new,)})[0]
            files.append_jsonl(w / "metrics.jsonl", {"step": at, "extend": mode,
                                                      "steps_before": before,
                                                      "steps": int(group.base.train.steps)})
            print(f"extending {w} from step {at}: train.steps {before} → "
                  f"{group.base.train.steps}, schedule '{mode}'")


def _log(group: _Group, metrics: dict, done: int, speed: float, bar: Any) -> None:
    host = jax.device_get(metrics)
    rows = [{k: float(np.asarray(v)[i] if group.vmapped else v) for k, v in host.items()}
            for i in range(len(group.configs))]
    seconds = group.seconds_trained()
    if schedule.is_extended(group.base.train):  # the step logs the un-extended schedule's rate
        lr = float(schedule.lr_fn(group.base.train)(done - 1))
        rows = [dict(row, lr=lr) for row in rows]
    for i, row in enumerate(rows):
        row.update(step=done, images_per_s=speed)
        if seconds is not None:
            row["train_seconds"] = round(seconds, 1)
        if group.is_main:
            files.append_jsonl(group.workdirs[i] / "metrics.jsonl", row)
            writers.scalars(group.writers[i], row, done)
    group.postfix = f"loss={rows[0]['loss']:.3f}, lr={rows[0]['lr']:.2e}, img/s={speed:.1f}"


def _validate(group: _Group, r: run_lib.Run, state: Any, done: int, bar: Any) -> None:
    summaries, _ = evaluation.evaluate_group(
        r.engine, state, group.base, "val", r.class_names, num_seeds=len(group.configs),
        num_images=group.base.eval.num_images)
    for i, summary in enumerate(summaries):
        value = float(summary["miou"])
        group.last_val[i] = value
        group.best[i] = max(group.best[i], value)
    group.val_step = done
    for i, summary in enumerate(summaries):
        value = float(summary["miou"])
        if group.is_main:
            files.append_jsonl(group.workdirs[i] / "metrics.jsonl",
                               {"step": done, "val_miou": value,
                                "val_iou": dict(summary.get("iou", {}))})
            writers.scalars(group.writers[i], {"val_miou": value}, done)
    bar.write(f"step {done}: val mIoU "
              + " ".join(f"{100 * v:.2f}%" for v in group.last_val if v is not None))


def _save(group: _Group, r: run_lib.Run, state: Any, done: int) -> None:
    """Save every seed's checkpoint ``done``. Only a checkpoint validated at its own step carries
    an mIoU (and so competes for "best"): an earlier step's value would let an unevaluated
    checkpoint tie the evaluated one."""
    host_state = r.engine.get_state(state)
    evaluated = group.val_step == done
    for i, (ck, loader) in enumerate(zip(group.ckpts, group.loaders, strict=True)):
        ck.save(done, seeds_lib.unstack_tree(host_state, i) if group.vmapped else host_state,
                loader_state=loader.get_state(),
                metrics={"miou": group.last_val[i] if evaluated else None,
                         "best_miou": group.best[i],
                         "train_seconds": group.seconds_trained()})


def _due(done: int, every: int, last: bool) -> bool:
    return last or done % every == 0


def _train_steps(group: _Group, r: run_lib.Run, state: Any, start: int,
                 stop: signals.StopRequests | None = None) -> Any:
    """Steps ``start … train.steps``, logging, validating and saving on their cadences; a stop
    request (a signal, the time budget) ends them at a step boundary with a checkpoint."""
    tc, engine = group.base.train, r.engine
    stop = stop or signals.StopRequests()
    step_keys = [jax.random.fold_in(jax.random.key(c.seed), 1) for c in group.configs]
    images_per_step = group.base.data.batch_size * len(group.configs)
    finite = jnp.array(True)
    bar = tqdm(total=tc.steps, initial=start, desc="train", unit="step",
               bar_format=progress.BAR_FORMAT,
               disable=not (tc.progress and group.is_main), dynamic_ncols=True)
    iterators = [iter(loader) for loader in group.loaders]
    speed = _Speed(start)
    pace = progress.Pace(start, tc.steps)
    previous_loss = None
    group.attempt_start = clock()
    if start < tc.steps and group.is_main:
        _say(bar, "compiling the training step (the first step takes longer)…")
    try:
        for step in range(start, tc.steps):
            batches = [next(it) for it in iterators]
            keys = [jax.random.fold_in(k, step) for k in step_keys]
            if group.vmapped:
                state, m = engine.train_step(state, engine.put_batches(batches), jnp.stack(keys))
            else:
                state, m = engine.train_step(state, engine.put_batch(batches[0]), keys[0])
            finite = finite & jnp.all(jnp.isfinite(m["loss"]) & jnp.isfinite(m["grad_norm"]))
            done = step + 1
            last = done == tc.steps
            if step == start:  # the compiled step has run: its time is compilation + one step
                jax.block_until_ready(state)
                first = pace.step_done(done)
                if group.is_main:
                    _say(bar, f"compiled and ran the first step in {first:.1f} s")
            else:  # one step stays in flight: the pace counts finished steps, not dispatches
                jax.block_until_ready(previous_loss)
                pace.step_done(done - 1)
            previous_loss = m["loss"]
            if _due(done, tc.log_every, last):
                _log(group, m, done, speed.update(done, images_per_step), bar)
                _guard(finite, done, group)
            if _due(done, tc.eval_every, last):
                _validate(group, r, state, done, bar)
            saved = _due(done, tc.checkpoint_every, last)
            if saved:
                _guard(finite, done, group)
                _save(group, r, state, done)
            bar.update(1)
            bar.set_postfix_str(", ".join(filter(None, [pace.postfix(), group.postfix])))
            why = stop.reason(pace.seconds_per_step() or 0.0)
            if why is not None:
                _stop(group, r, state, done, finite, saved, why, stop)
        group.train_seconds, group.attempt_start = group.seconds_trained(), clock()
    finally:
        bar.close()
        for ck in group.ckpts:
            ck.wait()
    return state


def _say(bar: Any, text: str) -> None:
    """A line above the progress bar (stdout), or plain when the bar is off."""
    if bar.disable:
        print(text, flush=True)
    else:
        bar.write(text)


def _stop(group: _Group, r: run_lib.Run, state: Any, done: int, finite: jax.Array, saved: bool,
          why: str, stop: signals.StopRequests) -> None:
    """Save step ``done`` (unless its checkpoint is already written) and raise TrainingStopped."""
    if not saved:
        _guard(finite, done, group)
        _save(group, r, state, done)
    for ck in group.ckpts:
        ck.wait()
    if stop.signum is None:
        text = (f"stopped at step {done} of {group.base.train.steps}: train.max_minutes="
                f"{group.base.train.max_minutes:g} reached, checkpoint saved; rerun the same "
                "command to continue")
    else:
        text = (f"stopped at step {done}, checkpoint saved; rerun the same command to resume "
                f"({why})")
    raise TrainingStopped(done, stop.signum, text)


def _final_eval(group: _Group, r: run_lib.Run, state: Any) -> list[dict]:
    base = group.base
    results, examples = evaluation.evaluate_group(
        r.engine, state, base, base.eval.split, r.class_names, num_seeds=len(group.configs),
        num_images=base.eval.num_images, num_vis=base.eval.num_vis)
    for result, vis, w in zip(results, examples, group.workdirs, strict=True):
        result.update(step=int(base.train.steps), checkpoint="last",
                      train_seconds=group.train_seconds)
        if group.is_main:
            _write_pictures(w, result, vis, r.class_table)
            evaluation.write_result(w / "eval.json", result)
            print(f"final {base.eval.split} mIoU {100 * result['miou']:.2f}% → {w / 'eval.json'}")
    return results


def run_many(configs: Sequence[ml_collections.ConfigDict], workdirs: Sequence[Path]
             ) -> list[dict]:
    """Train runs that differ only in their seed together (one run: no vmap, any parallel mode).

    Each workdir is locked for the whole run (``workdir_lock``): a second process is refused
    with ``WorkdirLocked`` before it touches anything."""
    with workdir_lock.hold(workdirs if jax.process_index() == 0 else []):
        return _run_locked(configs, workdirs)


def _run_locked(configs: Sequence[ml_collections.ConfigDict], workdirs: Sequence[Path]
                ) -> list[dict]:
    with signals.StopRequests(float(configs[0].train.max_minutes)) as stop:
        return _run_stoppable(configs, workdirs, stop)


def _run_stoppable(configs: Sequence[ml_collections.ConfigDict], workdirs: Sequence[Path],
                   stop: signals.StopRequests) -> list[dict]:
    group = _open_group(configs, workdirs)
    base = group.base
    r = run_lib.build_run(base, seeds=[c.seed for c in configs] if group.vmapped else None)
    state, start = _restore(group, r)
    if group.is_main:
        _record_extensions(group)
        for line in progress.startup_lines(base, group.split_sizes, r.class_names,
                                           r.engine.get_state(state).params, start,
                                           num_seeds=len(configs)):
            print(line, flush=True)
    group.writers = [writers.tensorboard(w, start) for w in group.workdirs] if group.is_main else []
    try:
        state = _train_steps(group, r, state, start, stop)
    except BaseException:
        # what failed first is the error to report
        writers.close(group.writers, group.workdirs, quiet=True)
        raise
    writers.close(group.writers, group.workdirs, quiet=False)
    results = _final_eval(group, r, state)
    for ck in group.ckpts:
        ck.close()
    return results


def _guard(finite: jax.Array, step: int, group: _Group) -> None:
    """Stop on a non-finite loss or gradient, saying what is on disk: the newest checkpoint (a
    resume starts there) or that there is none."""
    if bool(jax.device_get(finite)):
        return
    kept = []
    for ck in group.ckpts:
        last = ck.latest_step()
        kept.append(f"step {last} in {ck.directory}" if last is not None
                    else f"none in {ck.directory}")
    if all(ck.latest_step() is None for ck in group.ckpts):
        where = ", ".join(str(ck.directory) for ck in group.ckpts)
        state = f"no checkpoint was saved ({where} is empty)"
    else:
        state = "the newest checkpoint is " + ", ".join(kept)
    raise TrainingDiverged(
        f"loss or gradients became NaN/inf at or before step {step}; stopped without saving; "
        f"{state}; metrics.jsonl holds the steps logged (try a lower train.lr)")


def _write_pictures(workdir: Path, result: dict, examples: list, table: Any) -> None:
    viz.write_eval_pictures(workdir / "plots", result, examples, table,
                            metrics_path=workdir / "metrics.jsonl")


def parse_args(argv: Sequence[str]) -> tuple[ml_collections.ConfigDict, Path]:
    """``--config FILE`` (Python or JSON), ``--config.a.b=v`` (or ``--config.a.b v``),
    ``--workdir DIR``. Without ``--config`` a workdir that holds a run is resumed from its own
    ``config.json`` (overrides apply on top of it and are checked like any resume)."""
    config_args, rest = cli.split_config_args(argv)
    p = argparse.ArgumentParser(prog="python -m sfs_jax.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", help="run folder (default: workdirs/<config file name>); "
                                     "without --config, a run already there is resumed")
    args = p.parse_args(rest)
    has_file = any(a.split("=", 1)[0] == "--config" for a in config_args)
    stored = (workdir_config.stored_config_path(args.workdir)
              if args.workdir and not has_file else None)
    default_file = f"{workdir_config.FILE}:{args.workdir}" if stored else None
    config, config_path = cli.load_config(config_args, default_file)
    workdir = args.workdir or str(Path("workdirs") / (Path(config_path.split(":")[0]).stem
                                                       if config_path else "default"))
    return config, Path(workdir)


@files.one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    try:
        config, workdir = parse_args(sys.argv[1:] if argv is None else argv)
        parallel.initialize_distributed()
        result = run(config, workdir)
    except TrainingStopped as e:
        print(e, file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:  # before the stop handlers are in place, or after training
        print("interrupted", file=sys.stderr)
        return signals.exit_code(signal.SIGINT)
    except (TrainingDiverged, data_lib.DatasetError, checkpoint_lib.CheckpointError,
            workdir_lock.WorkdirLocked, FileNotFoundError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"workdir": str(workdir), "miou": result["miou"],
                      "num_images": result["num_images"]}))
    return 0


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    sys.exit(main())
