"""Running a sweep: validate every run, train the unfinished ones (in this process or in a
subprocess each), record failures, evaluate extra splits, aggregate."""

from __future__ import annotations

import dataclasses
import gc
import os
import signal
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import ml_collections

from sfs_jax import config as config_lib
from sfs_jax import files
from sfs_jax.studies import aggregate as aggregate_lib
from sfs_jax.studies import archive, claim, slurm
from sfs_jax.studies.record import SweepRecord, config_diff, now, run_state
from sfs_jax.studies.spec import (
    RunSpec,
    Sweep,
    SweepError,
    build_configs,
    expand,
    parse_set,
)

RunFn = Callable[[ml_collections.ConfigDict, Path], Any]
#: Run states that count as finished: trained here (``done``) or held by the archive.
FINISHED = ("done", "archived")
#: The config key the sweep's ``--time-limit`` sets in every run: the run stops at a step
#: boundary with a checkpoint once this many minutes of training have passed. A budget of one
#: sweep call, not part of the experiment (one of ``run.NEUTRAL_KEYS``): a later call may resume
#: with another limit or none.
TIME_LIMIT_KEY = "train.max_minutes"


class StopRequested(KeyboardInterrupt):
    """A signal asked the sweep to stop (Slurm's warning that the time limit is near, SIGTERM,
    Ctrl-C): the run in progress is left resumable and the sweep exits with ``exit_code``
    (:data:`slurm.EXIT_STOPPED` for the warning, ``128 + signal`` otherwise)."""

    def __init__(self, message: str, exit_code: int = slurm.EXIT_STOPPED) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def stop_for_signal(signum: int) -> StopRequested:
    """The sweep's stop for a signal the run (or the sweep) received."""
    code = slurm.EXIT_STOPPED if signum == getattr(signal, "SIGUSR1", None) else 128 + signum
    return StopRequested(f"signal {signal.Signals(signum).name}", code)


def _training_stop(e: BaseException) -> tuple[bool, int | None]:
    """Whether ``e`` is the trainer's clean stop (``TrainingStopped``: a checkpoint at a step
    boundary), and its signal (``None``: the time budget)."""
    signals = sys.modules.get("sfs_jax.training.signals")  # not loaded: not raised by it
    kind = getattr(signals, "TrainingStopped", None)
    if kind is None or not isinstance(e, kind):
        return False, None
    return True, getattr(e, "signum", None)


def _default_run_fn() -> RunFn:
    from sfs_jax.training import train  # lazily: jax, data and models load only when training

    return train.run


def _write_config_file(workdir: Path, config: ml_collections.ConfigDict) -> Path:
    """A config file holding the run's resolved config, for ``python -m sfs_jax.train``."""
    text = (
        '"""Written by sfs_jax.sweep: the resolved config of this run."""\n\n'
        "from sfs_jax.config import from_json\n\n"
        f"CONFIG = {config_lib.to_json(config)!r}\n\n\n"
        "def get_config():\n    return from_json(CONFIG)\n"
    )
    return files.write_text_atomic(workdir / "sweep_config.py", text)


