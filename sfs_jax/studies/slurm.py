"""SLURM job arrays for a sweep: one array task per run (``--index $SLURM_ARRAY_TASK_ID``), then
the aggregation as a job that waits for the whole array (``--dependency=afterany``).

``python -m sfs_jax.sweep FILE --workdir DIR --emit-slurm DIR/slurm`` writes ``train.sbatch``,
``aggregate.sbatch`` and ``submit.sh``; ``bash DIR/slurm/submit.sh`` submits both.

A job runs wherever Slurm starts it, so the scripts hold absolute, shell-quoted paths only (the
sweep file, the sweep folder, the archive, the logs) and first change into the folder the scripts
were written from, where relative paths inside configs (``data.root``, ``model.pretrained``) and
the setup line mean what they meant there.

Long runs: Slurm sends ``USR1`` to a job's steps 120 s before its time limit (``--signal``); the
sweep runs as a step (``srun``), stops on it, and the task requeues itself (``--requeue``), as it
does when a run stopped at the sweep's ``--time-limit``; the requeued task resumes the run from
its checkpoint, like any sweep run.
"""

from __future__ import annotations

import dataclasses
import os
import shlex
from collections.abc import Sequence
from pathlib import Path

from sfs_jax import files

#: Exit status of a sweep whose runs stopped before their end (time limit, Slurm's warning
#: signal) and that failed none: run the same command again to resume them.
EXIT_STOPPED = 3
#: Seconds before the time limit at which Slurm signals a task (``--signal=USR1@SECONDS``).
SIGNAL_SECONDS = 120


@dataclasses.dataclass(frozen=True)
class SlurmOptions:
    """Resources of each array task (the aggregation job asks for a CPU only)."""

    partition: str = ""
    gpus: int = 1
    cpus: int = 8
    mem: str = "32G"
    time: str = "24:00:00"
    max_parallel: int = 0  # 0 = no limit (``--array=0-N%M`` otherwise)
    account: str = ""
    python: str = "python"
    setup: str = ""  # e.g. "module load cuda; source venv/bin/activate"


def absolute(path: str | Path) -> str:
    """``path`` made absolute against the current folder (symlinks kept, as the user named it)."""
    return os.path.abspath(os.fspath(path))


def time_minutes(text: str) -> float:
    """A Slurm time (``MM``, ``MM:SS``, ``HH:MM:SS``, ``D-HH``, ``D-HH:MM``, ``D-HH:MM:SS``) in
    minutes; ``ValueError`` naming the option otherwise."""
    days, _, clock = text.strip().rpartition("-")
    try:
        parts = [int(p) for p in clock.split(":")]
        d = int(days) if days else 0
    except ValueError:
        parts, d = [], 0
    if not 1 <= len(parts) <= 3 or min(parts) < 0 or d < 0:
        raise ValueError(f"--slurm-time: cannot read '{text}' as a Slurm time "
                         "(e.g. 24:00:00 or 1-12:00)")
    if days:  # D-HH[:MM[:SS]]
        h, m, s = (parts + [0, 0])[:3]
    elif len(parts) == 3:
        h, m, s = parts
    else:  # MM[:SS]
        h, m, s = 0, parts[0], (parts + [0])[1]
    return d * 1440 + h * 60 + m + s / 60


def _quote(path: str | Path) -> str:
    """A ``#SBATCH`` path in double quotes (sbatch strips them; spaces survive)."""
    text = str(path)
    if '"' in text:
        raise ValueError(f"a path for an #SBATCH line cannot hold '\"': {text}")
    return f'"{text}"'


def _header(name: str, log: Path, launch_dir: Path, opts: SlurmOptions, *, gpus: int, cpus: int,
            mem: str, time: str) -> list[str]:
    lines = ["#!/bin/bash", f"#SBATCH --job-name={name}", f"#SBATCH --output={_quote(log)}",
             f"#SBATCH --chdir={_quote(launch_dir)}",
             f"#SBATCH --cpus-per-task={cpus}", f"#SBATCH --mem={mem}", f"#SBATCH --time={time}"]
    if gpus:
        lines.append(f"#SBATCH --gres=gpu:{gpus}")
    if opts.partition:
        lines.append(f"#SBATCH --partition={opts.partition}")
    if opts.account:
        lines.append(f"#SBATCH --account={opts.account}")
    return lines


