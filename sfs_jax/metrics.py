"""Evaluation metrics: confusion matrix, IoU, mIoU, and reading them back from an ``eval.json``.

Convention: ``cm[t, p]`` counts pixels of true class ``t`` predicted as ``p``. The confusion matrix
is built on the device (jit-able, int32 per batch) and accumulated on the host in int64, where a
long evaluation cannot overflow; IoUs are computed from the accumulated matrix.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sfs_jax.files import json_safe

IGNORE = 255


def confusion_matrix(pred: jax.Array, labels: jax.Array, num_classes: int,
                     ignore: int = IGNORE) -> jax.Array:
    """``[C, C]`` int32 counts of (truth, prediction) over pixels whose label is in ``[0, C)``.

    Pixels labelled ``ignore`` (or any other value outside the class range) are not counted;
    predictions are assumed to be in range (they come from an argmax over C logits).
    """
    if pred.shape != labels.shape:
        raise ValueError(f"pred {pred.shape} and labels {labels.shape} must have the same shape")
    c = int(num_classes)
    labels = labels.astype(jnp.int32).ravel()
    pred = pred.astype(jnp.int32).ravel()
    valid = (labels != ignore) & (labels >= 0) & (labels < c)
    index = jnp.where(valid, labels * c + pred, 0)
    counts = jnp.bincount(index, weights=valid.astype(jnp.int32), length=c * c)
    return counts.astype(jnp.int32).reshape(c, c)


def iou_from_confusion(cm: np.ndarray | jax.Array) -> tuple[np.ndarray, float]:
    """Per-class IoU (NaN where a class is absent from both truth and prediction) and the mIoU.

    mIoU is the mean over the classes that are not NaN (NaN if every class is absent). Host-side,
    in float64.
    """
    cm = np.asarray(cm, dtype=np.float64)
    tp = np.diag(cm)
    union = cm.sum(0) + cm.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, tp / union, np.nan)
    miou = float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")
    return iou, miou


def iou_from_confusion_jnp(cm: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``iou_from_confusion`` on the device (float32), e.g. for in-graph validation summaries."""
    cm = cm.astype(jnp.float32)
    tp = jnp.diag(cm)
    union = cm.sum(0) + cm.sum(1) - tp
    iou = jnp.where(union > 0, tp / jnp.maximum(union, 1.0), jnp.nan)
    return iou, jnp.nanmean(iou)


def summarize(cm: np.ndarray | jax.Array, class_names: Sequence[str]) -> dict[str, Any]:
    """A JSON-ready summary: ``{"miou", "iou": {name: iou}, "pixel_accuracy", "confusion"}``
(``confusion[t][p]``: pixels of true class ``t`` predicted ``p``, class-table order, so that
which classes are mistaken for which stays readable after the run).

    A class absent from both truth and prediction has no IoU: it is reported as ``None`` (JSON
    ``null``), never NaN, so the output is valid strict JSON. ``miou`` is ``None`` only when every
    class is absent (e.g. an empty evaluation).
    """
    cm = np.asarray(cm, dtype=np.int64)
    if cm.shape != (len(class_names), len(class_names)):
        raise ValueError(
            f"confusion matrix of shape {cm.shape} does not match {len(class_names)} class names"
        )
    iou, miou = iou_from_confusion(cm)
    total = cm.sum()
    return {
        "miou": json_safe(miou),
        "iou": {name: json_safe(float(v)) for name, v in zip(class_names, iou, strict=True)},
        "pixel_accuracy": json_safe(float(np.trace(cm) / total) if total else float("nan")),
        "confusion": cm.tolist(),
    }


# ------------------------------------------------------------ reading an eval.json summary


def labelled_confusion(evaluation: Mapping[str, Any]) -> tuple[list[str], np.ndarray | None]:
    """``eval.json``'s class names (the order of its ``iou``) and its confusion matrix (rows
    true, columns predicted), ``None`` for an evaluation written before it was kept."""
    names, cm = list(evaluation.get("iou") or {}), evaluation.get("confusion")
    if cm is None:
        return names, None
    cm = np.asarray(cm, np.float64)
    if cm.shape != (len(names), len(names)):
        raise ValueError(f"confusion of shape {cm.shape} for {len(names)} classes")
    return names, cm


def confusion_share(evaluation: Mapping[str, Any], truth: str, predicted: str) -> float | None:
    """Share of the ``truth`` pixels predicted ``predicted`` (``eval.json``'s ``confusion``, in
    the order of its ``iou``); None without a confusion matrix or a ``truth`` pixel."""
    names, cm = labelled_confusion(evaluation)
    if cm is None or truth not in names or predicted not in names:
        return None
    row = cm[names.index(truth)]
    return float(row[names.index(predicted)] / row.sum()) if row.sum() else None


def metric_value(evaluation: Mapping[str, Any], metric: str) -> float | None:
    """``'miou'``, a class name of ``eval.json``'s ``iou``, or ``'A→B'``: the share of class A's
    pixels predicted B (:func:`confusion_share`). NaN / absent → None."""
    if "→" in metric:
        return confusion_share(evaluation, *metric.split("→", 1))
    v = evaluation.get("miou") if metric == "miou" else (evaluation.get("iou") or {}).get(metric)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    return float(v)
