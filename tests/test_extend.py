"""Resuming from the workdir's own config, JSON configs, and extending a run as a named choice
(``train.extend=continue|restart``): the refusal, the schedules, the record, and a resume inside
an extension that ends where an uninterrupted extension does."""

from __future__ import annotations

import json
from pathlib import Path

import _faults
import jax
import numpy as np
import pytest
from _tiny_net import tiny_config

from sfs_jax import checkpoint as checkpoint_lib
from sfs_jax import run as run_lib
from sfs_jax import schedule
from sfs_jax.training import train

TRAIN = tiny_config().train  # 4 steps, warm-up 1, lr 0.01, power 0.9


def rows(workdir: Path) -> list[dict]:
    return [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]


def lrs(workdir: Path) -> dict[int, float]:
    return {r["step"]: r["lr"] for r in rows(workdir) if "lr" in r}


def final_params(workdir: Path) -> list[np.ndarray]:
    config = run_lib.load_run(workdir, checkpoint="last")
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(config.state.params))]


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    workdir = tmp_path_factory.mktemp("finished") / "run"
    train.run(tiny_config(), workdir)
    return workdir


def test_workdir_alone_resumes_from_its_config_and_overrides_are_checked(tmp_path, monkeypatch,
                                                                         capsys):
    workdir = tmp_path / "run"
    with monkeypatch.context() as m:
        _faults.wrap_train_steps(m, _faults.interrupt_at_call(4))
        with pytest.raises(KeyboardInterrupt):
            train.run(tiny_config(**{"train.lr": 0.02}), workdir)  # checkpoint at step 2
    assert train.main(["--workdir", str(workdir), "--config.train.lr=0.03"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train.lr: 0.02 → 0.03" in err[0], err
    assert "data.classes" not in err[0] and "model.name" not in err[0]  # only what differs
    assert train.main(["--workdir", str(workdir), "--config.train.log_every=2"]) == 0
    out = capsys.readouterr().out
    assert f"resuming {workdir} from step 2" in out
    assert json.loads(out.strip().splitlines()[-1])["workdir"] == str(workdir)
    assert json.loads((workdir / "config.json").read_text())["train"]["lr"] == 0.02


def test_a_json_config_loads_and_a_malformed_one_is_one_line(finished, tmp_path, capsys):
    config_json = finished / "config.json"
    config, workdir = train.parse_args(["--config", str(config_json),
                                        "--config.train.steps=6", "--workdir", str(tmp_path)])
    assert config.model.name == "tiny_rel" and config.train.steps == 6
    assert config.data.crop == (16, 16)  # JSON lists come back as the schema's tuples
    (tmp_path / "bad.json").write_text('{"train": {"steps": true,}}')
    (tmp_path / "unknown.json").write_text('{"train": {"stepz": 3}}')
    for name, words in [("bad.json", "is not valid JSON"),
                        ("unknown.json", "unknown config key 'train.stepz'")]:
        assert train.main(["--config", str(tmp_path / name), "--workdir",
                           str(tmp_path / "w")]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: {tmp_path / name}"), err
        assert words in err[0], err
    assert not (tmp_path / "w").exists()


def test_raising_steps_past_the_schedule_is_refused_naming_both_choices(finished, capsys):
    before = (finished / "config.json").read_text()
    assert train.main(["--workdir", str(finished), "--config.train.steps=8"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "train.extend=continue" in err[0] and "train.extend=restart" in err[0]
    assert "step 4 of train.steps=4" in err[0]
    assert (finished / "config.json").read_text() == before
    with pytest.raises(ValueError, match="train.extend"):
        train.run(tiny_config(**{"train.steps": 8, "train.extend": "again"}), finished)


def test_schedules_of_both_choices():
    cont = schedule.lr_fn({**TRAIN.to_dict(), "steps": 8, "extensions": ("4:4:continue",)})
    restart = schedule.lr_fn({**TRAIN.to_dict(), "steps": 8, "extensions": ("4:4:restart",)})
    before = schedule.lr_fn(TRAIN)
    for t in range(4):  # the steps already trained keep their rates
        assert float(cont(t)) == float(restart(t)) == float(before(t))
    c = [float(cont(t)) for t in range(3, 9)]
    assert c[0] > c[1] > c[2] > c[3] > c[4] > 0 and c[5] == 0  # on from the last rate, to 0
    assert float(restart(4)) == 0.0 and float(restart(5)) == pytest.approx(0.01)  # warm-up
    twice = schedule.lr_fn({**TRAIN.to_dict(), "steps": 12,
                            "extensions": ("4:4:continue", "8:8:restart")})
    assert [float(twice(t)) for t in range(8)] == [float(cont(t)) for t in range(8)]
    with pytest.raises(ValueError, match="train.extensions"):
        schedule.parse_extensions({"extensions": ("4:continue",)})


@pytest.mark.parametrize("mode", ["continue", "restart"])
def test_an_extension_is_recorded_and_resumes_like_an_uninterrupted_one(finished, tmp_path,
                                                                         monkeypatch, mode):
    import shutil

    straight, killed = tmp_path / "straight", tmp_path / "killed"
    shutil.copytree(finished, straight)
    shutil.copytree(finished, killed)
    extended = tiny_config(**{"train.steps": 8, "train.extend": mode})
    train.run(extended, straight)
    with monkeypatch.context() as m:
        _faults.wrap_train_steps(m, _faults.interrupt_at_call(3))  # step 7, after checkpoint 6
        with pytest.raises(KeyboardInterrupt):
            train.run(extended, killed)
    train.run(extended, killed)
    for a, b in zip(final_params(straight), final_params(killed), strict=True):
        np.testing.assert_array_equal(a, b)
    saved = json.loads((killed / "config.json").read_text())["train"]
    assert saved["extensions"] == [f"4:4:{mode}"] and saved["steps"] == 8
    marks = [r for r in rows(killed) if "extend" in r]
    assert marks == [{"step": 4, "extend": mode, "steps_before": 4, "steps": 8}]
    rates = lrs(killed)
    want = schedule.lr_fn({**TRAIN.to_dict(), "steps": 8, "extensions": (f"4:4:{mode}",)})
    assert rates == pytest.approx({s: float(want(s - 1)) for s in range(1, 9)})
    if mode == "continue":
        assert rates[4] > rates[5] > rates[8] > 0
    else:
        assert rates[5] == 0.0 and rates[6] == pytest.approx(0.01)
    assert checkpoint_lib.Checkpointer(killed / "checkpoints").all_steps()[-1] == 8


def test_a_schedule_that_cannot_run_is_refused_before_anything_is_written(tmp_path):
    """A warm-up past the end is refused before the workdir gets a config.json, so the
    corrected command is a new run, not 'a different config' against the refused one."""
    workdir = tmp_path / "run"
    with pytest.raises(ValueError, match="train.warmup"):
        train.run(tiny_config(**{"train.warmup": 10}), workdir)
    assert not (workdir / "config.json").exists() and not (workdir / "checkpoints").exists()
