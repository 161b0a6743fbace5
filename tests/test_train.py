"""End-to-end training: learning, resume == uninterrupted, the NaN guard, seeds in one program,
and the command line with every workdir artefact."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import _faults
import _tiny_net  # noqa: F401  (registers tiny_bn)
import jax
import numpy as np
import pytest

from sfs_jax import checkpoint as checkpoint_lib
from sfs_jax import config as config_lib
from sfs_jax import run as run_lib
from sfs_jax.training import train

REPO = Path(__file__).resolve().parents[1]

TINY = {
    "data.synthetic_size": (48, 64), "data.crop": (48, 64), "data.synthetic_count": 8,
    "data.batch_size": 2, "data.scale_range": (1.0, 1.0), "data.flip": 0.0,
    "train.steps": 4, "train.warmup": 1, "train.log_every": 1, "train.eval_every": 2,
    "train.checkpoint_every": 2, "train.progress": False, "eval.num_images": 2, "eval.num_vis": 2,
    "model.dcrm.hidden": (8,),
}


#: The trainer's mechanics (resume, NaN guard, seeds) on a net with BatchNorm, an auxiliary head
#: and DCRM that compiles in a second; BiSeNet itself trains in the overfit and CLI tests.
MECHANICS = {"model.name": "tiny_bn", "data.synthetic_size": (32, 48), "data.crop": (32, 48),
             "model.dcrm.pool": 8}


def tiny_config(**overrides) -> config_lib.ml_collections.ConfigDict:
    return config_lib.apply_overrides(config_lib.base_config(), {**TINY, **overrides})


def mechanics_config(**overrides) -> config_lib.ml_collections.ConfigDict:
    return tiny_config(**{**MECHANICS, **overrides})


def final_params(workdir: Path, config) -> dict:
    r = run_lib.build_run(config)
    state, _, _ = checkpoint_lib.Checkpointer(workdir / "checkpoints").restore(
        "last", r.engine.get_state(r.state))
    return jax.device_get(state.params)


def assert_trees_close(a, b, rtol=1e-5, atol=1e-6):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


def leaf_errors(a, b) -> list[float]:
    """Largest absolute difference within every parameter leaf."""
    return [float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
            for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b),
                            strict=True)]


def test_resume_equals_uninterrupted(tmp_path, monkeypatch):
    config = mechanics_config()
    straight = tmp_path / "straight"
    train.run(config, straight)

    # Kill the second run at its third step, after the step-2 checkpoint.
    killed = tmp_path / "killed"
    with monkeypatch.context() as m:
        _faults.wrap_train_steps(m, _faults.interrupt_at_call(3))
        with pytest.raises(KeyboardInterrupt):
            train.run(config, killed)
    assert checkpoint_lib.Checkpointer(killed / "checkpoints").all_steps() == [2]
    assert not (killed / "eval.json").exists()

    with monkeypatch.context() as m:  # the clock stands still: the resumed attempt adds 0 s
        m.setattr(train, "clock", lambda: 0.0)
        train.run(config, killed)  # resumes from step 2
    assert_trees_close(final_params(straight, config), final_params(killed, config))
    rows = [json.loads(line) for line in (killed / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in rows if "loss" in r]
    assert steps == [1, 2, 3, 4]  # the resumed run re-logged steps 3-4 once, nothing doubled
    result = json.loads((killed / "eval.json").read_text())
    assert result["miou"] == pytest.approx(json.loads((straight / "eval.json").read_text())["miou"])
    # Training time is carried over the restart in the checkpoint: steps 3-4 (and the result)
    # show the first attempt's seconds up to its step-2 checkpoint, not zero.
    seconds = [r["train_seconds"] for r in rows if "loss" in r]
    assert 0 < seconds[0] <= seconds[1] <= seconds[2] == seconds[3], seconds
    assert result["train_seconds"] == pytest.approx(seconds[3], abs=0.05)


def test_nan_guard_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    _faults.wrap_train_steps(monkeypatch, _faults.nan_loss_from_step(3))
    with pytest.raises(train.TrainingDiverged, match="NaN"):
        train.run(mechanics_config(), tmp_path)
    assert checkpoint_lib.Checkpointer(tmp_path / "checkpoints").all_steps() == [2]
    assert not (tmp_path / "eval.json").exists()


def test_resume_refuses_a_different_model(tmp_path):
    train.run(mechanics_config(**{"train.steps": 2}), tmp_path)
    with pytest.raises(ValueError, match="model.name"):
        train.run(mechanics_config(**{"train.steps": 2, "model.name": "swiftnet"}), tmp_path)


def test_vmapped_seeds_equal_separate_runs(tmp_path):
    # Cross-entropy keeps OHEM's threshold out of it; BatchNorm normalises 2x16x24 pixels, so
    # float reassociation in the batched kernels stays at rounding level.
    common = {"train.steps": 3, "train.eval_every": 3, "train.checkpoint_every": 3,
              "train.loss": "ce"}
    config = mechanics_config(**common, **{"train.num_seeds": 2, "seed": 5})
    summary = train.run(config, tmp_path / "together")
    assert summary["seeds"] == [5, 6]
    for seed in (5, 6):
        single = mechanics_config(**common, seed=seed)
        train.run(single, tmp_path / f"alone{seed}")
        together = tmp_path / "together" / f"seed={seed}"
        # an ordinary run folder: its own config with its seed, resumable on its own
        saved = json.loads((together / "config.json").read_text())
        assert saved["seed"] == seed and saved["train"]["num_seeds"] == 1
        # the same run up to float reassociation in the batched (vmapped) kernels
        errors = leaf_errors(final_params(together, single),
                             final_params(tmp_path / f"alone{seed}", single))
        assert np.median(errors) < 1e-5, np.median(errors)
        assert max(errors) < 1e-4, max(errors)
    seeds_apart = leaf_errors(final_params(tmp_path / "together" / "seed=5", config),
                              final_params(tmp_path / "together" / "seed=6", config))
    assert max(seeds_apart) > 5e-2  # other seeds: other kernels (BatchNorm leaves start equal)


@pytest.mark.slow
def test_small_model_overfits_two_images(tmp_path):
    """Two fixed synthetic scenes, no augmentation: the training mIoU on them must become high.
    (80 steps reach 0.94 pixel accuracy / 0.65–0.66 mIoU on seeds 0 and 1; 150 steps
    0.94 / 0.68.)"""
    config = tiny_config(**{
        "data.synthetic_count": 2, "data.batch_size": 2, "train.steps": 80, "train.warmup": 10,
        "train.lr": 0.02, "train.log_every": 40, "train.eval_every": 80,
        "train.checkpoint_every": 80, "eval.split": "train", "eval.num_images": 2,
        "train.loss": "ce", "model.dcrm.enabled": False})
    result = train.run(config, tmp_path)
    assert result["pixel_accuracy"] > 0.9, result
    assert result["miou"] > 0.6, result


def test_cli_writes_every_artefact(tmp_path):
    workdir = tmp_path / "run"
    args = [f"--config.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}"
            for k, v in TINY.items()]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-m", "sfs_jax.train", *args, "--workdir", str(workdir)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1])["workdir"] == str(workdir)
    config = json.loads((workdir / "config.json").read_text())
    assert config["train"]["steps"] == 4
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3, 4]
    assert all({"loss", "lr", "images_per_s", "grad_norm"} <= set(r) for r in rows if "loss" in r)
    assert [r["step"] for r in rows if "val_miou" in r] == [2, 4]
    val_iou = [r["val_iou"] for r in rows if "val_miou" in r]  # per-class curves (budget tool)
    assert all(len(v) == 11 and "Traversable curb" in v for v in val_iou)
    result = json.loads((workdir / "eval.json").read_text())
    assert 0.0 <= result["miou"] <= 1.0 and result["num_images"] == 2
    assert len(result["iou"]) == 11 and "Traversable curb" in result["iou"]
    assert sorted(int(p.name) for p in (workdir / "checkpoints").iterdir()
                  if p.name.isdigit()) == [2, 4]
    for name in ("training_curves.png", "class_iou.png", "predictions.png"):
        assert (workdir / "plots" / name).stat().st_size > 1000
    assert any((workdir / "tb").glob("events.out.tfevents.*"))

    # The evaluation command on the same checkpoint and images reproduces eval.json; another
    # split gets its own file and leaves eval.json alone; a missing workdir is one clear error.
    from sfs_jax.training import evaluate

    base = ["--workdir", str(workdir), "--checkpoint", "last", "--num-images", "2"]
    assert evaluate.main([*base, "--out", str(tmp_path / "again.json")]) == 0
    again = json.loads((tmp_path / "again.json").read_text())
    assert again["miou"] == pytest.approx(result["miou"], abs=1e-6) and again["step"] == 4
    assert evaluate.main([*base, "--split", "test"]) == 0
    assert json.loads((workdir / "eval_test.json").read_text())["split"] == "test"
    assert json.loads((workdir / "eval.json").read_text()) == result
    assert evaluate.main(["--workdir", str(tmp_path / "nowhere")]) == 2


def test_cli_rejects_unknown_key(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sfs_jax.train", "--config.train.stepz=3",
                           "--workdir", str(tmp_path)], cwd=REPO, capture_output=True, text=True,
                          timeout=300, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert proc.returncode != 0
    assert "train.stepz" in proc.stderr + proc.stdout


def test_best_checkpoint_is_an_evaluated_one(tmp_path):
    """Checkpoints every step, validation every second step: the steps saved between two
    validations carry no mIoU, so only a validated checkpoint can be "best"."""
    config = mechanics_config(**{"train.checkpoint_every": 1, "train.eval_every": 2,
                                 "train.keep": 4})
    train.run(config, tmp_path)
    ck = checkpoint_lib.Checkpointer(tmp_path / "checkpoints")
    assert ck.all_steps() == [1, 2, 3, 4]
    target = run_lib.build_run(config, abstract=True).state
    infos = {s: ck.restore(s, target)[2] for s in ck.all_steps()}
    assert infos[1]["miou"] is None and infos[3]["miou"] is None, infos
    assert isinstance(infos[2]["miou"], float) and isinstance(infos[4]["miou"], float)
    assert ck.best_step() in (2, 4)
    assert infos[ck.best_step()]["miou"] == max(infos[2]["miou"], infos[4]["miou"])
