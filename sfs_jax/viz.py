"""Pictures a user would rather look at than read: colour-coded masks, overlays, training curves,
per-class IoU bars and image | ground truth | prediction grids. Matplotlib with the Agg backend
only, so everything works headless (robots, CI, remote servers).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

IGNORE_COLOR = (0, 0, 0)


def colorize(label: np.ndarray, colors: np.ndarray, ignore: int = 255) -> np.ndarray:
    """Class ids (H×W) → RGB uint8 image using the class table's colours; ignore → black."""
    label = np.asarray(label)
    palette = np.zeros((256, 3), np.uint8)
    palette[: len(colors)] = np.asarray(colors, np.uint8)
    palette[ignore] = IGNORE_COLOR
    return palette[label.astype(np.uint8)]


def overlay(image: np.ndarray, label: np.ndarray, colors: np.ndarray, alpha: float = 0.5,
            ignore: int = 255) -> np.ndarray:
    """Blend a colour-coded mask onto an RGB uint8 frame (ignored pixels keep the frame)."""
    mask = colorize(label, colors, ignore).astype(np.float32)
    out = image.astype(np.float32)
    keep = (np.asarray(label) != ignore)[..., None]
    out = np.where(keep, (1 - alpha) * out + alpha * mask, out)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _save(fig: plt.Figure, out_path: str | Path, dpi: int) -> Path:
    """Write ``fig`` (creating the folder) and free it: figures are never left open."""
    fig.tight_layout()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=dpi)
    plt.close(fig)
    return out_path


def read_metrics(path: str | Path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            rows.append(json.loads(line))
    return rows


def plot_training_curves(metrics_path: str | Path, out_path: str | Path) -> Path:
    """Loss, learning rate and validation mIoU against the step, from ``metrics.jsonl``."""
    rows = read_metrics(metrics_path)
    train = [r for r in rows if "loss" in r]
    val = [r for r in rows if "val_miou" in r]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    if train:
        steps = [r["step"] for r in train]
        axes[0].plot(steps, [r["loss"] for r in train], label="loss")
        if "aux_loss" in train[0]:
            axes[0].plot(steps, [r.get("main_loss", np.nan) for r in train], label="main loss",
                         alpha=0.7)
        axes[0].set_yscale("log")
        axes[0].legend()
        axes[1].plot(steps, [r.get("lr", np.nan) for r in train])
    if val:
        axes[2].plot([r["step"] for r in val], [100 * r["val_miou"] for r in val], marker="o")
    for ax, title in zip(axes, ("training loss", "learning rate", "validation mIoU (%)"),
                         strict=True):
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    return _save(fig, out_path, dpi=110)


def plot_class_iou(iou: Mapping[str, float | None], out_path: str | Path,
                   title: str = "per-class IoU", colors: np.ndarray | None = None) -> Path:
    """Horizontal bars of IoU per class (absent classes shown as 'n/a')."""
    names = list(iou)
    values = [np.nan if iou[n] is None else 100 * float(iou[n]) for n in names]
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(names) + 1.2))
    bar_colors = None
    if colors is not None:
        bar_colors = [tuple(np.asarray(c) / 255.0) for c in colors[: len(names)]]
    y = np.arange(len(names))
    ax.barh(y, np.nan_to_num(values), color=bar_colors, edgecolor="black", linewidth=0.5)
    for i, v in enumerate(values):
        ax.text(0.5 if math.isnan(v) else v + 0.5, i, "n/a" if math.isnan(v) else f"{v:.1f}",
                va="center", fontsize=8)
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_xlim(0, 105)
    ax.set_xlabel("IoU (%)")
    ax.set_title(title)
    return _save(fig, out_path, dpi=110)


def plot_prediction_grid(images: Sequence[np.ndarray], labels: Sequence[np.ndarray],
                         predictions: Sequence[np.ndarray], colors: np.ndarray,
                         out_path: str | Path, ignore: int = 255) -> Path:
    """Rows of image | ground truth | prediction."""
    n = len(images)
    fig, axes = plt.subplots(n, 3, figsize=(9, 2.6 * n), squeeze=False)
    for i in range(n):
        panels = (images[i], colorize(labels[i], colors, ignore), colorize(predictions[i], colors,
                                                                          ignore))
        for j, (panel, title) in enumerate(zip(panels, ("image", "ground truth", "prediction"),
                                               strict=True)):
            axes[i, j].imshow(panel)
            axes[i, j].set_axis_off()
            if i == 0:
                axes[i, j].set_title(title)
    return _save(fig, out_path, dpi=100)
