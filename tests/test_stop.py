"""Stopping a training early and resuming it: real signals sent to a training process, and the
``train.max_minutes`` budget; each stop leaves a checkpoint at its step, and the resumed run ends
with the parameters of an uninterrupted one."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from _tiny_net import tiny_args, tiny_config

from sfs_jax import checkpoint as checkpoint_lib
from sfs_jax import run as run_lib
from sfs_jax.training import signals, train

TESTS = Path(__file__).resolve().parent
STOPPED = "stopped at step 1, checkpoint saved; rerun the same command to resume"


def final_params(workdir: Path, config) -> list[np.ndarray]:
    r = run_lib.build_run(config, abstract=True)
    state, _, _ = checkpoint_lib.Checkpointer(workdir / "checkpoints").restore("last", r.state)
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(state.params))]


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> Path:
    workdir = tmp_path_factory.mktemp("straight") / "run"
    train.run(tiny_config(), workdir)
    return workdir


def start_training(workdir: Path, go: Path) -> subprocess.Popen:
    """A training process that waits, handlers installed, before its first step until ``go``
    exists; returns once it waits."""
    env = {**os.environ, "SFS_TEST_GO_FILE": str(go)}
    proc = subprocess.Popen([sys.executable, str(TESTS / "_tiny_net.py"), "train", *tiny_args(),
                             "--workdir", str(workdir)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not list(go.parent.glob(f"{go.name}.ready.*")):
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "the training never got to its first step"
        time.sleep(0.05)
    return proc


def test_sigterm_checkpoints_and_the_resumed_run_equals_an_uninterrupted_one(straight, tmp_path):
    workdir = tmp_path / "run"
    proc = start_training(workdir, tmp_path / "go")
    proc.send_signal(signal.SIGTERM)
    (tmp_path / "go").touch()
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
    assert err.strip().splitlines() == [f"{STOPPED} (SIGTERM)"], err[-3000:]
    assert checkpoint_lib.Checkpointer(workdir / "checkpoints").all_steps() == [1]
    assert not (workdir / "eval.json").exists()

    train.run(tiny_config(), workdir)  # the same command again: resumes at step 1
    assert checkpoint_lib.Checkpointer(workdir / "checkpoints").all_steps() == [2, 4]
    for a, b in zip(final_params(straight, tiny_config()), final_params(workdir, tiny_config()),
                    strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGUSR1])
def test_sigint_and_sigusr1_stop_at_the_next_step_with_their_exit_status(tmp_path, signum):
    workdir = tmp_path / "run"
    proc = start_training(workdir, tmp_path / "go")
    proc.send_signal(signum)
    (tmp_path / "go").touch()
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 128 + signum, err[-3000:]
    lines = err.strip().splitlines()
    assert lines[-1] == f"{STOPPED} ({signal.Signals(signum).name})", err[-3000:]
    assert len(lines) == (2 if signum == signal.SIGINT else 1), lines  # Ctrl-C is acknowledged
    assert "Traceback" not in err
    assert checkpoint_lib.Checkpointer(workdir / "checkpoints").all_steps() == [1]


def test_a_second_ctrl_c_exits_at_once(tmp_path):
    workdir = tmp_path / "run"
    proc = start_training(workdir, tmp_path / "go")  # never told to go: only the exit ends it
    proc.send_signal(signal.SIGINT)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGINT, err[-3000:]
    assert "interrupted again: exiting now" in err.strip().splitlines()[-1]
    assert not (workdir / "checkpoints").is_dir() or not any(
        p.name.isdigit() for p in (workdir / "checkpoints").iterdir())


def test_max_minutes_stops_with_a_checkpoint_and_reruns_continue(straight, tmp_path,
                                                                 monkeypatch, capsys):
    ticks = itertools.count()
    monkeypatch.setattr(signals, "clock", lambda: 25.0 * next(ticks))  # 25 s per look
    workdir = tmp_path / "run"
    args = [*tiny_args(**{"train.max_minutes": 1}), "--workdir", str(workdir)]
    codes = []
    while (code := train.main(args)) != 0:
        codes.append(code)
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "train.max_minutes=1 reached, checkpoint saved" in err[0], err
        assert len(codes) < 4
    assert codes and set(codes) == {train.EXIT_STOPPED}
    stops = checkpoint_lib.Checkpointer(workdir / "checkpoints").all_steps()
    assert stops[-1] == 4
    for a, b in zip(final_params(straight, tiny_config()), final_params(workdir, tiny_config()),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="train.max_minutes"):
        signals.StopRequests(-1)