def run_in_subprocess(config: ml_collections.ConfigDict, workdir: Path) -> None:
    """Train in a fresh ``python -m sfs_jax.train`` process, its output appended to train.log."""
    path = _write_config_file(workdir, config)
    cmd = [sys.executable, "-m", "sfs_jax.train", "--config", str(path), "--workdir", str(workdir)]
    log_path = workdir / "train.log"
    with open(log_path, "a") as log:
        log.write(f"\n$ {' '.join(cmd)}  # {now()}\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            rc = proc.wait()
        except BaseException:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
            raise
    if rc == slurm.EXIT_STOPPED:  # the time budget: a checkpoint, no eval.json
        return
    if rc - 128 in (int(signal.SIGINT), int(signal.SIGTERM), int(getattr(signal, "SIGUSR1", 0))):
        raise stop_for_signal(rc - 128)  # it stopped on the signal with a checkpoint
    if rc != 0:
        tail = "".join(log_path.read_text().splitlines(keepends=True)[-40:])
        raise RuntimeError(f"python -m sfs_jax.train exited with status {rc}; "
                           f"end of {log_path}:\n{tail}")


@dataclasses.dataclass
class SweepResult:
    sweep_dir: Path
    runs: list[RunSpec]
    states: dict[str, str]  # name → done | failed | skipped-by-filter ...
    ran: list[str]
    failed: list[str]
    eval_failed: list[str] = dataclasses.field(default_factory=list)  # "name: split"
    selected: list[RunSpec] = dataclasses.field(default_factory=list)  # what this worker took
    stopped: list[str] = dataclasses.field(default_factory=list)  # at the time limit: resumable

    @property
    def ok(self) -> bool:
        return not (self.failed or self.eval_failed)


def run_sweep(sweep: Sweep, sweep_dir: str | Path, *,
              set_overrides: Mapping[str, Any] | Iterable[str] = (),
              only: str | None = None, run_fn: RunFn | None = None, use_subprocess: bool = False,
              base: str | Path | None = None, dry_run: bool = False, progress: bool = True,
              aggregate: bool = True, check_values: bool | None = None,
              eval_splits: Sequence[str] = (), index: int | None = None,
              shard: tuple[int, int] | None = None,
              archive_dir: str | Path | None = None,
              time_limit: float | None = None) -> SweepResult:
    """Validate every run, then train the unfinished ones in order (see the module docstring).

    ``run_fn(config, workdir)`` trains one run (default :func:`sfs_jax.training.train.run`); it
    must leave ``eval.json`` in ``workdir``. ``KeyboardInterrupt`` / ``SystemExit`` stop the sweep
    (the run is left resumable); any other exception marks that run failed and the sweep goes on.
    ``check_values`` runs :func:`preflight` on every config first (default: when training for real,
    i.e. without an injected ``run_fn``). Each of ``eval_splits`` (e.g. ``["test"]``) evaluates
    every finished run's best-on-validation checkpoint on that split into ``eval_<split>.json``
    (once: a run that has the file is not re-evaluated), summarised into ``summary_<split>.*``.
    Runs finished earlier are evaluated before the first run trains, a run trained here as soon as
    it finishes, and runs other workers finished meanwhile after the last: a sweep killed at any
    point keeps every evaluation it made. With ``archive_dir`` (:mod:`.archive`) the runs it
    holds count as finished (state ``archived``: not retrained, not re-evaluated), every finished
    run's small files are copied there before the first run trains, each run's as soon as it and
    its extra splits are done, and all of them again after the last, with the archive's own
    summaries; so a sweep whose machine goes away keeps what it finished, and the next machine
    goes on from there. An archive that refuses a copy is reported like a failed evaluation.

    ``only`` / ``index`` / ``shard`` pick runs (:func:`select_runs`). Several workers may run the
    same sweep folder at once: each run is trained only under its claim (:mod:`.claim`); a run
    another live worker holds is skipped, one whose worker died is claimed and resumed.

    ``time_limit`` (minutes) sets :data:`TIME_LIMIT_KEY` in every run's config; it is a budget of
    this call, not part of the experiment. A run that returns without ``eval.json`` under a time
    limit stopped before its end: it is ``stopped`` (neither done nor failed) and the next call
    resumes it.
    """
    sweep_dir = Path(sweep_dir)
    if not isinstance(set_overrides, Mapping):
        set_overrides = parse_set(set_overrides)
    runs, configs = _checked_runs(sweep, set_overrides, base,
                                  check_values if check_values is not None else run_fn is None)
    configs = with_time_limit(configs, time_limit)
    selected = select_runs(runs, only=only, index=index, shard=shard)
    mismatched = [f"{r.name} ({'; '.join(d)})" for r in selected
                  if (d := config_diff(sweep_dir / r.name, configs[r.name]))]
    if mismatched:
        raise SweepError(f"{sweep_dir} holds runs made with a different config: "
                         f"{', '.join(mismatched)}; use another --workdir")
    states = {r.name: run_state(sweep_dir / r.name) for r in runs}
    if archive_dir is not None:  # finished on an earlier machine: neither retrained nor evaluated
        kept = archive.archived_runs(archive_dir)
        states.update({r.name: "archived" for r in runs
                       if r.name in kept and states[r.name] != "done"})
    if dry_run:
        return SweepResult(sweep_dir, runs, states, ran=[], failed=[], selected=selected)

    base_text = str(base if base is not None else
                    sweep.base if not isinstance(sweep.base, ml_collections.ConfigDict)
                    else "<ConfigDict>")
    record = SweepRecord(sweep_dir / "sweep.json", sweep, runs, base_text, set_overrides)
    record.save()
    if run_fn is None:
        run_fn = run_in_subprocess if use_subprocess else _default_run_fn()
    eval_failed = _archive(sweep_dir, archive_dir)
    todo = [r for r in selected if states[r.name] not in FINISHED]
    outcomes: dict[str, list[str]] = {"ran": [], "failed": [], "stopped": []}
    evaluated: set[str] = set()  # runs whose extra splits this worker has tried
    eval_failed += _evaluate_finished(sweep_dir, [r for r in selected if states[r.name] == "done"],
                                      eval_splits, evaluated, progress)
    from tqdm import tqdm

    bar = tqdm(total=len(selected), initial=len(selected) - len(todo), desc=sweep.name,
               unit="run", disable=not progress, dynamic_ncols=True, position=0)
    try:
        for run in todo:
            bar.set_postfix_str(run.name)
            workdir = sweep_dir / run.name
            held = None if run_state(workdir) == "done" else claim.try_claim(workdir)
            if held is None:  # done since the listing, or another live worker trains it
                states[run.name] = run_state(workdir)
            else:
                with held:
                    if run_state(workdir) != "done":  # it may have finished since the listing
                        held.log()
                        error = _train_one(record, run, configs[run.name], workdir, run_fn)
                        kind = "ran" if error is None else "failed" if error else "stopped"
                        outcomes[kind].append(run.name)
                        if error is not None:
                            bar.write(f"run {run.name} failed: {error}" if error else
                                      f"run {run.name} stopped at the time limit; "
                                      "run the sweep again to resume it")
                        else:  # now, so a sweep killed later keeps this run's extra splits
                            eval_failed += evaluate_splits(sweep_dir, run, eval_splits)
                            evaluated.add(run.name)
                            eval_failed += _archive(sweep_dir, archive_dir, [run.name])
                    states[run.name] = run_state(workdir)
            bar.update(1)
    finally:
        bar.close()
    eval_failed += _evaluate_finished(sweep_dir, [r for r in selected if states[r.name] == "done"],
                                      eval_splits, evaluated, progress)
    eval_failed += _archive(sweep_dir, archive_dir)
    if aggregate:
        _aggregate(sweep_dir, eval_splits)
        if archive_dir is not None:
            _aggregate(Path(archive_dir), eval_splits)
    return SweepResult(sweep_dir, runs, states, eval_failed=eval_failed, selected=selected,
                       **outcomes)


def with_time_limit(configs: Mapping[str, ml_collections.ConfigDict], minutes: float | None
                    ) -> dict[str, ml_collections.ConfigDict]:
    """Every config with :data:`TIME_LIMIT_KEY` set to ``minutes`` (unchanged when ``None``)."""
    if minutes is None:
        return dict(configs)
    if not minutes > 0:
        raise SweepError(f"--time-limit must be a positive number of minutes, got {minutes}")
    try:
        return {name: config_lib.apply_overrides(c, {TIME_LIMIT_KEY: float(minutes)})
                for name, c in configs.items()}
    except KeyError:
        raise SweepError(f"--time-limit needs the config key '{TIME_LIMIT_KEY}', which this "
                         "version's config schema (sfs_jax/config.py) lacks") from None


def _time_limited(config: ml_collections.ConfigDict) -> bool:
    section, key = TIME_LIMIT_KEY.split(".")
    return bool(config[section].get(key))


def select_runs(runs: Sequence[RunSpec], *, only: str | None = None, index: int | None = None,
                shard: tuple[int, int] | None = None) -> list[RunSpec]:
    """The runs whose name contains ``only``; of those (the ``--dry-run`` listing) the one at
    position ``index`` (a job-array task id), or every ``N``-th from ``I`` for ``shard=(I, N)``."""
    selected = [r for r in runs if only is None or only in r.name]
    if only is not None and not selected:
        raise SweepError(f"--only '{only}' matches none of the {len(runs)} runs")
    if index is not None:
        if not 0 <= index < len(selected):
            raise SweepError(f"--index {index} is outside the {len(selected)} runs "
                             f"(0..{len(selected) - 1}; see --dry-run)")
        selected = [selected[index]]
    if shard is not None:
        i, n = shard
        if n < 1 or not 0 <= i < n:
            raise SweepError(f"--shard {i}/{n}: need 0 <= I < N")
        selected = selected[i::n]
    return selected


def _checked_runs(sweep: Sweep, set_overrides: Mapping[str, Any], base: str | Path | None,
                  check_values: bool) -> tuple[list[RunSpec], dict[str, Any]]:
    """Every run and its config, all validated before anything trains."""
    runs = expand(sweep, set_overrides)
    try:
        config_lib.apply_overrides(config_lib.base_config(), set_overrides)
    except KeyError as e:
        raise SweepError(f"--set: {e.args[0]}") from None
    configs = build_configs(sweep, runs, base)
    if check_values:
        for run in runs:
            try:
                preflight(configs[run.name])
            except ValueError as e:
                raise SweepError(f"{sweep.source}: run '{run.name}': {e}") from None
    return runs, configs


def _train_one(record: SweepRecord, run: RunSpec, config: ml_collections.ConfigDict,
               workdir: Path, run_fn: RunFn) -> str | None:
    """Train one run and record it; returns the error text of a failed run, ``""`` for a run
    stopped at its time limit (resumable), ``None`` when done. ``KeyboardInterrupt`` /
    ``SystemExit`` are recorded and re-raised (a :class:`StopRequested` as ``stopped``); the
    trainer's stop on a signal becomes a :class:`StopRequested`."""
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "error.json").unlink(missing_ok=True)
    start = time.time()
    record.start(run.name)
    try:
        run_fn(config, workdir)
        if not (workdir / "eval.json").is_file():
            if _time_limited(config):
                record.update(run.name, state="stopped", seconds=round(time.time() - start, 1))
                return ""
            raise RuntimeError(f"the run returned without writing {workdir / 'eval.json'}")
    except (KeyboardInterrupt, SystemExit) as e:
        state = "stopped" if isinstance(e, StopRequested) else "interrupted"
        record.update(run.name, state=state, seconds=round(time.time() - start, 1))
        raise
    except Exception as e:  # noqa: BLE001 - a failed run must not stop the sweep
        stopped, signum = _training_stop(e)
        if stopped:
            record.update(run.name, state="stopped", seconds=round(time.time() - start, 1))
            if signum is not None:  # the job is ending: so is the sweep
                raise stop_for_signal(signum) from None
            return ""
        tb = traceback.format_exc()
        files.write_json_atomic(workdir / "error.json", {
            "run": run.name, "error": f"{type(e).__name__}: {e}", "traceback": tb,
            "time": now()})
        record.update(run.name, state="failed", error=tb, finished=now(),
                      seconds=round(time.time() - start, 1))
        return f"{type(e).__name__}: {e}"
    else:
        record.update(run.name, state="done", finished=now(),
                      seconds=round(time.time() - start, 1))
        return None
    finally:
        _release_memory()


