"""Sweeps: ``python -m sfs_jax.sweep experiments/NAME.py [--workdir DIR] [--set key=value …]``;
the sweep file format is in :mod:`sfs_jax.studies.spec`."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from sfs_jax import files
from sfs_jax.studies import aggregate as aggregate_lib
from sfs_jax.studies import spec as spec_lib
from sfs_jax.studies.naming import safe_name
from sfs_jax.studies.runner import RunFn, run_sweep, use_compilation_cache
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
    return p.parse_args(list(argv))


@files.one_line_errors
def main(argv: Sequence[str] | None = None, run_fn: RunFn | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        sweep = load_sweep(args.sweep_file)
        sweep_dir = (Path(args.workdir) if args.workdir
                     else Path("workdirs") / "sweeps" / safe_name(sweep.name))
        if not (args.dry_run or args.aggregate_only):
            use_compilation_cache(sweep_dir)
        if args.aggregate_only:
            for split in (None, *args.eval_splits):
                aggregate_lib.aggregate(sweep_dir, split=split)
                print(f"wrote {sweep_dir / (f'summary_{split}.md' if split else 'summary.md')}")
            return 0
        result = run_sweep(sweep, sweep_dir, set_overrides=args.set, only=args.only,
                           run_fn=run_fn, use_subprocess=args.subprocess, base=args.base,
                           dry_run=args.dry_run, progress=not args.no_progress,
                           eval_splits=args.eval_splits)
    except (SweepError, FileNotFoundError, KeyError, ValueError) as e:
        print(f"error: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    if args.dry_run:
        selected = [r for r in result.runs if args.only is None or args.only in r.name]
        for run in selected:
            print(f"{result.states[run.name]:8s} {run.name}  {json.dumps(run.overrides)}")
        print(f"{len(selected)} runs ({sum(result.states[r.name] == 'done' for r in selected)} "
              f"done) in {sweep_dir}; all {len(result.runs)} configs are valid")
        return 0
    done = sum(s == "done" for s in result.states.values())
    print(f"{sweep.name}: {done}/{len(result.runs)} runs done, {len(result.failed)} failed "
          f"this time; summary in {sweep_dir / 'summary.md'}")
    for name in result.failed:
        print(f"  failed: {name} (see {sweep_dir / name / 'error.json'})", file=sys.stderr)
    for item in result.eval_failed:
        print(f"  evaluation failed: {item}", file=sys.stderr)
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main())