def _train_body(command: str, cpus: int) -> list[str]:
    """Run the task's sweep as a job step (so Slurm's warning signal reaches it); requeue the task
    when its run stopped before its end."""
    return [
        "# Under Slurm the sweep runs as a job step: --signal reaches steps, not this shell.",
        "launch=()",
        'if [ -n "${SLURM_JOB_ID:-}" ] && command -v srun >/dev/null; then',
        f"  launch=(srun --ntasks=1 --cpus-per-task={cpus})",
        "fi",
        "status=0",
        '${launch[@]+"${launch[@]}"} ' + command + " || status=$?",
        f'if [ "$status" -eq {EXIT_STOPPED} ] && [ -n "${{SLURM_JOB_ID:-}}" ]; then',
        '  echo "run stopped before its end: requeueing task $SLURM_JOB_ID to resume it"',
        '  scontrol requeue "$SLURM_JOB_ID"',
        "  exit 0",
        "fi",
        'exit "$status"',
    ]


def emit(out_dir: str | Path, *, sweep_file: str, sweep_dir: str | Path, sweep_name: str,
         num_runs: int, extra_args: Sequence[str] = (), opts: SlurmOptions = SlurmOptions(),
         launch_dir: str | Path | None = None) -> dict[str, Path]:
    """Write the array script, the aggregation script and ``submit.sh``; returns their paths.

    ``extra_args`` (``--set k=v``, ``--base FILE``, ``--only TEXT``, ``--eval-split test``) are
    passed to every task, so each task's ``--index`` counts in the same listing as ``--dry-run``;
    paths among them must already be absolute. ``launch_dir`` (default: the current folder) is
    where every job starts.
    """
    if num_runs < 1:
        raise ValueError("the sweep selects no run")
    out_dir = Path(absolute(out_dir))
    launch = Path(absolute(launch_dir if launch_dir is not None else Path.cwd()))
    common = [opts.python, "-m", "sfs_jax.sweep", absolute(sweep_file),
              "--workdir", absolute(sweep_dir), *extra_args]
    array = f"0-{num_runs - 1}" + (f"%{opts.max_parallel}" if opts.max_parallel else "")
    start = ["set -euo pipefail", f"cd {shlex.quote(str(launch))}",
             *([opts.setup] if opts.setup else [])]
    train = _header(sweep_name, out_dir / "train_%A_%a.out", launch, opts, gpus=opts.gpus,
                    cpus=opts.cpus, mem=opts.mem, time=opts.time)
    train += [f"#SBATCH --array={array}", f"#SBATCH --signal=USR1@{SIGNAL_SECONDS}",
              "#SBATCH --requeue", *start,
              *_train_body(shlex.join([*common, "--index"]) + ' "$SLURM_ARRAY_TASK_ID" '
                           "--no-aggregate --no-progress", opts.cpus)]
    agg = _header(f"{sweep_name}-aggregate", out_dir / "aggregate_%j.out", launch, opts, gpus=0,
                  cpus=1, mem="4G", time="00:30:00")
    agg += [*start, shlex.join([*common, "--aggregate-only"])]
    paths = {"train": out_dir / "train.sbatch", "aggregate": out_dir / "aggregate.sbatch",
             "submit": out_dir / "submit.sh"}
    submit = ["#!/bin/bash", "# Submit the sweep's array, then its aggregation after every task.",
              "set -euo pipefail",
              f"jid=$(sbatch --parsable {shlex.quote(str(paths['train']))})",
              'sbatch --dependency=afterany:"${jid%%;*}" '
              + shlex.quote(str(paths["aggregate"])),
              f'echo "submitted array $jid ({num_runs} runs) and its aggregation"']
    files.write_text_atomic(paths["train"], "\n".join(train) + "\n")
    files.write_text_atomic(paths["aggregate"], "\n".join(agg) + "\n")
    files.write_text_atomic(paths["submit"], "\n".join(submit) + "\n")
    paths["submit"].chmod(0o755)
    return paths
