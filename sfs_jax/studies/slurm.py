"""SLURM job arrays for a sweep: one array task per run (``--index $SLURM_ARRAY_TASK_ID``), then
the aggregation as a job that waits for the whole array (``--dependency=afterany``).

``python -m sfs_jax.sweep FILE --workdir DIR --emit-slurm DIR/slurm`` writes ``train.sbatch``,
``aggregate.sbatch`` and ``submit.sh``; ``bash DIR/slurm/submit.sh`` submits both. A task that is
requeued or resubmitted resumes its run from the checkpoint, like any sweep run.
"""

from __future__ import annotations

import dataclasses
import shlex
from collections.abc import Sequence
from pathlib import Path

from sfs_jax import files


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


def _header(name: str, log: Path, opts: SlurmOptions, *, gpus: int, cpus: int, mem: str,
            time: str) -> list[str]:
    lines = ["#!/bin/bash", f"#SBATCH --job-name={name}", f"#SBATCH --output={log}",
             f"#SBATCH --cpus-per-task={cpus}", f"#SBATCH --mem={mem}", f"#SBATCH --time={time}"]
    if gpus:
        lines.append(f"#SBATCH --gres=gpu:{gpus}")
    if opts.partition:
        lines.append(f"#SBATCH --partition={opts.partition}")
    if opts.account:
        lines.append(f"#SBATCH --account={opts.account}")
    return lines


def emit(out_dir: str | Path, *, sweep_file: str, sweep_dir: str | Path, sweep_name: str,
         num_runs: int, extra_args: Sequence[str] = (), opts: SlurmOptions = SlurmOptions()
         ) -> dict[str, Path]:
    """Write the array script, the aggregation script and ``submit.sh``; returns their paths.

    ``extra_args`` (``--set k=v``, ``--base FILE``, ``--only TEXT``, ``--eval-split test``) are
    passed to every task, so each task's ``--index`` counts in the same listing as ``--dry-run``.
    """
    if num_runs < 1:
        raise ValueError("the sweep selects no run")
    out_dir, sweep_dir = Path(out_dir), Path(sweep_dir)
    common = [opts.python, "-m", "sfs_jax.sweep", sweep_file, "--workdir", str(sweep_dir),
              *extra_args]
    array = f"0-{num_runs - 1}" + (f"%{opts.max_parallel}" if opts.max_parallel else "")
    setup = [opts.setup] if opts.setup else []
    train = _header(f"{sweep_name}", out_dir / "train_%A_%a.out", opts, gpus=opts.gpus,
                    cpus=opts.cpus, mem=opts.mem, time=opts.time)
    train += [f"#SBATCH --array={array}", "set -euo pipefail", *setup,
              shlex.join([*common, "--index"]) + " \"$SLURM_ARRAY_TASK_ID\" --no-aggregate "
              "--no-progress"]
    agg = _header(f"{sweep_name}-aggregate", out_dir / "aggregate_%j.out", opts, gpus=0, cpus=1,
                  mem="4G", time="00:30:00")
    agg += ["set -euo pipefail", *setup, shlex.join([*common, "--aggregate-only"])]
    paths = {"train": out_dir / "train.sbatch", "aggregate": out_dir / "aggregate.sbatch",
             "submit": out_dir / "submit.sh"}
    submit = ["#!/bin/bash", "# Submit the sweep's array, then its aggregation after every task.",
              "set -euo pipefail", 'cd "$(dirname "$0")"',
              "jid=$(sbatch --parsable train.sbatch)",
              'sbatch --dependency=afterany:"${jid%%;*}" aggregate.sbatch',
              f'echo "submitted array $jid ({num_runs} runs) and its aggregation"']
    files.write_text_atomic(paths["train"], "\n".join(train) + "\n")
    files.write_text_atomic(paths["aggregate"], "\n".join(agg) + "\n")
    files.write_text_atomic(paths["submit"], "\n".join(submit) + "\n")
    paths["submit"].chmod(0o755)
    return paths
