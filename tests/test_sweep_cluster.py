"""Sweeps over several workers: --index / --shard slices, concurrent workers on one folder
(claims: every run trained once), a killed worker's run resumed by the next, SLURM scripts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sfs_jax.studies import claim, sweep_cli

WORKER = Path(__file__).with_name("_sweep_worker.py")
SWEEP = '''
from sfs_jax.config import base_config


def get_sweep():
    return {"name": "cluster", "base": base_config(),
            "grid": {"model.name": ["bisenet", "swiftnet"]}, "seeds": [0, 1, 2],
            "group_by": ["model.name"]}
'''


@pytest.fixture
def sweep_file(tmp_path):
    path = tmp_path / "cluster_sweep.py"
    path.write_text(SWEEP)
    return path


def listing(capsys, *args) -> list[str]:
    assert sweep_cli.main([*map(str, args), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    return [line.split()[3] for line in lines if line.startswith("[")]


def test_index_and_shard_pick_exactly_the_listed_runs(sweep_file, tmp_path, capsys):
    out = tmp_path / "sweep"
    full = listing(capsys, sweep_file, "--workdir", out)
    assert len(full) == 6 and len(set(full)) == 6
    for i in range(6):
        assert listing(capsys, sweep_file, "--workdir", out, "--index", i) == [full[i]]
    shards = [listing(capsys, sweep_file, "--workdir", out, "--shard", f"{i}/4") for i in range(4)]
    assert shards == [full[0::4], full[1::4], full[2::4], full[3::4]]
    assert sorted(sum(shards, [])) == sorted(full)
    assert listing(capsys, sweep_file, "--workdir", out, "--only", "swiftnet", "--index", 1) == [
        [n for n in full if "swiftnet" in n][1]]
    assert sweep_cli.main([str(sweep_file), "--workdir", str(out), "--index", "6",
                           "--dry-run"]) == 2
    assert "--index 6 is outside the 6 runs" in capsys.readouterr().err


def worker(sweep_file, workdir, *extra, env=None):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]),
           "JAX_PLATFORMS": "cpu", **(env or {})}
    return subprocess.Popen([sys.executable, str(WORKER), str(sweep_file), "--workdir",
                             str(workdir), "--no-progress", *extra], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def run_dirs(sweep_dir: Path) -> list[Path]:
    return sorted(p.parent for p in sweep_dir.glob("*/seed=*/config.json"))


def claims(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / claim.CLAIMS_LOG).read_text().splitlines()]


def test_two_workers_train_every_run_once_and_aggregate_alike(sweep_file, tmp_path):
    together, alone = tmp_path / "together", tmp_path / "alone"
    procs = [worker(sweep_file, together, env={"FAKE_DELAY": "0.5"}) for _ in range(2)]
    outputs = [p.communicate(timeout=240)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    dirs = run_dirs(together)
    assert len(dirs) == 6
    pids = set()
    for d in dirs:
        (only,) = claims(d)  # claimed, hence trained, exactly once
        pids.add(only["pid"])
        assert not json.loads((d / "eval.json").read_text())["resumed"]
    assert pids == {p.pid for p in procs}  # both workers took part
    record = json.loads((together / "sweep.json").read_text())
    assert [r["state"] for r in record["runs"]] == ["done"] * 6
    single = worker(sweep_file, alone)
    assert single.wait(timeout=240) == 0
    # The last worker to finish wrote the summary over every run; rewrite it once all are done.
    assert sweep_cli.main([str(sweep_file), "--workdir", str(together), "--aggregate-only"]) == 0
    assert (together / "summary.csv").read_text() == (alone / "summary.csv").read_text()
    # The aggregation job with --archive keeps the results and summarises the archive alike.
    kept = tmp_path / "kept"
    assert sweep_cli.main([str(sweep_file), "--workdir", str(together), "--aggregate-only",
                           "--archive", str(kept)]) == 0
    assert len(list(kept.glob("*/seed=*/eval.json"))) == 6
    assert (kept / "summary.csv").read_text() == (alone / "summary.csv").read_text()


def test_a_killed_workers_run_is_resumed_by_the_next(sweep_file, tmp_path):
    out = tmp_path / "sweep"
    first = worker(sweep_file, out, "--only", "bisenet", env={"FAKE_SLOW_SEED": "1"})
    slow = out / "model.name=bisenet" / "seed=1"
    deadline = time.time() + 120
    while not (slow / "progress").is_file():
        assert time.time() < deadline and first.poll() is None, first.stdout.read()
        time.sleep(0.1)
    assert f"pid {first.pid} " in claim.holder(slow) and claim.held_elsewhere(slow)
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=30)
    assert claim.holder(slow) is None  # the kernel dropped the dead worker's claim
    second = worker(sweep_file, out, "--only", "bisenet", env={"FAKE_SLOW_SEED": "1"})
    assert second.wait(timeout=240) == 0, second.stdout.read()
    assert json.loads((slow / "eval.json").read_text())["resumed"]
    assert [c["pid"] for c in claims(slow)] == [first.pid, second.pid]
    record = json.loads((out / "sweep.json").read_text())
    assert {r["state"] for r in record["runs"] if "bisenet" in r["name"]} == {"done"}


def test_a_claim_is_held_here_not_elsewhere_and_freed_on_release(tmp_path):
    run = tmp_path / "run"
    held = claim.try_claim(run)
    assert held is not None and f"pid {os.getpid()} " in claim.holder(run)
    assert not claim.held_elsewhere(run)  # this process's own claim (re-entrant here)
    held.release()
    assert claim.holder(run) is None and not claim.held_elsewhere(run)
    again = claim.try_claim(run)
    assert again is not None
    again.release()


def test_emit_slurm_writes_an_array_and_a_dependent_aggregation(sweep_file, tmp_path, capsys):
    out, scripts = tmp_path / "sweep", tmp_path / "slurm"
    assert sweep_cli.main([str(sweep_file), "--workdir", str(out), "--emit-slurm", str(scripts),
                           "--set", "train.steps=50000", "--eval-split", "test",
                           "--slurm-gpus", "2", "--slurm-max-parallel", "4",
                           "--slurm-partition", "gpu", "--archive", str(tmp_path / "kept")]) == 0
    assert "array of 6 tasks" in capsys.readouterr().out
    train = (scripts / "train.sbatch").read_text()
    assert "#SBATCH --array=0-5%4" in train and "#SBATCH --gres=gpu:2" in train
    assert "#SBATCH --partition=gpu" in train
    assert '--index "$SLURM_ARRAY_TASK_ID" --no-aggregate' in train
    assert f"--workdir {out}" in train and "--set train.steps=50000" in train
    assert "--eval-split test" in train
    agg = (scripts / "aggregate.sbatch").read_text()
    assert "--aggregate-only" in agg and "--eval-split test" in agg and "--gres" not in agg
    assert f"--archive {tmp_path / 'kept'}" in train and f"--archive {tmp_path / 'kept'}" in agg
    submit = (scripts / "submit.sh").read_text()
    assert f"sbatch --parsable {scripts / 'train.sbatch'}" in submit
    assert "--dependency=afterany:" in submit and "aggregate.sbatch" in submit
    assert not out.exists() or not any(out.glob("*/seed=*"))  # nothing trained
