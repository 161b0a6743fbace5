"""Pictures a user would rather look at than read: colour-coded masks, overlays, training curves,
per-class IoU bars and image | ground truth | prediction grids. Matplotlib with the Agg backend
only, so everything works headless (robots, CI, remote servers).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

IGNORE_COLOR = (0, 0, 0)  # the colour of ignored pixels unless a class uses one near it
# Neutral colours tried in turn for ignored pixels: the first far from every class colour wins.
_IGNORE_CANDIDATES = ((0, 0, 0), (64, 64, 64), (255, 255, 255), (128, 128, 128), (255, 0, 255),
                      (0, 255, 255), (96, 0, 48), (0, 48, 96))
_DISTINCT = 60.0  # RGB distance below which two swatches read as one colour


def ignore_color(colors: np.ndarray, preferred: Sequence[int] | None = None
                 ) -> tuple[int, int, int]:
    """The colour drawn for ignored pixels: ``preferred`` (a table's ``ignore_color``) or the
    first neutral colour that no class colour is near, so an ignored pixel never reads as a
    class (the SFS table's class 0 is black, so its ignored pixels are dark grey)."""
    colors = np.asarray(colors, np.float64).reshape(-1, 3)

    def gap(c: Sequence[int]) -> float:
        return float(np.min(np.linalg.norm(colors - np.asarray(c, np.float64), axis=1),
                            initial=np.inf))

    if preferred is not None and gap(preferred) >= _DISTINCT:
        return tuple(int(v) for v in preferred)
    best = max(_IGNORE_CANDIDATES, key=gap)
    return next((c for c in _IGNORE_CANDIDATES if gap(c) >= _DISTINCT), best)


def colorize(label: np.ndarray, colors: np.ndarray, ignore: int = 255,
             ignore_rgb: Sequence[int] | None = None) -> np.ndarray:
    """Class ids (H×W) → RGB uint8 image using the class table's colours; ignored pixels get
    ``ignore_rgb`` (default :func:`ignore_color`), ids outside the table black."""
    label = np.asarray(label)
    palette = np.zeros((256, 3), np.uint8)
    palette[: len(colors)] = np.asarray(colors, np.uint8)
    palette[ignore] = ignore_color(colors) if ignore_rgb is None else ignore_rgb
    return palette[label.astype(np.uint8)]


def overlay(image: np.ndarray, label: np.ndarray, colors: np.ndarray, alpha: float = 0.5,
            ignore: int = 255) -> np.ndarray:
    """Blend a colour-coded mask onto an RGB uint8 frame (ignored pixels keep the frame)."""
    mask = colorize(label, colors, ignore).astype(np.float32)
    out = image.astype(np.float32)
    keep = (np.asarray(label) != ignore)[..., None]
    out = np.where(keep, (1 - alpha) * out + alpha * mask, out)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def save_figure(fig: plt.Figure, out_path: str | Path, dpi: int, layout: bool = True) -> Path:
    """Write ``fig`` (creating the folder) through a temporary file and a rename, and free it:
    a crash mid-write never leaves a half-written picture, and figures are never left open."""
    if layout:
        fig.tight_layout()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.stem}.tmp{out_path.suffix}")
    try:
        fig.savefig(tmp, dpi=dpi)
        tmp.replace(out_path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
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
    return save_figure(fig, out_path, dpi=110)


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
    return save_figure(fig, out_path, dpi=110)


def class_legend(fig: plt.Figure, names: Sequence[str], colors: np.ndarray, ncol: int = 4,
                 ignore_present: bool = False) -> None:
    """A legend below the panels: one colour patch and ``id name`` per class, and the ignore
    swatch (in :func:`ignore_color`) only when ignored pixels are shown."""
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=np.asarray(c) / 255.0, edgecolor="0.4", label=f"{i} {n}")
               for i, (n, c) in enumerate(zip(names, colors, strict=False))]
    if ignore_present:
        handles.append(Patch(facecolor=np.array(ignore_color(colors)) / 255.0, edgecolor="0.4",
                             label="ignore (255)"))
    fig.legend(handles=handles, loc="lower center", ncol=min(ncol, len(handles)), fontsize=8,
               frameon=False)


