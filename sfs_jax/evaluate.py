"""Evaluation: full-resolution, single-scale confusion matrix accumulated on the device → IoU, mIoU.

``python -m sfs_jax.evaluate --workdir DIR [--split val|test] [--checkpoint best|last|STEP]`` writes
``eval.json`` in the workdir for the run's own evaluation split (``eval.split``, which the sweeps
read), ``eval_<split>.json`` for any other split, or ``--out``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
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


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.evaluate", description=__doc__)
    p.add_argument("--workdir", required=True, help="a training workdir (holds config.json)")
    p.add_argument("--split", default="val")
    p.add_argument("--checkpoint", default="best", help="best | last | STEP")
    p.add_argument("--num-images", type=int, default=0, help="0 = the whole split")
    p.add_argument("--out", default="", help="output JSON (default: WORKDIR/eval.json for the "
                   "run's own eval split, WORKDIR/eval_<split>.json for another split)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. data.root=/path (repeatable)")
    return p.parse_args(argv)


def result_name(split: str, own_split: str) -> str:
    """``eval.json`` for the run's own evaluation split (sweeps read it), ``eval_<split>.json``
    for another, so that evaluating on test never overwrites the run's result."""
    return "eval.json" if split == own_split else f"eval_{split}.json"


def evaluate_workdir(workdir: str | Path, *, split: str = "val", checkpoint: str = "best",
                     num_images: int = 0, overrides: Sequence[str] = (),
                     out: str | Path | None = None, progress: bool = True
                     ) -> tuple[dict[str, Any], Path]:
    """Evaluate a training workdir's checkpoint on ``split`` and write the summary JSON.

    Returns the summary and the path written (``out``, else :func:`result_name` in the workdir).
    """
    from sfs_jax import train  # the trainer knows how to rebuild a run from its workdir

    workdir = Path(workdir)
    run = train.load_run(workdir, checkpoint=checkpoint, overrides=overrides)
    summary, _ = evaluate_split(run.engine, run.state, run.config, split, run.class_names,
                                num_images=num_images, progress=progress)
    summary["checkpoint"] = checkpoint
    summary["step"] = int(jax.device_get(run.engine.get_state(run.state).step))
    path = Path(out) if out else workdir / result_name(split, run.config.eval.split)
    if jax.process_index() == 0:
        files.write_json_atomic(path, summary)
    return summary, path


def main(argv: list[str] | None = None) -> int:
    args = _parse(sys.argv[1:] if argv is None else argv)
    from sfs_jax.checkpoint import CheckpointError

    try:
        summary, out = evaluate_workdir(args.workdir, split=args.split,
                                        checkpoint=args.checkpoint, num_images=args.num_images,
                                        overrides=args.set, out=args.out or None)
    except (FileNotFoundError, KeyError, ValueError, CheckpointError) as e:
        print(f"error: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    print(f"mIoU {100 * summary['miou']:.2f}% on {summary['num_images']} {args.split} images "
          f"(checkpoint {args.checkpoint}, step {summary['step']}) → {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
