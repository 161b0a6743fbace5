"""The emitted Slurm scripts run the way Slurm runs them: from another folder, with
``SLURM_ARRAY_TASK_ID`` set and ``sbatch`` / ``srun`` / ``scontrol`` stubbed on PATH; paths with
spaces; a run stopped at the sweep's time limit requeues its task and resumes."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from sfs_jax.studies import slurm, sweep_cli

REPO = Path(__file__).resolve().parents[1]
WORKER = Path(__file__).with_name("_slurm_worker.py")
SWEEP = '''
from sfs_jax.config import base_config


def get_sweep():
    return {"name": "tiny", "base": base_config(), "grid": {"model.name": ["bisenet"]},
            "seeds": [0, 1]}
'''
LOG = r'printf "%s\t" "$(basename "$0")" "$PWD" "$@" >> "$STUB_LOG"; echo >> "$STUB_LOG"'
STUBS = {  # each logs "NAME<tab>PWD<tab>ARG<tab>…" to $STUB_LOG
    "sbatch": f'{LOG}\n[ -f "${{@: -1}}" ] || {{ echo "no such script: ${{@: -1}}" >&2; exit 1; }}'
              '\necho "4242;cluster"',
    "scontrol": LOG,
    "srun": f'{LOG}\nwhile [ "${{1#--}}" != "$1" ]; do shift; done\nexec "$@"',
}


@pytest.fixture
def cluster(tmp_path):
    """Stub commands on PATH, a fake interpreter for the jobs and a folder to start them from."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, body in STUBS.items():
        (bin_dir / name).write_text(f"#!/bin/bash\n{body}\n")
        (bin_dir / name).chmod(0o755)
    fake_python = bin_dir / "python"  # called as `python -m sfs_jax.sweep ARGS`
    fake_python.write_text(f"#!/bin/bash\nshift 2\nexec {shlex.quote(sys.executable)} "
                           f"{shlex.quote(str(WORKER))} \"$@\"\n")
    fake_python.chmod(0o755)
    log = tmp_path / "stub.log"
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "STUB_LOG": str(log),
           "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    for key in ("SLURM_JOB_ID", "SLURM_ARRAY_TASK_ID"):
        env.pop(key, None)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    return {"env": env, "log": log, "python": str(fake_python), "elsewhere": elsewhere}


def emit_readme_example(project: Path, cluster, monkeypatch, capsys, *extra: str) -> Path:
    """The README's command, relative paths and all, run from ``project``; the scripts' folder."""
    (project / "experiments").mkdir(parents=True)
    (project / "experiments" / "tiny_sweep.py").write_text(SWEEP)
    monkeypatch.chdir(project)
    assert sweep_cli.main(["experiments/tiny_sweep.py", "--workdir", "runs/tiny",
                           "--emit-slurm", "runs/tiny/slurm", "--archive", "results/tiny",
                           "--slurm-python", cluster["python"], *extra]) == 0
    assert "array of 2 tasks" in capsys.readouterr().out
    return project / "runs" / "tiny" / "slurm"


def bash(script: Path, cluster, cwd: Path, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(script)], cwd=cwd, env={**cluster["env"], **env},
                          capture_output=True, text=True, timeout=120)


def stub_calls(cluster, name: str) -> list[list[str]]:
    """The arguments of every call of the stub ``name``."""
    lines = cluster["log"].read_text().splitlines() if cluster["log"].exists() else []
    return [line.split("\t")[2:-1] for line in lines if line.startswith(f"{name}\t")]