def _archive(sweep_dir: Path, archive_dir: str | Path | None,
             names: Sequence[str] | None = None) -> list[str]:
    """Copy finished runs into ``archive_dir`` (all, or ``names``); what it refused, as lines."""
    if archive_dir is None:
        return []
    try:
        archive.archive(sweep_dir, archive_dir, names=names)
    except (archive.ArchiveError, OSError) as e:
        return [f"archive {archive_dir}: {e}"]
    return []


def _aggregate(sweep_dir: Path, eval_splits: Sequence[str]) -> None:
    for split in (None, *eval_splits):
        try:
            aggregate_lib.aggregate(sweep_dir, split=split)
        except Exception as e:  # noqa: BLE001 - the runs are safe; only the summary is missing
            print(f"warning: aggregation of {sweep_dir} ({split or 'eval.json'}) failed: "
                  f"{type(e).__name__}: {e}", file=sys.stderr)


def _evaluate_finished(sweep_dir: Path, runs: Sequence[RunSpec], splits: Sequence[str],
                       tried: set[str], progress: bool) -> list[str]:
    """The extra splits of finished runs that lack them and that this worker has not tried, each
    run under its claim (a run another worker holds is left to it); returns the failures as
    ``'name: split'`` and adds every run tried to ``tried``."""
    from tqdm import tqdm

    todo = [r for r in runs if r.name not in tried
            and any(not (sweep_dir / r.name / f"eval_{s}.json").is_file() for s in splits)]
    failed = []
    for run in tqdm(todo, desc=f"evaluate {', '.join(splits)}", unit="run",
                    disable=not progress or not todo, dynamic_ncols=True):
        held = claim.try_claim(sweep_dir / run.name)
        if held is None:
            continue
        with held:
            tried.add(run.name)
            failed += evaluate_splits(sweep_dir, run, splits)
    return failed


