"""Evaluation on a split: single-scale confusion matrices → IoU per class, mIoU and the
traversability safety figure, for one run or several vmapped seeds.

Every frame is scored at its own resolution, the paper's metric: ``data.eval_size`` (h, w) only
shrinks what the network sees (a CPU's budget), and its predictions are resized back to each
label's size (nearest) before they are counted. Without ``data.eval_size`` the network sees the
whole frame and the confusion matrix is built on the device. The summary records both sizes
(``input_size``, ``scored_sizes``).
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from tqdm import tqdm

from sfs_jax import data as data_lib
from sfs_jax import files, metrics
from sfs_jax.classes import IGNORE
from sfs_jax.data import transforms

MAX_SIZES_RECORDED = 10  # distinct label sizes listed in a summary


def input_size(data_config: Any) -> tuple[int, int] | None:
    """``data.eval_size`` as (h, w), None for each frame's own size."""
    size = tuple(int(v) for v in (data_config.eval_size or ()))
    if size and len(size) != 2:
        raise ValueError(f"config key 'data.eval_size' must be () or (h, w), got {size}")
    return (size[0], size[1]) if size else None


def resize_nearest(pred: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A class map ``[h, w]`` at ``size`` = (H, W), each pixel taking the class of the input
    pixel whose area holds its centre."""
    h, w = pred.shape
    rows = np.minimum(((np.arange(size[0]) + 0.5) * h / size[0]).astype(np.intp), h - 1)
    cols = np.minimum(((np.arange(size[1]) + 0.5) * w / size[1]).astype(np.intp), w - 1)
    return pred[rows[:, None], cols[None, :]]


def host_confusion(pred: np.ndarray, label: np.ndarray, num_classes: int) -> np.ndarray:
    """``[C, C]`` int64 counts like :func:`metrics.confusion_matrix`, on the host."""
    label = np.asarray(label).astype(np.int64).ravel()
    pred = np.asarray(pred).astype(np.int64).ravel()
    valid = (label != IGNORE) & (label >= 0) & (label < num_classes)
    index = label[valid] * num_classes + pred[valid]
    return np.bincount(index, minlength=num_classes * num_classes).reshape(num_classes,
                                                                           num_classes)


def _full_size_batches(data_config: Any, split: str, size: tuple[int, int], source: Any,
                       num_images: int) -> Iterator[dict[str, Any]]:
    """Batches of network inputs at ``size`` with each frame's own label (``labels``) and image
    (``frames``): the frames read whole, one at a time, grouped by ``data.batch_size``."""
    whole = ml_collections.ConfigDict(data_config.to_dict())
    whole.eval_size = ()
    per_host = max(1, int(data_config.batch_size) // jax.process_count())
    items: list[dict[str, Any]] = []
    frames = data_lib.eval_batches(whole, split, process_index=jax.process_index(),
                                   process_count=jax.process_count(), batch_size=1,
                                   num_images=num_images, source=source)
    for frame in frames:
        items.append({k: v[0] for k, v in frame.items()})
        if len(items) == per_host:
            yield _network_batch(items, size)
            items = []
    if items:
        yield _network_batch(items, size)


def _network_batch(items: list[dict[str, Any]], size: tuple[int, int]) -> dict[str, Any]:
    images = [transforms.resize({"image": it["image"], "label": it["label"]}, size)["image"]
              for it in items]
    return {"image": np.stack(images), "label": np.full((len(items), *size), IGNORE, np.int32),
            "name": [it["name"] for it in items], "labels": [it["label"] for it in items],
            "frames": [it["image"] for it in items]}


def split_batches(data_config: Any, split: str, num_images: int = 0
                  ) -> tuple[int, Iterator[dict[str, Any]]]:
    """The split's frame count (``num_images`` > 0 caps it) and this process's network batches:
    at each frame's own size, or at ``data.eval_size`` with each frame's own label in
    ``labels`` (and image in ``frames``). Together the processes cover exactly those frames."""
    size = input_size(data_config)
    source = data_lib.build_source(data_config, split)
    count = len(source) if num_images <= 0 else min(num_images, len(source))
    if size is None:
        batches = data_lib.eval_batches(data_config, split, process_index=jax.process_index(),
                                        process_count=jax.process_count(),
                                        num_images=num_images, source=source)
    else:
        batches = _full_size_batches(data_config, split, size, source, num_images)
    return count, batches


def frame_predictions(engine: Any, state: Any, config: Any, split: str, *,
                      num_images: int = 0, progress: bool = False
                      ) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """``(name, label, prediction)`` of every frame of ``split`` this process evaluates, the
    prediction (class ids) at the label's own size, exactly as :func:`evaluate_group` counts
    it (``data.eval_size`` shrinks only the network's input)."""
    count, batches = split_batches(config.data, split, num_images)
    bar = tqdm(total=-(-count // jax.process_count()), desc=f"predict {split}", unit="img",
               disable=not progress, leave=False, dynamic_ncols=True)
    for batch in batches:
        _, pred = engine.eval_step(state, engine.put_batch(batch))
        labels = batch.get("labels", list(batch["label"]))
        preds = _local_predictions(pred, len(labels), vmapped=False)[0]
        for name, label, p in zip(batch["name"], labels, preds, strict=True):
            if name is not None:  # not a padding frame
                label = np.asarray(label)
                yield name, label, resize_nearest(np.asarray(p), label.shape)
        bar.update(len(batch["name"]))
    bar.close()


def _all_processes_sum(cm: np.ndarray) -> np.ndarray:
    if jax.process_count() == 1:
        return cm
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(cm)).sum(0)


class _Counts:
    """A split's confusion matrices, one per seed: summed on the device while the network sees
    the labels' own size, else counted on the host from predictions resized to each label."""

    def __init__(self, num_seeds: int, num_classes: int, on_host: bool) -> None:
        self.num_seeds, self.num_classes, self.on_host = num_seeds, num_classes, on_host
        self.device = jnp.zeros((num_seeds, num_classes, num_classes), jnp.int32)
        self.host = np.zeros((num_seeds, num_classes, num_classes), np.int64)

    def add(self, cm: Any, pred: Any, labels: list[np.ndarray], need_predictions: bool
            ) -> list[list[np.ndarray]] | None:
        """Count one batch; its predictions per seed at the labels' size when asked for (or
        needed for counting), else None (they stay on the device)."""
        vmapped = self.num_seeds > 1
        if not self.on_host:
            self.device = self.device + (cm if vmapped else cm[None])
            if not need_predictions:
                return None
        preds = _local_predictions(pred, len(labels), vmapped)
        if self.on_host:
            preds = [[resize_nearest(p, lab.shape) for p, lab in zip(row, labels, strict=True)]
                     for row in preds]
            for s in range(self.num_seeds):
                for p, lab in zip(preds[s], labels, strict=True):
                    self.host[s] += host_confusion(p, lab, self.num_classes)
        return preds

    def total(self) -> np.ndarray:
        if self.on_host:
            return _all_processes_sum(self.host)
        return np.asarray(jax.device_get(self.device)).astype(np.int64)


def evaluate_group(engine: Any, state: Any, config: Any, split: str, class_names: list[str], *,
                   num_seeds: int = 1, num_images: int = 0, num_vis: int = 0,
                   progress: bool = False) -> tuple[list[dict], list[list[tuple]]]:
    """Evaluate one run, or ``num_seeds`` vmapped runs (``seeds.SeedEngine``), on a split, each
    frame at its own resolution (see the module docstring).

    Returns one summary per seed and, per seed, up to ``num_vis`` (image, label, prediction,
    name) examples for the picture grid, spread evenly over the split (:func:`spread`), not its
    first images, at the frames' own size.
    """
    size = input_size(config.data)
    counts = _Counts(num_seeds, len(class_names), on_host=size is not None)
    examples: list[list[tuple]] = [[] for _ in range(num_seeds)]
    scored: set[tuple[int, int]] = set()
    start = time.perf_counter()
    count, batches = split_batches(config.data, split, num_images)
    wanted = set(spread(count, num_vis))
    position = jax.process_index()  # global index of the next image this process evaluates
    bar = tqdm(total=-(-count // jax.process_count()), desc=f"eval {split}", unit="img",
               disable=not progress, leave=False, dynamic_ncols=True)
    for batch in batches:
        cm, pred = engine.eval_step(state, engine.put_batch(batch))
        bar.update(len(batch["name"]))
        labels = batch.get("labels", list(batch["label"]))
        frames = batch.get("frames", list(batch["image"]))
        names = batch["name"]
        scored.update(lab.shape for lab, n in zip(labels, names, strict=True) if n is not None)
        take = []
        for i, name in enumerate(names):
            if name is not None and position in wanted:
                take.append(i)
            position += jax.process_count()
        preds = counts.add(cm, pred, labels, need_predictions=bool(take))
        for s in range(num_seeds if take else 0):
            examples[s].extend((np.asarray(frames[i]), np.asarray(labels[i]), preds[s][i],
                                names[i]) for i in take)
    bar.close()
    confusion = counts.total()
    traversable = _traversable_flags(config.data, class_names)
    sizes = [[int(h), int(w)] for h, w in sorted(scored)][:MAX_SIZES_RECORDED]
    seconds = round(time.perf_counter() - start, 3)
    summaries = []
    for s in range(num_seeds):
        summary = metrics.summarize(confusion[s], class_names, traversable)
        summary.update(num_images=int(count), split=split, seconds=seconds,
                       input_size=list(size) if size else None, scored_sizes=sizes)
        summaries.append(summary)
    return summaries, examples


def _local_predictions(pred: Any, rows: int, vmapped: bool) -> list[list[np.ndarray]]:
    """This process's rows of the gathered predictions, per seed: ``[seed][row] -> [h, w]``."""
    pred = np.asarray(jax.device_get(pred))
    pred = pred if vmapped else pred[None]
    first = jax.process_index() * rows if jax.process_count() > 1 else 0
    return [[pred[s, first + i] for i in range(rows)] for s in range(pred.shape[0])]


def _traversable_flags(data_config: Any, class_names: list[str]) -> list[bool] | None:
    """The class table's ``traversable`` flags, when its names are those evaluated."""
    table = data_lib.class_table(data_config)
    return table.traversable.tolist() if list(table.names) == list(class_names) else None


def evaluate_split(engine: Any, state: Any, config: Any, split: str, class_names: list[str], *,
                   num_images: int = 0, num_vis: int = 0, progress: bool = False
                   ) -> tuple[dict, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """``evaluate_group`` for a single run: its summary and examples."""
    summaries, examples = evaluate_group(engine, state, config, split, class_names,
                                         num_images=num_images, num_vis=num_vis,
                                         progress=progress)
    return summaries[0], examples[0]


def spread(count: int, num: int) -> list[int]:
    """``num`` indices spread evenly over ``0 … count − 1`` (first and last included), so a
    picture grid shows the whole split, not its first few (often near-identical) frames."""
    num = min(int(num), int(count))
    if num <= 0:
        return []
    if num == 1:
        return [0]
    return sorted({round(k * (count - 1) / (num - 1)) for k in range(num)})


def write_result(path: str | Path, summary: Mapping[str, Any]) -> Path:
    """Write an evaluation summary as JSON with ``iou`` in class-table order (the keys around
    it sorted), atomically."""
    import json

    ordered = {k: summary[k] for k in sorted(summary)}  # json.dumps keeps the iou's order
    text = json.dumps(files.json_safe(ordered), indent=2) + "\n"
    return files.write_text_atomic(path, text)


def percent(value: float | None, spec: str = ".2f") -> str:
    """A score in [0, 1] as a percentage; ``n/a`` for ``None`` (a class absent from both the
    labels and the predictions has no IoU)."""
    return "n/a" if value is None else f"{100 * value:{spec}}"


def format_table(summary: Mapping[str, Any]) -> str:
    """The per-class IoU table of a summary, in class-table order, for a terminal."""
    iou = summary.get("iou", {})
    width = max([len(n) for n in iou] + [5])
    lines = [f"{'class':<{width}}  IoU (%)"]
    for name, value in iou.items():
        lines.append(f"{name:<{width}}  {percent(value, '7.2f')}")
    lines.append(f"{'mIoU':<{width}}  {percent(summary.get('miou'), '7.2f')}")
    return "\n".join(lines + traversability_lines(summary.get("traversability")))


def traversability_lines(section: Mapping[str, Any] | None) -> list[str]:
    """The safety figure for a terminal: of each non-traversable class's pixels, the share
    predicted traversable, and of all of them."""
    if not section:
        return []
    per_class = section.get("unsafe_per_class") or {}
    width = max([len(n) for n in per_class] + [len("all non-traversable")])
    lines = ["", f"{'predicted traversable':<{width}}  share (%), lower is safer"]
    lines += [f"{name:<{width}}  {percent(v, '7.2f')}" for name, v in per_class.items()]
    lines.append(f"{'all non-traversable':<{width}}  {percent(section.get('unsafe'), '7.2f')}")
    return lines