def plot_prediction_grid(images: Sequence[np.ndarray], labels: Sequence[np.ndarray],
                         predictions: Sequence[np.ndarray], colors: np.ndarray,
                         out_path: str | Path, ignore: int = 255,
                         names: Sequence[str | None] | None = None,
                         class_names: Sequence[str] | None = None) -> Path:
    """Rows of image | ground truth | prediction, each row titled with its file ``names``, and a
    legend of the classes' colours and ``class_names`` below."""
    n = len(images)
    ignored = any(bool((np.asarray(a) == ignore).any()) for a in [*labels, *predictions])
    legend_rows = 0 if class_names is None else math.ceil((len(class_names) + ignored) / 4)
    legend_in = 0.25 * legend_rows + 0.2 * bool(legend_rows)
    height = 2.6 * n + legend_in
    fig, axes = plt.subplots(n, 3, figsize=(9, height), squeeze=False)
    for i in range(n):
        panels = (images[i], colorize(labels[i], colors, ignore), colorize(predictions[i], colors,
                                                                          ignore))
        for j, (panel, title) in enumerate(zip(panels, ("image", "ground truth", "prediction"),
                                               strict=True)):
            axes[i, j].imshow(panel)
            axes[i, j].set_axis_off()
            if i == 0:
                axes[i, j].set_title(title)
        if names is not None and names[i]:
            axes[i, 0].text(0, -0.04, str(names[i]), transform=axes[i, 0].transAxes,
                            fontsize=8, va="top", ha="left")
    if class_names is not None:
        class_legend(fig, class_names, colors, ignore_present=ignored)
        fig.tight_layout(rect=(0, legend_in / height, 1, 1))
    return save_figure(fig, out_path, dpi=100, layout=class_names is None)


def legend_strip(ids: np.ndarray, names: Sequence[str], colors: np.ndarray, width: int,
                 ignore: int = 255, *, every: bool = False, ignore_name: str | None = None,
                 ignore_rgb: Sequence[int] | None = None) -> np.ndarray:
    """An RGB uint8 strip ``width`` wide listing the classes present in ``ids`` (``every``: all
    of them, in table order), each as colour box, name and share of the frame, to put under a
    picture. With ``ignore_name``, pixels of value ``ignore`` get an entry too when present."""
    import cv2

    counts = np.bincount(np.asarray(ids).ravel(), minlength=256)
    listed = range(len(names)) if every else [int(c) for c in np.argsort(-counts[: len(names)])
                                               if counts[c] > 0]
    entries = [(tuple(int(v) for v in colors[c]), names[c], int(counts[c])) for c in listed]
    if ignore_name is not None and counts[ignore] > 0:
        rgb = ignore_color(colors) if ignore_rgb is None else tuple(int(v) for v in ignore_rgb)
        entries.append((rgb, ignore_name, int(counts[ignore])))
    total = max(int(counts[: len(names)].sum()) + (counts[ignore] if ignore_name else 0), 1)
    texts = [f"{name} {_share(100 * n / total)}" for _, name, n in entries]
    scale = max(0.35, min(1.0, width / 1280))
    line_h = int(round(22 * scale)) + 4
    item_w = max((cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, 1)[0][0]
                  for t in texts), default=0) + line_h + 12
    per_row = max(1, width // max(item_w, 1))
    rows = max(1, math.ceil(len(texts) / per_row))
    strip = np.full((rows * line_h + 4, width, 3), 255, np.uint8)
    for k, ((rgb, _, _), text) in enumerate(zip(entries, texts, strict=True)):
        r, col = divmod(k, per_row)
        x, y = 4 + col * item_w, 2 + r * line_h
        box = line_h - 6
        cv2.rectangle(strip, (x, y + 2), (x + box, y + 2 + box), rgb, -1)
        cv2.rectangle(strip, (x, y + 2), (x + box, y + 2 + box), (90, 90, 90), 1)
        cv2.putText(strip, text, (x + box + 5, y + box), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def _share(percent: float) -> str:
    return "0%" if percent == 0 else f"{percent:.0f}%" if percent >= 1 else "<1%"


def with_legend(rgb: np.ndarray, ids: np.ndarray, names: Sequence[str],
                colors: np.ndarray, **options: Any) -> np.ndarray:
    """``rgb`` (an overlay, a map) with :func:`legend_strip` of ``ids`` stacked below
    (``options``: its keyword arguments)."""
    return np.concatenate([rgb, legend_strip(ids, names, colors, rgb.shape[1], **options)],
                          axis=0)


def write_eval_pictures(plots: str | Path, result: Mapping, examples: Sequence[tuple],
                        table: object, metrics_path: str | Path | None = None,
                        tag: str = "") -> list[Path]:
    """The pictures of one evaluation in ``plots``: per-class IoU bars, the prediction grid of
    ``examples`` ((image, label, prediction[, name]) tuples) and, with ``metrics_path``, the
    training curves. ``tag`` ('_test') keeps another split's pictures apart."""
    plots = Path(plots)
    out = []
    if metrics_path is not None:
        out.append(plot_training_curves(metrics_path, plots / "training_curves.png"))
    miou = result.get("miou")
    title = (f"{result.get('split', '')} IoU per class"
             + (f" (mIoU {100 * miou:.1f}%)" if miou is not None else ""))
    out.append(plot_class_iou(result["iou"], plots / f"class_iou{tag}.png",
                              colors=table.colors, title=title))
    if examples:
        out.append(plot_prediction_grid(
            [e[0] for e in examples], [e[1] for e in examples], [e[2] for e in examples],
            table.colors, plots / f"predictions{tag}.png",
            names=[e[3] if len(e) > 3 else None for e in examples],
            class_names=table.names))
    return out
