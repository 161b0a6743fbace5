"""Evaluation on a split: full-resolution, single-scale confusion matrices accumulated on the
device → IoU per class and mIoU, for one run or several vmapped seeds."""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from sfs_jax import data as data_lib
from sfs_jax import files, metrics


def evaluate_group(engine: Any, state: Any, config: Any, split: str, class_names: list[str], *,
                   num_seeds: int = 1, num_images: int = 0, num_vis: int = 0,
                   progress: bool = False) -> tuple[list[dict], list[list[tuple]]]:
    """Evaluate one run, or ``num_seeds`` vmapped runs (``seeds.SeedEngine``), on a split.

    Returns one summary per seed and, per seed, up to ``num_vis`` (image, label, prediction,
    name) examples for the picture grid, spread evenly over the split (:func:`spread`), not its
    first images. The confusion matrix stays on the device until the end.
    """
    vmapped = num_seeds > 1
    num_classes = len(class_names)
    shape = (num_seeds, num_classes, num_classes) if vmapped else (num_classes, num_classes)
    confusion = jnp.zeros(shape, jnp.int32)
    examples: list[list[tuple]] = [[] for _ in range(num_seeds)]
    start = time.perf_counter()
    source = data_lib.build_source(config.data, split)
    # Every process evaluates its share; together they cover exactly these images.
    count = len(source) if num_images <= 0 else min(num_images, len(source))
    batches = data_lib.eval_batches(config.data, split, process_index=jax.process_index(),
                                    process_count=jax.process_count(), num_images=num_images,
                                    source=source)
    wanted = set(spread(count, num_vis))
    position = jax.process_index()  # global index of the next image this process evaluates
    bar = tqdm(total=-(-count // jax.process_count()), desc=f"eval {split}", unit="img",
               disable=not progress, leave=False, dynamic_ncols=True)
    for batch in batches:
        cm, pred = engine.eval_step(state, engine.put_batch(batch))
        bar.update(len(batch["name"]))
        confusion = confusion + cm
        take = []
        for i, name in enumerate(batch["name"]):
            if name is not None and position in wanted:
                take.append(i)
            position += jax.process_count()
        if take:
            pred = np.asarray(jax.device_get(pred))
            pred = pred if vmapped else pred[None]
            for s in range(num_seeds):
                examples[s].extend((np.asarray(batch["image"][i]), np.asarray(batch["label"][i]),
                                    pred[s, i], batch["name"][i]) for i in take)
    bar.close()
    cm_host = np.asarray(jax.device_get(confusion)).astype(np.int64)
    cm_host = cm_host if vmapped else cm_host[None]
    seconds = round(time.perf_counter() - start, 3)
    traversable = _traversable_flags(config.data, class_names)
    summaries = []
    for s in range(num_seeds):
        summary = metrics.summarize(cm_host[s], class_names, traversable)
        summary.update(num_images=int(count), split=split, seconds=seconds)
        summaries.append(summary)
    return summaries, examples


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
