"""Sweeps: ``python -m sfs_jax.sweep experiments/NAME.py [--workdir DIR] [--set key=value …]``;
the sweep file format is in :mod:`sfs_jax.studies.spec`."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

from sfs_jax import files
from sfs_jax.studies import aggregate as aggregate_lib
from sfs_jax.studies import archive, slurm
from sfs_jax.studies import spec as spec_lib
from sfs_jax.studies.naming import safe_name
from sfs_jax.studies.runner import (
    FINISHED,
    RunFn,
    StopRequested,
    run_sweep,
    stop_for_signal,
    use_compilation_cache,
)
from sfs_jax.studies.spec import SweepError, load_sweep


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.sweep",
                                description=spec_lib.__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep_file", help="experiments/NAME.py defining get_sweep()")
    p.add_argument("--workdir", help="sweep folder (default: workdirs/sweeps/<sweep name>)")
    p.add_argument("--set", dest="set", action="append", default=[], metavar="KEY=VALUE",
                   help="override applied to every run (repeatable), e.g. train.steps=200")
    p.add_argument("--base", help="use this config file as the base instead of the sweep's")
    p.add_argument("--only", help="run only the runs whose name contains this text")
    p.add_argument("--dry-run", action="store_true", help="validate and list the runs, train none")
    p.add_argument("--aggregate-only", action="store_true", help="only rewrite the summaries")
    p.add_argument("--subprocess", action="store_true",
                   help="train each run in a fresh `python -m sfs_jax.train` process")
    p.add_argument("--no-progress", action="store_true", help="no progress bar over the runs")
    p.add_argument("--eval-split", dest="eval_splits", action="append", default=[],
                   metavar="SPLIT", help="also evaluate every finished run's best checkpoint on "
                   "SPLIT (e.g. test) into eval_SPLIT.json and summary_SPLIT.* (repeatable)")
    p.add_argument("--archive", metavar="DIR", help="copy each finished run's small files "
                   "(config, evaluations, metrics; no checkpoints) into DIR as it finishes, "
                   "e.g. a results folder under git that outlives the machine")
    p.add_argument("--time-limit", type=float, metavar="MINUTES",
                   help="stop each run cleanly (at a step boundary, with a checkpoint) after "
                   "MINUTES of training (train.max_minutes); the sweep then exits with status "
                   f"{slurm.EXIT_STOPPED} and the next call resumes the run")
    cluster = p.add_argument_group("several machines / workers")
    cluster.add_argument("--index", type=int, metavar="I",
                         help="train only run I of the --dry-run listing (a job-array task id)")
    cluster.add_argument("--shard", type=_shard, metavar="I/N",
                         help="train every N-th run of the listing, starting at run I")
    cluster.add_argument("--no-aggregate", action="store_true",
                         help="leave the summaries to a later --aggregate-only (array tasks)")
    cluster.add_argument("--emit-slurm", metavar="DIR",
                         help="write train.sbatch / aggregate.sbatch / submit.sh for a SLURM job "
                              "array over the listing (one task per run) and exit")
    for opt, default, text in (("partition", "", "SLURM partition"),
                               ("gpus", 1, "GPUs per task"), ("cpus", 8, "CPUs per task"),
                               ("mem", "32G", "memory per task"), ("time", "24:00:00",
                                                                    "time limit per task"),
                               ("max-parallel", 0, "tasks running at once (0: no limit)"),
                               ("account", "", "SLURM account"),
                               ("python", sys.executable, "Python interpreter of the jobs"),
                               ("setup", "", "shell line run first in every job")):
        cluster.add_argument(f"--slurm-{opt}", default=default, type=type(default), help=text)
    args = p.parse_args(list(argv))
    if args.index is not None and args.shard is not None:
        p.error("--index and --shard exclude each other")
    if args.time_limit is not None and not args.time_limit > 0:
        p.error(f"--time-limit takes a positive number of minutes, got {args.time_limit}")
    if args.emit_slurm and args.time_limit is not None:
        try:
            task_minutes = slurm.time_minutes(args.slurm_time)
        except ValueError as e:
            p.error(str(e))
        if args.time_limit + slurm.SIGNAL_SECONDS / 60 > task_minutes:
            p.error(f"--time-limit {args.time_limit:g} leaves no time to save and stop inside "
                    f"--slurm-time {args.slurm_time} ({task_minutes:g} minutes); give a "
                    "smaller limit")
    return args


def _shard(text: str) -> tuple[int, int]:
    i, sep, n = text.partition("/")
    if not (sep and i.strip().isdigit() and n.strip().isdigit()):
        raise argparse.ArgumentTypeError(f"--shard takes I/N (e.g. 0/4), got '{text}'")
    return int(i), int(n)


def emit_slurm(args: argparse.Namespace, runs: int, sweep_name: str, sweep_dir: Path) -> int:
    """Write the job scripts; every path in them absolute (a job starts in another folder)."""
    base = slurm.absolute(args.base) if args.base and Path(args.base).is_file() else args.base
    extra = [a for k, v in (("--base", base), ("--only", args.only)) if v for a in (k, v)]
    extra += [a for item in args.set for a in ("--set", item)]
    extra += [a for split in args.eval_splits for a in ("--eval-split", split)]
    extra += ["--archive", slurm.absolute(args.archive)] if args.archive else []
    extra += ["--time-limit", f"{args.time_limit:g}"] if args.time_limit is not None else []
    opts = slurm.SlurmOptions(partition=args.slurm_partition, gpus=args.slurm_gpus,
                              cpus=args.slurm_cpus, mem=args.slurm_mem, time=args.slurm_time,
                              max_parallel=args.slurm_max_parallel, account=args.slurm_account,
                              python=args.slurm_python, setup=args.slurm_setup)
    paths = slurm.emit(args.emit_slurm, sweep_file=args.sweep_file, sweep_dir=sweep_dir,
                       sweep_name=safe_name(sweep_name), num_runs=runs, extra_args=extra,
                       opts=opts)
    print(f"wrote {paths['train']} (array of {runs} tasks), {paths['aggregate']}; "
          f"submit with: bash {paths['submit']}")
    return 0


def aggregate_only(args: argparse.Namespace, sweep_dir: Path) -> int:
    """Rewrite the summaries; with ``--archive`` (the Slurm aggregation job) archive the
    finished runs first and summarise the archive too."""
    folders = [sweep_dir]
    if args.archive:
        archive.archive(sweep_dir, args.archive)
        folders.append(Path(args.archive))
    for folder in folders:
        for split in (None, *args.eval_splits):
            aggregate_lib.aggregate(folder, split=split)
            print(f"wrote {folder / (f'summary_{split}.md' if split else 'summary.md')}")
    return 0


@contextlib.contextmanager
def _stop_on_warning_signal() -> Iterator[None]:
    """While training, Slurm's ``--signal=USR1@…`` (the time limit is near) stops the sweep like
    Ctrl-C, the run in progress left resumable; main() then exits with
    :data:`slurm.EXIT_STOPPED`. The previous handler comes back afterwards."""
    def stop(signum: int, frame: object) -> None:
        raise stop_for_signal(signum)

    try:
        previous = signal.signal(signal.SIGUSR1, stop)
    except (AttributeError, ValueError):  # no SIGUSR1 here, or not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGUSR1, previous)


@files.one_line_errors
def main(argv: Sequence[str] | None = None, run_fn: RunFn | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        return _main(args, run_fn)
    except StopRequested as e:
        print(f"sweep stopped ({e}); the run in progress resumes on the next call",
              file=sys.stderr)
        return e.exit_code


def _main(args: argparse.Namespace, run_fn: RunFn | None) -> int:
    try:
        sweep = load_sweep(args.sweep_file)
        sweep_dir = (Path(args.workdir) if args.workdir
                     else Path("workdirs") / "sweeps" / safe_name(sweep.name))
        if not (args.dry_run or args.aggregate_only or args.emit_slurm):
            use_compilation_cache(sweep_dir)
        if args.aggregate_only:
            return aggregate_only(args, sweep_dir)
        listing_only = args.dry_run or bool(args.emit_slurm)
        with (contextlib.nullcontext() if listing_only else _stop_on_warning_signal()):
            result = run_sweep(sweep, sweep_dir, set_overrides=args.set, only=args.only,
                               run_fn=run_fn, use_subprocess=args.subprocess, base=args.base,
                               dry_run=listing_only, progress=not args.no_progress,
                               eval_splits=args.eval_splits, index=args.index,
                               shard=args.shard, aggregate=not args.no_aggregate,
                               archive_dir=args.archive, time_limit=args.time_limit)
        if args.emit_slurm:
            return emit_slurm(args, len(result.selected), sweep.name, sweep_dir)
    except (SweepError, FileNotFoundError, KeyError, ValueError) as e:
        print(f"error: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    if args.dry_run:
        selected = result.selected
        for i, run in enumerate(selected):
            print(f"[{i:3d}] {result.states[run.name]:8s} {run.name}  "
                  f"{json.dumps(run.overrides)}")
        finished = sum(result.states[r.name] in FINISHED for r in selected)
        print(f"{len(selected)} runs ({finished} "
              f"done) in {sweep_dir}; all {len(result.runs)} configs are valid")
        return 0
    done = sum(s in FINISHED for s in result.states.values())
    print(f"{sweep.name}: {done}/{len(result.runs)} runs done, {len(result.failed)} failed "
          f"this time; summary in {sweep_dir / 'summary.md'}")
    for name in result.stopped:
        print(f"  stopped at the time limit: {name} (the next call resumes it)", file=sys.stderr)
    for name in result.failed:
        print(f"  failed: {name} (see {sweep_dir / name / 'error.json'})", file=sys.stderr)
    for item in result.eval_failed:
        print(f"  evaluation failed: {item}", file=sys.stderr)
    if not result.ok:
        return 1
    return slurm.EXIT_STOPPED if result.stopped else 0


if __name__ == "__main__":
    sys.exit(main())
