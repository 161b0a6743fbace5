"""Evaluation on a split: full-resolution, single-scale confusion matrices accumulated on the
device → IoU per class and mIoU, for one run or several vmapped seeds."""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from sfs_jax import data as data_lib
from sfs_jax import metrics


def evaluate_group(engine: Any, state: Any, config: Any, split: str, class_names: list[str], *,
                   num_seeds: int = 1, num_images: int = 0, num_vis: int = 0,
                   progress: bool = False) -> tuple[list[dict], list[list[tuple]]]:
    """Evaluate one run, or ``num_seeds`` vmapped runs (``seeds.SeedEngine``), on a split.

    Returns one summary per seed and, per seed, up to ``num_vis`` (image, label, prediction)
    examples for the picture grid. The confusion matrix stays on the device until the end.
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
    for batch in tqdm(batches, desc=f"eval {split}", disable=not progress, leave=False,
                      unit="batch"):
        cm, pred = engine.eval_step(state, engine.put_batch(batch))
        confusion = confusion + cm
        if len(examples[0]) < num_vis:
            pred = np.asarray(jax.device_get(pred))
            pred = pred if vmapped else pred[None]
            real = [i for i, name in enumerate(batch["name"]) if name is not None]
            take = real[: num_vis - len(examples[0])]
            for s in range(num_seeds):
                examples[s].extend((np.asarray(batch["image"][i]), np.asarray(batch["label"][i]),
                                    pred[s, i]) for i in take)
    cm_host = np.asarray(jax.device_get(confusion)).astype(np.int64)
    cm_host = cm_host if vmapped else cm_host[None]
    seconds = round(time.perf_counter() - start, 3)
    summaries = []
    for s in range(num_seeds):
        summary = metrics.summarize(cm_host[s], class_names)
        summary.update(num_images=int(count), split=split, seconds=seconds)
        summaries.append(summary)
    return summaries, examples


def evaluate_split(engine: Any, state: Any, config: Any, split: str, class_names: list[str], *,
                   num_images: int = 0, num_vis: int = 0, progress: bool = False
                   ) -> tuple[dict, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """``evaluate_group`` for a single run: its summary and examples."""
    summaries, examples = evaluate_group(engine, state, config, split, class_names,
                                         num_images=num_images, num_vis=num_vis,
                                         progress=progress)
    return summaries[0], examples[0]
