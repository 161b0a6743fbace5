"""Verified checkpoints: a checksum manifest per step, corruption found at restore, and the
fallback to the newest good step (train resume, evaluate --checkpoint last/best)."""

from __future__ import annotations

import errno
import json
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _tiny_net import tiny_config

from sfs_jax import checkpoint as checkpoint_lib
from sfs_jax import run as run_lib
from sfs_jax.training import evaluate, train

REPO = Path(__file__).resolve().parents[1]


def data_file(step_dir: Path) -> Path:
    """The largest array data file of a step's state (OCDBT)."""
    return max((p for p in (step_dir / "state").glob("ocdbt.process_*/d/*") if p.is_file()),
               key=lambda p: p.stat().st_size)


def overwrite_middle(path: Path, n: int = 4096) -> None:
    size = path.stat().st_size
    n = min(n, size // 2)
    with open(path, "r+b") as f:
        f.seek((size - n) // 2)
        f.write(b"\xff" * n)


def saved(tmp_path: Path, steps=(1, 2, 3), mious=None) -> checkpoint_lib.Checkpointer:
    ck = checkpoint_lib.Checkpointer(tmp_path / "checkpoints", keep=3)
    for i, step in enumerate(steps):
        ck.save(step, {"w": jnp.full((64, 64), float(step))}, loader_state={"at": step},
                metrics={"miou": mious[i]} if mious else None)
    return ck


def target():
    return {"w": jax.ShapeDtypeStruct((64, 64), jnp.float32)}


def test_manifest_written_and_corruption_falls_back(tmp_path, capsys):
    ck = saved(tmp_path)
    manifest = json.loads((ck.step_path(3) / checkpoint_lib.MANIFEST).read_text())
    assert manifest["step"] == 3 and any(name.startswith("state/") for name in manifest["files"])
    assert all(ck.verify(s) is None for s in (1, 2, 3))

    overwrite_middle(data_file(ck.step_path(3)))
    assert "checksum differs" in ck.verify(3)
    state, loader, _ = ck.restore("last", target())
    assert float(state["w"][0, 0]) == 2.0 and loader == {"at": 2} and ck.restored_step == 2
    assert "checkpoint step 3 in" in capsys.readouterr().err
    with pytest.raises(checkpoint_lib.CheckpointError, match="3 is corrupt: .*checksum"):
        ck.restore(3, target())  # an explicit step never silently becomes another

    (ck.step_path(2) / "state" / "_METADATA").unlink()  # incomplete
    assert "state/_METADATA missing" in ck.verify(2)
    assert ck.restore("last", target())[1] == {"at": 1}
    overwrite_middle(data_file(ck.step_path(1)))
    with pytest.raises(checkpoint_lib.CheckpointError,
                       match=r"no good checkpoint in .*step 3: .*step 2: .*step 1: "):
        ck.restore("last", target())


def test_best_falls_back_to_the_next_best(tmp_path):
    ck = saved(tmp_path, mious=[0.2, 0.6, 0.4])
    assert ck.restore("best", target())[1] == {"at": 2}
    overwrite_middle(data_file(ck.step_path(2)))
    assert ck.restore("best", target())[1] == {"at": 3}


def test_unverified_old_checkpoint_still_restores(tmp_path):
    ck = saved(tmp_path, steps=(1,))
    (ck.step_path(1) / checkpoint_lib.MANIFEST).unlink()  # as written by an older version
    assert ck.verify(1) is None
    assert ck.restore("last", target())[1] == {"at": 1}


def final_params(workdir: Path, config) -> dict:
    r = run_lib.build_run(config, abstract=True)
    state, _, _ = checkpoint_lib.Checkpointer(workdir / "checkpoints").restore("last", r.state)
    return jax.device_get(state.params)


def test_corrupt_latest_resumes_from_previous_and_matches_uninterrupted(tmp_path, capsys):
    config = tiny_config()
    train.run(config, tmp_path / "straight")
    corrupt = tmp_path / "corrupt"
    train.run(config, corrupt)
    overwrite_middle(data_file(corrupt / "checkpoints" / "4"))

    # evaluate --checkpoint last: the corrupt step 4 is reported, step 2 evaluated
    out = tmp_path / "e.json"
    assert evaluate.main(["--workdir", str(corrupt), "--checkpoint", "last", "--out",
                          str(out)]) == 0
    assert json.loads(out.read_text())["step"] == 2
    assert "checkpoint step 4 in" in capsys.readouterr().err

    train.run(config, corrupt)  # resumes from step 2, the corrupt step 4 set aside
    err = capsys.readouterr().err
    assert "corrupt checkpoint" in err and "set aside" in err
    assert (corrupt / "checkpoints_set_aside" / "4").is_dir()
    assert checkpoint_lib.Checkpointer(corrupt / "checkpoints").all_steps() == [2, 4]
    for a, b in zip(jax.tree_util.tree_leaves(final_params(tmp_path / "straight", config)),
                    jax.tree_util.tree_leaves(final_params(corrupt, config)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    rows = [json.loads(line) for line in (corrupt / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3, 4]


FILL = """
import resource, signal, sys
import jax.numpy as jnp
import numpy as np
from sfs_jax import checkpoint
ck = checkpoint.Checkpointer(sys.argv[1])
ck.save(1, {"w": jnp.zeros((8, 8))})
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
try:
    ck.save(2, {"w": jnp.asarray(np.random.default_rng(0).random((256, 256)), jnp.float32)})
except checkpoint.CheckpointError as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(1)
"""


def test_a_full_disk_during_a_save_is_one_line_and_leaves_no_temporary_folder(tmp_path):
    proc = subprocess.run([sys.executable, "-c", FILL, str(tmp_path)], capture_output=True,
                          text=True, timeout=300,
                          env={**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)})
    assert proc.returncode == 1, proc.stderr[-3000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr[-3000:]
    assert "cannot save checkpoint" in lines[0] and "2" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["1"]


LATE_REPORTS = """
import logging, sys
from sfs_jax import checkpoint
class Raises:  # reported through sys.unraisablehook when collected
    def __init__(self, text):
        self.text = text
    def __del__(self):
        raise RuntimeError(self.text)
Raises("Event loop is closed")  # as a write that finishes after a failed save reports it
Raises("something else")
def failed(filename):
    try:
        exec(compile("raise OSError(28, 'No space left on device')", filename, "exec"))
    except OSError:
        return sys.exc_info()
logging.basicConfig()
log = logging.getLogger("asyncio")
log.error("Future exception was never retrieved", exc_info=failed("/x/orbax/checkpoint/w.py"))
log.error("Future exception was never retrieved", exc_info=failed("/x/elsewhere.py"))
"""


def test_a_failed_saves_late_reports_stay_off_the_console_and_others_do_not(tmp_path):
    """A full disk: orbax's TensorStore writes that end after the save failed report 'Event
    loop is closed', and its unretrieved futures are logged by asyncio when collected (hundreds
    of lines around the one error); only those are dropped."""
    proc = subprocess.run([sys.executable, "-c", LATE_REPORTS], capture_output=True, text=True,
                          timeout=120,
                          env={**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Event loop is closed" not in proc.stderr and "something else" in proc.stderr
    assert proc.stderr.count("never retrieved") == 1 and "elsewhere.py" in proc.stderr
    assert "orbax" not in proc.stderr



def test_a_failed_save_waits_for_its_writers_before_it_tidies(tmp_path, monkeypatch, caplog):
    """Orbax's array writers go on after a save's first error: the save waits for them, so none
    logs or recreates the temporary folder after the one error line."""
    ck = checkpoint_lib.Checkpointer(tmp_path)
    tmp = tmp_path / "3.orbax-checkpoint-tmp"

    def late_writer():
        time.sleep(0.5)
        tmp.mkdir(exist_ok=True)
        (tmp / "late").write_text("x")
        logging.getLogger("absl").error("a writer failed too")

    class Writer(threading.Thread):  # as orbax's: join re-raises the thread's error
        def join(self, timeout=None):
            super().join(timeout)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def failing_save(*args, **kwargs):
        Writer(target=late_writer, name="array_type_handler").start()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ck._manager, "save", failing_save)
    with pytest.raises(checkpoint_lib.CheckpointError, match="No space left on device"):
        ck.save(3, {"w": jnp.zeros(2)})
    assert not any(t.name == "array_type_handler" for t in threading.enumerate())
    assert not tmp.exists() and "a writer failed too" not in caplog.text

KILL_AFTER_COMMIT = """
import os, signal, sys
import jax.numpy as jnp
from sfs_jax import checkpoint
real = checkpoint.atomicity.AtomicRenameTemporaryPath.finalize
async def finalize_then_die(self, *a, **k):
    await real(self, *a, **k)
    if self.get_final().name == "2":
        os.kill(os.getpid(), signal.SIGKILL)  # right after orbax renamed step 2 into place
checkpoint.atomicity.AtomicRenameTemporaryPath.finalize = finalize_then_die
ck = checkpoint.Checkpointer(sys.argv[1], keep=3)
for step in (1, 2):
    ck.save(step, {"w": jnp.full((64, 64), float(step))})
"""


def test_a_kill_right_after_the_commit_leaves_the_step_with_its_checksums(tmp_path):
    proc = subprocess.run([sys.executable, "-c", KILL_AFTER_COMMIT, str(tmp_path)],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)})
    assert proc.returncode == -9, proc.stderr[-3000:]
    ck = checkpoint_lib.Checkpointer(tmp_path, keep=3)
    assert ck.all_steps() == [1, 2]
    assert (ck.step_path(2) / checkpoint_lib.MANIFEST).is_file()
    overwrite_middle(data_file(ck.step_path(2)))
    assert "checksum differs" in ck.verify(2)


def test_start_removes_half_deleted_steps_and_records_missing_checksums(tmp_path, capfd):
    saved(tmp_path)
    capfd.readouterr()
    half = tmp_path / "checkpoints" / "1"  # as a deletion killed part-way leaves it
    for name in ("_CHECKPOINT_METADATA", "state/_METADATA", checkpoint_lib.MANIFEST):
        (half / name).unlink()
    (tmp_path / "checkpoints" / "2" / checkpoint_lib.MANIFEST).unlink()  # an older version's
    ck = checkpoint_lib.Checkpointer(tmp_path / "checkpoints", keep=3)
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 2, err  # one line each, no orbax warnings
    assert err[0].startswith("warning: checkpoint step 2 in ") and "recorded now" in err[0]
    assert err[1].startswith(f"warning: removed {half}: an incomplete checkpoint folder")
    assert not half.exists() and ck.all_steps() == [2, 3]
    assert ck.verify(2) is None and (ck.step_path(2) / checkpoint_lib.MANIFEST).is_file()
    overwrite_middle(data_file(ck.step_path(2)))
    assert "checksum differs" in ck.verify(2)  # verified from now on
    checkpoint_lib.Checkpointer(tmp_path / "checkpoints", keep=3)
    assert capfd.readouterr().err == ""  # a second start has nothing to say


def test_a_tensorstore_write_failure_is_named_by_its_file_and_the_system_words():
    error = ValueError('OUT_OF_RANGE: Error writing "w/0.0" in OCDBT database at local file '
                       '"/c/2.tmp/state/ocdbt.process_0/": Failed writing: "/c/2.tmp/d/ab": '
                       "Failed to write 214790 bytes to file 7: No space left on device "
                       "[os_error_code='28']")
    assert checkpoint_lib._reason(error) == "/c/2.tmp/d/ab: No space left on device"