@pytest.mark.parametrize("folder", ["project", "my project"])
def test_emitted_scripts_run_from_another_folder(folder, tmp_path, cluster, monkeypatch, capsys):
    project = tmp_path / folder
    scripts = emit_readme_example(project, cluster, monkeypatch, capsys)
    train = (scripts / "train.sbatch").read_text()
    assert f'#SBATCH --output="{scripts}/train_%A_%a.out"' in train
    assert f'#SBATCH --chdir="{project}"' in train
    assert "#SBATCH --signal=USR1@120" in train and "#SBATCH --requeue" in train
    assert shlex.quote(str(project / "experiments" / "tiny_sweep.py")) in train
    assert f"--archive {shlex.quote(str(project / 'results' / 'tiny'))}" in train

    monkeypatch.chdir(tmp_path)
    submitted = bash(scripts / "submit.sh", cluster, cluster["elsewhere"])
    assert submitted.returncode == 0, submitted.stderr
    first, second = stub_calls(cluster, "sbatch")
    assert first == ["--parsable", str(scripts / "train.sbatch")]
    assert second == ["--dependency=afterany:4242", str(scripts / "aggregate.sbatch")]

    for task in ("0", "1"):  # a task starts in a folder of Slurm's choosing
        ran = bash(scripts / "train.sbatch", cluster, cluster["elsewhere"],
                   SLURM_ARRAY_TASK_ID=task)
        assert ran.returncode == 0, ran.stdout + ran.stderr
    done = sorted(p.relative_to(project) for p in project.glob("runs/tiny/*/seed=*/eval.json"))
    assert [str(p) for p in done] == [f"runs/tiny/model.name=bisenet/seed={s}/eval.json"
                                      for s in (0, 1)]
    assert len(list(project.glob("results/tiny/*/seed=*/eval.json"))) == 2
    summary = bash(scripts / "aggregate.sbatch", cluster, cluster["elsewhere"])
    assert summary.returncode == 0, summary.stderr
    assert (project / "runs" / "tiny" / "summary.md").is_file()
    assert (project / "results" / "tiny" / "summary.md").is_file()


def test_a_run_stopped_at_the_time_limit_requeues_its_task_and_resumes(
        tmp_path, cluster, monkeypatch, capsys):
    scripts = emit_readme_example(tmp_path / "project", cluster, monkeypatch, capsys,
                                  "--time-limit", "50", "--slurm-time", "01:00:00")
    assert "--time-limit 50" in (scripts / "train.sbatch").read_text()
    run = tmp_path / "project" / "runs" / "tiny" / "model.name=bisenet" / "seed=0"
    task = {"SLURM_ARRAY_TASK_ID": "0", "SLURM_JOB_ID": "77", "FAKE_STOP_ONCE": "1"}
    first = bash(scripts / "train.sbatch", cluster, cluster["elsewhere"], **task)
    assert first.returncode == 0, first.stdout + first.stderr
    assert "requeueing task 77" in first.stdout
    assert stub_calls(cluster, "scontrol") == [["requeue", "77"]]
    assert stub_calls(cluster, "srun")  # under Slurm the sweep runs as a job step
    assert not (run / "eval.json").exists()
    assert json.loads((run / "run.json").read_text())["state"] == "stopped"
    assert json.loads((run / "config.json").read_text())["train"]["max_minutes"] == 50

    again = bash(scripts / "train.sbatch", cluster, cluster["elsewhere"], **task)  # requeued
    assert again.returncode == 0, again.stdout + again.stderr
    assert json.loads((run / "eval.json").read_text())["attempts"] == 2
    assert len(stub_calls(cluster, "scontrol")) == 1  # finished: not requeued again


def test_time_limit_must_fit_in_the_task_time(tmp_path, monkeypatch, capsys):
    (tmp_path / "s.py").write_text(SWEEP)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit):
        sweep_cli.main(["s.py", "--emit-slurm", "slurm", "--time-limit", "59",
                        "--slurm-time", "60"])
    assert "--time-limit 59 leaves no time" in capsys.readouterr().err
    assert not (tmp_path / "slurm").exists()


def test_slurm_times_read_in_minutes():
    assert slurm.time_minutes("24:00:00") == 1440
    assert slurm.time_minutes("90") == 90 and slurm.time_minutes("90:30") == 90.5
    assert slurm.time_minutes("1-12") == 2160 and slurm.time_minutes("1-00:30") == 1470
    with pytest.raises(ValueError, match="--slurm-time"):
        slurm.time_minutes("1:2:3:4")
