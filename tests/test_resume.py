"""Resume == uninterrupted, bitwise, where ``test_train.py``'s resume test does not go: a
checkpoint in the middle of an epoch with random scale and flip on (the resumed part crosses the
epoch boundary, so the loader's position, shuffle and augmentation stream must all come back),
``parallel.grad_accum = 2``, and ``train.num_seeds = 2`` (vmapped seeds, one folder each).

A tiny registered conv+BN net keeps each run to a couple of seconds; what is tested (the loop,
the loader state, the checkpoint) does not depend on the network. The run is killed by the
loader raising ``KeyboardInterrupt`` when the batch after the checkpoint is fetched.
"""

from __future__ import annotations

import json
from pathlib import Path

import flax.linen as nn
import jax
import numpy as np
import pytest
from _model_helpers import StandInNet

from sfs_jax import checkpoint as checkpoint_lib
from sfs_jax import config as config_lib
from sfs_jax import models
from sfs_jax import run as run_lib
from sfs_jax.models.layers import ConvBNReLU, conv
from sfs_jax.training import train


class TinyResumeNet(StandInNet):
    @nn.compact
    def __call__(self, x, train: bool = False):
        x = ConvBNReLU(8, strides=2, axis_name=self.axis_name, dtype=self.dtype)(x, train)
        return conv(self.num_classes, 1, use_bias=True, dtype=self.dtype)(x), ()


if "tiny_resume" not in models.MODELS:
    models.register("tiny_resume")(TinyResumeNet)

# 4 scenes, batch 2: an epoch is 2 steps. Checkpoints at 3 (mid-epoch) and 6.
BASE = {
    "model.name": "tiny_resume", "model.dcrm.hidden": (4,), "model.dcrm.pool": 4,
    "data.synthetic_size": (32, 48), "data.crop": (32, 48), "data.synthetic_count": 4,
    "data.batch_size": 2, "data.scale_range": (0.5, 2.0), "data.flip": 0.5,
    "train.steps": 6, "train.warmup": 1, "train.log_every": 1, "train.eval_every": 6,
    "train.checkpoint_every": 3, "train.progress": False, "eval.num_images": 1,
    "eval.num_vis": 1,
}
CHECKPOINT = 3


class DyingLoader:
    """A train loader that raises KeyboardInterrupt on the ``kill``-th batch fetched (counted
    over every loader of the run, so that vmapped seeds die together)."""

    def __init__(self, inner, counter: dict):
        self.inner, self.counter = inner, counter

    def __iter__(self):
        for batch in self.inner:
            self.counter["n"] += 1
            if self.counter["n"] == self.counter["kill"]:
                raise KeyboardInterrupt
            yield batch

    def get_state(self):
        return self.inner.get_state()

    def set_state(self, state):
        self.inner.set_state(state)


def _config(**overrides):
    return config_lib.apply_overrides(config_lib.base_config(), {**BASE, **overrides})


def _last_state(workdir: Path, config) -> dict:
    r = run_lib.build_run(config, abstract=True)
    state, _, _ = checkpoint_lib.Checkpointer(workdir / "checkpoints").restore("last", r.state)
    return jax.device_get({"params": state.params, "batch_stats": state.batch_stats,
                           "opt_state": state.opt_state, "step": state.step})


def _losses(workdir: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows if "loss" in r}


def _assert_bitwise(a, b) -> None:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb) > 0
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _straight_and_resumed(tmp_path: Path, monkeypatch, config, num_loaders: int = 1):
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    train.run(config, straight)
    real = train.data_lib.make_train_loader
    counter = {"n": 0, "kill": num_loaders * CHECKPOINT + 1}  # the first batch after step 3
    monkeypatch.setattr(train.data_lib, "make_train_loader",
                        lambda *a, **k: DyingLoader(real(*a, **k), counter))
    with pytest.raises(KeyboardInterrupt):
        train.run(config, killed)
    monkeypatch.setattr(train.data_lib, "make_train_loader", real)
    train.run(config, killed)
    return straight, killed


def _check_run(straight: Path, killed: Path, config) -> None:
    assert checkpoint_lib.Checkpointer(killed / "checkpoints").all_steps() == [CHECKPOINT, 6]
    _assert_bitwise(_last_state(straight, config), _last_state(killed, config))
    losses, again = _losses(straight), _losses(killed)
    assert sorted(again) == list(range(1, 7))  # steps 4-6 logged once, after the resume
    assert again == losses  # bitwise: the same batches in the same order, the same updates
    assert json.loads((killed / "eval.json").read_text())["miou"] == json.loads(
        (straight / "eval.json").read_text())["miou"]


def test_resume_mid_epoch_with_scale_and_flip(tmp_path, monkeypatch):
    config = _config()
    straight, killed = _straight_and_resumed(tmp_path, monkeypatch, config)
    _check_run(straight, killed, config)


def test_augmentation_is_really_on_and_epochs_reshuffle():
    """The premise of the test above: with these settings the loader's batches vary in scale and
    flip, and the second epoch is not the first one again."""
    from sfs_jax import data as data_lib

    config = _config()
    loader = data_lib.make_train_loader(config.data, config.seed, num_steps=4)
    batches = [b["image"] for b in loader]
    assert len(batches) == 4
    plain = data_lib.make_train_loader(
        _config(**{"data.scale_range": (1.0, 1.0), "data.flip": 0.0}).data, config.seed,
        num_steps=4)
    assert any(not np.array_equal(a, b["image"]) for a, b in zip(batches, plain, strict=True))
    assert not (np.array_equal(batches[0], batches[2]) and np.array_equal(batches[1], batches[3]))


def test_resume_with_grad_accum_2(tmp_path, monkeypatch):
    config = _config(**{"parallel.grad_accum": 2})
    straight, killed = _straight_and_resumed(tmp_path, monkeypatch, config)
    _check_run(straight, killed, config)


def test_resume_with_two_vmapped_seeds(tmp_path, monkeypatch):
    config = _config(**{"train.num_seeds": 2})
    straight, killed = _straight_and_resumed(tmp_path, monkeypatch, config, num_loaders=2)
    for seed in (0, 1):
        single = run_lib.seed_configs(config)[seed]
        _check_run(straight / f"seed={seed}", killed / f"seed={seed}", single)
    assert json.loads((killed / "seeds.json").read_text())["miou"] == json.loads(
        (straight / "seeds.json").read_text())["miou"]
