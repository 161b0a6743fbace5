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


def summarize(cm: np.ndarray | jax.Array, class_names: Sequence[str],
              traversable: Sequence[bool] | None = None) -> dict[str, Any]:
    """A JSON-ready summary: ``{"miou", "iou": {name: iou}, "pixel_accuracy", "confusion"}``
(``confusion[t][p]``: pixels of true class ``t`` predicted ``p``, class-table order, so that
which classes are mistaken for which stays readable after the run), and with the class table's
``traversable`` flags its ``"traversability"`` (:func:`traversability_confusion`).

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
    out = {
        "miou": json_safe(miou),
        "iou": {name: json_safe(float(v)) for name, v in zip(class_names, iou, strict=True)},
        "pixel_accuracy": json_safe(float(np.trace(cm) / total) if total else float("nan")),
        "confusion": cm.tolist(),
    }
    if traversable is not None:
        out["traversability"] = traversability_confusion(cm, class_names, traversable)
    return out


def _share(part: float, whole: float) -> float | None:
    return float(part / whole) if whole else None


def traversability_confusion(cm: np.ndarray | jax.Array, class_names: Sequence[str],
                             traversable: Sequence[bool]) -> dict[str, Any]:
    """How often the model calls drivable what is not, the number a robot's safety rests on.

    ``unsafe``: the share of pixels of non-traversable classes (flag ``False`` in the class table:
    stairs and walls, roads, non-traversable curbs) predicted as any traversable class;
    ``unsafe_per_class`` the same per non-traversable class (``None`` where it has no pixel);
    ``lost`` the converse, traversable ground predicted non-traversable (costs a detour, not a
    fall). ``traversable`` names the classes that counted as drivable.
    """
    cm = np.asarray(cm, np.int64)
    flags = np.asarray(traversable, bool)
    if flags.shape != (len(class_names),) or cm.shape != (len(class_names),) * 2:
        raise ValueError(f"{len(flags)} traversable flags and a confusion matrix of shape "
                         f"{cm.shape} for {len(class_names)} classes")
    hazard_rows = cm[~flags]
    unsafe = hazard_rows[:, flags].sum(1)
    ground_rows = cm[flags]
    return {
        "unsafe": _share(unsafe.sum(), hazard_rows.sum()),
        "unsafe_per_class": {name: _share(u, row.sum()) for name, u, row in
                             zip(np.asarray(class_names)[~flags].tolist(), unsafe, hazard_rows,
                                 strict=True)},
        "lost": _share(ground_rows[:, ~flags].sum(), ground_rows.sum()),
        "non_traversable_pixels": int(hazard_rows.sum()),
        "traversable_pixels": int(ground_rows.sum()),
        "traversable": [n for n, f in zip(class_names, flags, strict=True) if f],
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


def traversability_of(evaluation: Mapping[str, Any],
                      traversable: Sequence[bool] | None = None) -> dict[str, Any] | None:
    """``eval.json``'s ``traversability`` section; for one written before it was kept, computed
    from its confusion matrix with the class table's ``traversable`` flags (None without)."""
    if evaluation.get("traversability") is not None:
        return dict(evaluation["traversability"])
    names, cm = labelled_confusion(evaluation)
    if cm is None or traversable is None or len(traversable) != len(names):
        return None
    return traversability_confusion(cm, names, traversable)


def metric_value(evaluation: Mapping[str, Any], metric: str) -> float | None:
    """``'miou'``, a class name of ``eval.json``'s ``iou``, ``'A→B'``: the share of class A's
    pixels predicted B (:func:`confusion_share`), or ``'unsafe'`` / ``'unsafe:CLASS'``: the
    share of non-traversable pixels (of CLASS) predicted traversable
    (:func:`traversability_confusion`). NaN / absent → None."""
    if "→" in metric:
        return confusion_share(evaluation, *metric.split("→", 1))
    if metric == "unsafe" or metric.startswith("unsafe:"):
        section = evaluation.get("traversability") or {}
        _, _, cls = metric.partition(":")
        v = section.get("unsafe") if not cls else (section.get("unsafe_per_class") or {}).get(cls)
        return None if v is None else float(v)
    v = evaluation.get("miou") if metric == "miou" else (evaluation.get("iou") or {}).get(metric)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    return float(v)
