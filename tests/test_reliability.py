"""Fault handling of the commands: resume refused before anything is written, the pre-flight
data check, one line for every write error, the NaN message, TensorBoard after a resume."""

from __future__ import annotations

import errno
import json
import os
import struct
from pathlib import Path

import _faults
import numpy as np
import pytest
from _tiny_net import tiny_args, tiny_config
from PIL import Image

from sfs_jax import checkpoint as checkpoint_lib
from sfs_jax import files
from sfs_jax.training import evaluate, train


def snapshot(workdir: Path) -> dict[str, tuple[int, int, bytes]]:
    """Every file but the lock (its holder line is bookkeeping): size, mtime, bytes."""
    return {str(p.relative_to(workdir)): (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(workdir.rglob("*")) if p.is_file() and p.name != ".lock"}


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A tiny run trained 2 steps (checkpoint 2), and a two-seed run beside it."""
    root = tmp_path_factory.mktemp("trained")
    train.run(tiny_config(**{"train.steps": 2}), root / "run")
    train.run(tiny_config(**{"train.steps": 2, "train.num_seeds": 2}), root / "seeds")
    return root


@pytest.mark.parametrize("change, named", [
    ({"train.lr": 0.02}, "train.lr: 0.01 → 0.02"),
    ({"seed": 3}, "seed: 0 → 3"),
    ({"train.lr": 0.02, "model.dcrm.enabled": True}, "model.dcrm.enabled: False → True"),
])
def test_resume_with_another_config_is_refused_before_any_write(trained, capsys, change, named):
    workdir = trained / "run"
    before = snapshot(workdir)
    assert train.main([*tiny_args(**{"train.steps": 4, **change}), "--workdir",
                       str(workdir)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0] and str(workdir) in err[0], err
    assert all(f"{k}:" in err[0] for k in change)
    assert snapshot(workdir) == before


def test_seed_group_resume_refused_before_any_write(trained, tmp_path):
    before = snapshot(trained / "seeds")
    config = tiny_config(**{"train.steps": 4, "train.num_seeds": 2, "train.lr": 0.02})
    with pytest.raises(ValueError, match="train.lr: 0.01 → 0.02"):
        train.run(config, trained / "seeds")
    # seeds 1 and 2 where seeds 0 and 1 trained: refused, nothing written
    config = tiny_config(**{"train.steps": 4, "train.num_seeds": 2, "seed": 1})
    with pytest.raises(ValueError, match=r"seeds \[0, 1\].*seed: 0 → 1"):
        train.run(config, trained / "seeds")
    # a group whose seeds disagree on their checkpoints (one killed before its first save)
    with pytest.raises(checkpoint_lib.CheckpointError, match="all be new or all resume"):
        train.run_many([tiny_config(**{"train.steps": 4, "seed": s}) for s in (0, 7)],
                       [trained / "seeds" / "seed=0", tmp_path / "seed=7"])
    assert snapshot(trained / "seeds") == before
    assert not (trained / "seeds" / "seed=2").exists()
    assert [p.name for p in (tmp_path / "seed=7").iterdir()] == [".lock"]  # taken, then empty


def write_folder_split(root: Path, split: str, label: int = 1, n: int = 2) -> None:
    for i in range(n):
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "masks" / split).mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.full((16, 16, 3), 40 * i, np.uint8)).save(
            root / "images" / split / f"f{i}.png")
        Image.fromarray(np.full((16, 16), label, np.uint8)).save(
            root / "masks" / split / f"f{i}.png")


def folder_args(root: Path, **overrides) -> list[str]:
    return tiny_args(**{"data.source": "folder", "data.root": str(root),
                        "eval.split": "test", **overrides})


def test_missing_eval_split_fails_before_the_first_step(tmp_path, capsys, monkeypatch):
    write_folder_split(tmp_path / "data", "train")
    write_folder_split(tmp_path / "data", "val")
    monkeypatch.setattr(train, "_train_steps", lambda *a: pytest.fail("trained"))
    workdir = tmp_path / "run"
    assert train.main([*folder_args(tmp_path / "data"), "--workdir", str(workdir)]) == 1
    err = capsys.readouterr().err
    assert "split 'test' (needed by this run)" in err and "images/test" in err
    assert not (workdir / "config.json").exists() and not (workdir / "metrics.jsonl").exists()

    write_folder_split(tmp_path / "data", "test", label=77)  # a label outside the 11 classes
    assert train.main([*folder_args(tmp_path / "data"), "--workdir", str(workdir)]) == 1
    err = capsys.readouterr().err
    assert "77" in err and "f0.png" in err


def test_a_write_failure_is_one_line_in_train_and_evaluate(trained, tmp_path, capsys,
                                                           monkeypatch):
    # a file where the workdir's folder must be
    (tmp_path / "blocked").write_text("")
    assert train.main([*tiny_args(), "--workdir", str(tmp_path / "blocked" / "run")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: cannot write ") and "blocked" in err[0]

    # evaluate: the result is printed, then the failed write is one line
    def full(src, dst):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(files.os, "replace", full)
    out = tmp_path / "e.json"
    assert evaluate.main(["--workdir", str(trained / "run"), "--checkpoint", "last", "--out",
                          str(out), "--num-images", "1"]) == 1
    captured = capsys.readouterr()
    assert json.loads(captured.out.strip().splitlines()[-1])["step"] == 2
    assert captured.err.strip().splitlines()[-1] == (  # after the progress bar
        f"error: cannot write {out}: No space left on device")
    assert "Traceback" not in captured.err
    assert not out.exists() and not list(tmp_path.glob(".e.json.*"))


def test_nan_on_a_fresh_run_says_there_is_no_checkpoint(tmp_path, monkeypatch):
    _faults.wrap_train_steps(monkeypatch, _faults.nan_loss_from_step(0))
    with pytest.raises(train.TrainingDiverged) as e:
        train.run(tiny_config(), tmp_path)
    assert "no checkpoint was saved" in str(e.value) and "is kept" not in str(e.value)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1] and rows[0]["loss"] is None


def read_events(path: Path):
    """``(step, tag | 'purge')`` of a TensorBoard event file (TFRecord framing, Event protos)."""
    from tensorboardX.proto import event_pb2

    data, at, out = path.read_bytes(), 0, []
    while at < len(data):
        (n,) = struct.unpack("<Q", data[at:at + 8])
        event = event_pb2.Event.FromString(data[at + 12:at + 12 + n])
        at += 12 + n + 4
        if event.HasField("session_log") and event.session_log.status == 1:  # START
            out.append((event.step, "purge"))
        out.extend((event.step, v.tag) for v in event.summary.value)
    return out


def tensorboard_view(tb: Path) -> list[tuple[int, str]]:
    """The scalars TensorBoard shows: files in order, a START at step s purging earlier s+."""
    shown: list[tuple[int, str]] = []
    for f in sorted(tb.glob("events.out.tfevents.*")):
        for step, tag in read_events(f):
            if tag == "purge":
                shown = [(s, t) for s, t in shown if s < step]
            else:
                shown.append((step, tag))
    return shown


def test_tensorboard_holds_each_step_once_after_a_resume(tmp_path, monkeypatch):
    with monkeypatch.context() as m:
        _faults.wrap_train_steps(m, _faults.interrupt_at_call(4))
        with pytest.raises(KeyboardInterrupt):
            train.run(tiny_config(), tmp_path)  # logged steps 1-3, checkpoint at 2
    train.run(tiny_config(), tmp_path)
    loss_steps = sorted(s for s, t in tensorboard_view(tmp_path / "tb") if t == "loss")
    assert loss_steps == [1, 2, 3, 4]
    assert sorted(s for s, t in tensorboard_view(tmp_path / "tb") if t == "val_miou") == [2, 4]


def test_two_writers_in_one_second_keep_both_files(tmp_path, monkeypatch):
    """tensorboardX names an events file by the second: a restart within it must not overwrite."""
    from sfs_jax.training import writers

    monkeypatch.setattr("time.time", lambda: 1_797_000_000.5)  # both writers in one second
    first = writers.tensorboard(tmp_path, 0)
    writers.scalars(first, {"loss": 1.0}, 1)
    first.close()
    second = writers.tensorboard(tmp_path, 1)
    writers.scalars(second, {"loss": 2.0}, 2)
    second.close()
    assert len(list((tmp_path / "tb").glob("events.out.tfevents.*"))) == 2
    assert sorted(s for s, t in tensorboard_view(tmp_path / "tb") if t == "loss") == [1, 2]