def evaluate_splits(sweep_dir: Path, run: RunSpec, splits: Sequence[str]) -> list[str]:
    """``eval_<split>.json`` (best checkpoint by validation mIoU) for each split the finished
    ``run`` lacks; returns the failures as ``'name: split'`` (each reported, none stops the
    others)."""
    from sfs_jax.training import evaluate

    failed = []
    workdir = sweep_dir / run.name
    for split in splits:
        out = workdir / f"eval_{split}.json"
        if out.is_file():
            continue
        try:
            evaluate.evaluate_workdir(workdir, split=split, checkpoint="best", out=out,
                                      progress=False)
        except Exception as e:  # noqa: BLE001 - one failed evaluation must not stop the others
            print(f"evaluation of {run.name} on '{split}' failed: {type(e).__name__}: {e}",
                  file=sys.stderr)
            failed.append(f"{run.name}: {split}")
        finally:
            _release_memory()
    return failed


def preflight(config: ml_collections.ConfigDict) -> None:
    """Cheap checks of values a run would otherwise reject only after the runs before it trained:
    the network is registered, the DCRM settings parse, the schedule is valid (warm-up < steps)."""
    from sfs_jax import models, optim

    if config.model.name not in models.MODELS:
        raise ValueError(f"config key 'model.name': unknown model '{config.model.name}' "
                         f"(known: {', '.join(models.model_names())})")
    models.parse_dcrm(config.model.dcrm)
    optim.lr_schedule(config.train)


def _release_memory() -> None:
    """Drop what a finished in-process run left behind (its executables, unreachable buffers)."""
    if "jax" in sys.modules:
        sys.modules["jax"].clear_caches()
    gc.collect()


def use_compilation_cache(sweep_dir: Path) -> str:
    """Turn on JAX's persistent compilation cache (``JAX_COMPILATION_CACHE_DIR`` if set, else
    ``SWEEP_DIR/.jax_cache``): the seeds of a row compile to the same programs, so every run after
    the first of its shape loads them instead of compiling. Subprocess runs inherit it."""
    import jax

    cache = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(sweep_dir / ".jax_cache"))
    jax.config.update("jax_compilation_cache_dir", cache)
    return cache
