"""Confusion matrix / IoU / mIoU against a per-class NumPy reference."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax.metrics import (
    confusion_matrix,
    iou_from_confusion,
    iou_from_confusion_jnp,
    metric_value,
    summarize,
    traversability_confusion,
    traversability_of,
)
from sfs_jax.timing import Timer, time_fn

C = 6


def _random(seed, shape=(3, 10, 14)):
    """Random labels/predictions where class 4 never occurs (neither truth nor prediction) and
    class 5 only in the prediction; ~25% of pixels ignored."""
    rng = np.random.default_rng(seed)
    labels = rng.choice([0, 1, 2, 3], size=shape)
    pred = rng.choice([0, 1, 2, 3, 5], size=shape)
    labels = np.where(rng.random(shape) < 0.25, 255, labels)
    return pred.astype(np.int32), labels.astype(np.int32)


def iou_ref(pred, labels, num_classes):
    valid = labels != 255
    p, t = pred[valid], labels[valid]
    ious = []
    for c in range(num_classes):
        inter = np.sum((p == c) & (t == c))
        union = np.sum((p == c) | (t == c))
        ious.append(inter / union if union else np.nan)
    return np.array(ious)


def test_confusion_matrix_counts_and_ignores():
    pred, labels = _random(0)
    cm = np.asarray(jax.jit(confusion_matrix, static_argnums=2)(pred, labels, C))
    assert cm.dtype == np.int32 and cm.shape == (C, C)
    valid = labels != 255
    ref = np.zeros((C, C), np.int64)
    np.add.at(ref, (labels[valid], pred[valid]), 1)
    np.testing.assert_array_equal(cm, ref)
    assert cm.sum() == valid.sum()


def test_iou_and_miou_match_reference_with_absent_classes():
    pred, labels = _random(1)
    cm = confusion_matrix(pred, labels, C)
    iou, miou = iou_from_confusion(cm)
    ref = iou_ref(pred, labels, C)
    np.testing.assert_allclose(iou, ref, rtol=1e-12)  # NaNs compare equal in assert_allclose
    assert np.isnan(iou[4]) and iou[5] == 0.0  # absent from both vs predicted-only
    assert miou == pytest.approx(np.nanmean(ref))
    iou_j, miou_j = iou_from_confusion_jnp(cm)
    np.testing.assert_allclose(iou_j, ref, rtol=1e-6)
    np.testing.assert_allclose(miou_j, np.nanmean(ref), rtol=1e-6)


def test_confusion_accumulates_over_batches():
    (p1, l1), (p2, l2) = _random(2), _random(3)
    cm = np.asarray(confusion_matrix(p1, l1, C), np.int64) + np.asarray(confusion_matrix(p2, l2, C))
    ref = iou_ref(np.concatenate([p1, p2]), np.concatenate([l1, l2]), C)
    np.testing.assert_allclose(iou_from_confusion(cm)[0], ref, rtol=1e-12)


def test_summarize_is_strict_json_with_none_for_absent():
    pred, labels = _random(4)
    names = [f"c{i}" for i in range(C)]
    out = summarize(confusion_matrix(pred, labels, C), names)
    text = json.dumps(out, allow_nan=False)  # would raise on NaN
    back = json.loads(text)
    assert back["iou"]["c4"] is None and back["iou"]["c5"] == 0.0
    ref = iou_ref(pred, labels, C)
    assert back["miou"] == pytest.approx(np.nanmean(ref))
    assert back["iou"]["c0"] == pytest.approx(ref[0])
    valid = labels != 255
    assert back["pixel_accuracy"] == pytest.approx(np.mean(pred[valid] == labels[valid]))
    for t, p in ((0, 0), (1, 2), (3, 0)):  # confusion[t][p]: true t predicted p, ignore left out
        assert back["confusion"][t][p] == int(np.sum((labels == t) & (pred == p)))
    empty = summarize(np.zeros((C, C)), names)
    assert empty["miou"] is None and empty["pixel_accuracy"] is None
    with pytest.raises(ValueError, match="class names"):
        summarize(np.zeros((C, C)), names[:-1])


def test_time_fn_and_timer_report_consistent_numbers():
    f = jax.jit(lambda x: x @ x)
    stats = time_fn(f, jnp.ones((8, 8)), warmup=1, runs=3)
    assert set(stats) == {"median", "mean", "min", "max", "runs"}
    assert 0.0 < stats["min"] <= stats["median"] <= stats["max"] and stats["runs"] == 3
    with Timer() as t:
        jax.block_until_ready(f(jnp.ones((8, 8))))
    assert t.seconds > 0.0


def test_traversability_confusion_by_hand():
    """Classes: 0 stairs (not traversable), 1 sidewalk, 2 curb (not traversable), 3 grass."""
    names, flags = ["stairs", "sidewalk", "curb", "grass"], [False, True, False, True]
    cm = np.array([[6, 3, 0, 1],   # 10 stair pixels: 3 + 1 called drivable
                   [1, 8, 1, 0],   # 10 sidewalk pixels: 2 called not drivable
                   [0, 1, 4, 0],   # 5 curb pixels: 1 called drivable
                   [0, 0, 0, 5]])
    out = traversability_confusion(cm, names, flags)
    assert out["unsafe"] == pytest.approx(5 / 15)
    assert out["unsafe_per_class"] == {"stairs": pytest.approx(0.4), "curb": pytest.approx(0.2)}
    assert out["lost"] == pytest.approx(2 / 15)
    assert out["non_traversable_pixels"] == 15 and out["traversable_pixels"] == 15
    assert out["traversable"] == ["sidewalk", "grass"]
    # Stored in a summary beside mIoU, read back by name, computed for older files.
    summary = json.loads(json.dumps(summarize(cm, names, flags), allow_nan=False))
    assert summary["traversability"] == json.loads(json.dumps(out))
    assert metric_value(summary, "unsafe") == pytest.approx(1 / 3)
    assert metric_value(summary, "unsafe:curb") == pytest.approx(0.2)
    older = {k: v for k, v in summary.items() if k != "traversability"}
    assert metric_value(older, "unsafe") is None and traversability_of(older) is None
    assert traversability_of(older, flags)["unsafe"] == pytest.approx(1 / 3)
    absent = traversability_confusion(np.diag([0, 3, 0, 2]), names, flags)
    assert absent["unsafe"] is None and absent["unsafe_per_class"]["curb"] is None
    with pytest.raises(ValueError, match="4 classes"):
        traversability_confusion(cm, names, flags[:3])
    from sfs_jax.evaluation import format_table

    table = format_table(summary).splitlines()
    assert "predicted traversable" in table[-4]
    assert table[-3].split() == ["stairs", "40.00"] and table[-2].split() == ["curb", "20.00"]
    assert table[-1].split()[-1] == "33.33"
