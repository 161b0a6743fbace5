"""Evaluation scores every frame at its own resolution (``data.eval_size`` only shrinks the
network's input), records the sizes, and ``evaluate`` writes its own file next to the training's
``eval.json``. A fake engine stands in for the network: no model is compiled."""

from __future__ import annotations

import json
import types

import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax import classes, evaluation, metrics
from sfs_jax import config as config_lib
from sfs_jax import data as data_lib
from sfs_jax.training import evaluate

FRAME = (48, 64)  # the synthetic frames' own size
SMALL = (24, 32)  # what the network sees with data.eval_size
C = 11


class FakeEngine:
    """'Predicts' the red channel modulo C, at whatever size the image comes in."""

    def put_batch(self, batch):
        return {"image": np.asarray(batch["image"]), "label": np.asarray(batch["label"])}

    def eval_step(self, state, batch):
        pred = jnp.asarray(batch["image"][..., 0].astype(np.int32) % C)
        return metrics.confusion_matrix(pred, jnp.asarray(batch["label"]), C), pred

    def get_state(self, state):
        return state


def config(eval_size=()):
    return config_lib.apply_overrides(config_lib.base_config(), {
        "data.synthetic_size": FRAME, "data.synthetic_count": 12, "data.batch_size": 2,
        "data.eval_size": eval_size, "eval.num_images": 3})


def frames(cfg, n=3):
    source = data_lib.build_source(cfg.data, "val")
    return [source[i] for i in range(n)]


def test_eval_size_shrinks_the_input_but_frames_are_scored_at_their_own_size():
    whole, small = config(), config(SMALL)
    names = classes.SFS_CLASSES.names
    (full,), _ = evaluation.evaluate_group(FakeEngine(), None, whole, "val", names,
                                           num_images=3)
    (shrunk,), examples = evaluation.evaluate_group(FakeEngine(), None, small, "val", names,
                                                    num_images=3, num_vis=2)
    items = frames(whole)
    labels = np.stack([it["label"] for it in items]).astype(np.int64)
    valid = labels != classes.IGNORE
    for summary in (full, shrunk):
        cm = np.asarray(summary["confusion"])
        assert cm.sum() == valid.sum()  # every pixel of the frames' own labels, no more, no less
        assert cm.sum(1).tolist() == np.bincount(labels[valid], minlength=C).tolist()
        assert summary["scored_sizes"] == [list(FRAME)]
    assert full["input_size"] is None and shrunk["input_size"] == list(SMALL)
    # Without eval_size: the prediction on the whole frame, counted directly.
    pred = np.stack([it["image"][..., 0] for it in items]).astype(np.int64) % C
    assert full["confusion"] == evaluation.host_confusion(pred, labels, C).tolist()
    # With it: the small prediction resized back to each label (pictures at the frame's size).
    assert [e[2].shape for e in examples[0]] == [FRAME, FRAME]
    assert [e[0].shape[:2] for e in examples[0]] == [FRAME, FRAME]
    assert shrunk["confusion"] != full["confusion"]  # the input really was smaller


def test_resize_nearest_repeats_pixels_for_whole_factors():
    pred = np.arange(6).reshape(2, 3)
    assert np.array_equal(evaluation.resize_nearest(pred, (4, 6)),
                          np.kron(pred, np.ones((2, 2), int)))
    assert np.array_equal(evaluation.resize_nearest(pred, (2, 3)), pred)
    assert evaluation.resize_nearest(pred, (5, 7)).shape == (5, 7)


def test_host_confusion_matches_the_device_one():
    rng = np.random.default_rng(0)
    labels = np.where(rng.random((20, 30)) < 0.2, 255, rng.integers(0, 4, (20, 30)))
    pred = rng.integers(0, 4, (20, 30))
    device = metrics.confusion_matrix(jnp.asarray(pred), jnp.asarray(labels), 4)
    assert evaluation.host_confusion(pred, labels, 4).tolist() == np.asarray(device).tolist()


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """A workdir as training leaves it (eval.json, metrics.jsonl), its run faked."""
    cfg = config(SMALL)
    (tmp_path / "config.json").write_text(config_lib.to_json(cfg))
    trained = {"miou": 0.5, "iou": {}, "num_images": 3, "step": 4, "checkpoint": "last",
               "train_seconds": 13.0}  # after the last row: the final validation and save
    (tmp_path / "eval.json").write_text(json.dumps(trained))
    (tmp_path / "metrics.jsonl").write_text(
        json.dumps({"step": 2, "loss": 1.0, "train_seconds": 6.0}) + "\n"
        + json.dumps({"step": 4, "loss": 0.9, "train_seconds": 12.5}) + "\n"
        + json.dumps({"step": 4, "val_miou": 0.5}) + "\n")
    run = types.SimpleNamespace(config=cfg, engine=FakeEngine(),
                                state=types.SimpleNamespace(step=4),
                                class_names=classes.SFS_CLASSES.names,
                                class_table=classes.SFS_CLASSES)
    monkeypatch.setattr(evaluate.run_lib, "load_run", lambda *a, **k: run)
    return tmp_path


def test_evaluate_writes_its_own_file_and_keeps_what_training_recorded(workdir, capsys):
    before = (workdir / "eval.json").read_text()
    assert evaluate.main(["--workdir", str(workdir), "--checkpoint", "last",
                          "--num-images", "3"]) == 0
    assert (workdir / "eval.json").read_text() == before
    own = json.loads((workdir / "eval_val.json").read_text())
    assert own["step"] == 4 and own["train_seconds"] == 13.0 and own["checkpoint"] == "last"
    assert evaluate.train_seconds_at(workdir, 2) == 6.0  # an earlier step: its metrics row
    assert evaluate.train_seconds_at(workdir, 3) is None
    assert own["input_size"] == list(SMALL) and own["scored_sizes"] == [list(FRAME)]
    assert set(own["traversability"]["unsafe_per_class"]) == {
        "Non-traversable", "Asphalt road", "Non-traversable curb"}
    out = capsys.readouterr().out
    assert "predicted traversable" in out and "all non-traversable" in out
    assert "scored at 48×64, the network seeing 24×32" in out
    assert "eval_val.json" in out


def test_evaluate_help_says_what_resolution_it_scores_at(capsys):
    with pytest.raises(SystemExit):
        evaluate.main(["--help"])
    text = " ".join(capsys.readouterr().out.replace("`", "").split())
    assert "full-resolution" not in text
    assert "every frame scored at its own resolution" in text
    assert "only shrinks the network's input" in text and "never touches eval.json" in text
