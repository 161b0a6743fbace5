"""The workdir lock: one process per workdir, the holder named, a killed holder never blocks;
two trainings on one workdir: the second is refused at once, the first finishes cleanly."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sfs_jax import workdir_lock

REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}

HOLD = ("import sys, time; from sfs_jax import workdir_lock as w;"
        " lock = w.try_acquire(sys.argv[1]);"
        " print('held' if lock else 'refused', flush=True); time.sleep(float(sys.argv[2]))")


def _other_process(workdir: Path, seconds: float = 0.0) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", HOLD, str(workdir), str(seconds)], env=ENV,
                            stdout=subprocess.PIPE, text=True)


def test_second_process_is_refused_and_told_the_holder(tmp_path):
    lock = workdir_lock.acquire(tmp_path / "run")
    assert workdir_lock.try_acquire(tmp_path / "run") is lock  # re-entrant in one process
    lock.release()
    assert lock.held  # still held once
    holder = workdir_lock.read_holder(tmp_path / "run")
    assert f"pid {os.getpid()} on " in holder and " since " in holder
    other = _other_process(tmp_path / "run")
    assert other.communicate(timeout=60)[0].strip() == "refused"
    lock.release()
    assert not lock.held and workdir_lock.read_holder(tmp_path / "run") == ""
    other = _other_process(tmp_path / "run")
    assert other.communicate(timeout=60)[0].strip() == "held"


def test_a_killed_holder_never_blocks(tmp_path):
    holder = _other_process(tmp_path, seconds=60)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(workdir_lock.WorkdirLocked, match=f"pid {holder.pid} on .* since"):
        workdir_lock.acquire(tmp_path)
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait(timeout=30)
    with workdir_lock.hold([tmp_path]) as locks:  # the stale holder text is only information
        assert locks[0].held


def test_a_file_in_the_way_is_one_write_error(tmp_path):
    (tmp_path / "run").write_text("not a folder")
    with pytest.raises(OSError, match="cannot write .*run"):
        workdir_lock.acquire(tmp_path / "run")


def test_two_trainings_on_one_workdir(tmp_path):
    from _tiny_net import tiny_args

    workdir, go = tmp_path / "run", tmp_path / "go"
    cmd = [sys.executable, str(HERE / "_tiny_net.py"), "train", *tiny_args(), "--workdir",
           str(workdir)]
    first = subprocess.Popen(cmd, env={**ENV, "SFS_TEST_GO_FILE": str(go)},
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        while f"pid {first.pid} " not in workdir_lock.read_holder(workdir):
            assert first.poll() is None and time.time() < deadline, first.communicate()
            time.sleep(0.1)
        second = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=300)
        assert second.returncode != 0
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and f"pid {first.pid} on " in lines[0], second.stderr
        assert "in use by another process" in lines[0]
        go.touch()
        out, err = first.communicate(timeout=300)
    finally:
        go.touch()
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0, err[-3000:]
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3, 4]
    assert json.loads(out.strip().splitlines()[-1])["workdir"] == str(workdir)
