"""Evaluation of a trained workdir: single-scale, every frame scored at its own resolution →
IoU per class, mIoU and the traversability safety figure.

``python -m sfs_jax.evaluate --workdir DIR [--split val|test] [--checkpoint best|last|STEP]``
writes ``eval_<split>.json`` in the workdir (or ``--out``) and prints the per-class IoU table and
the share of non-traversable pixels predicted traversable. It never touches ``eval.json``, the
training's own result (with its ``train_seconds`` and checkpoint), which the sweeps read; its
file records the checkpoint's step and the training seconds behind it (the training's own
figure for that step, from ``eval.json`` or ``metrics.jsonl``).
``data.eval_size`` (h, w), if the run set it, only shrinks the network's input: the predictions
are resized back to each label's size before they are counted, and the file records both sizes
(``input_size``, ``scored_sizes``). ``--plots`` redraws the workdir's pictures for that split
(``plots/class_iou.png``, ``plots/predictions.png`` and the training curves; ``_<split>`` added
for a split other than the run's own).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax

from sfs_jax import evaluation, files, viz, workdir_lock
from sfs_jax import run as run_lib


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True, help="a training workdir (holds config.json)")
    p.add_argument("--split", default="val")
    p.add_argument("--checkpoint", default="best", help="best | last | STEP")
    p.add_argument("--num-images", type=int, default=0, help="0 = the whole split")
    p.add_argument("--out", default="", help="output JSON (default: WORKDIR/eval_<split>.json)")
    p.add_argument("--plots", action="store_true", help="redraw the plots for this split "
                   "(eval.num_vis examples spread over the split, with a class legend)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. data.root=/path (repeatable)")
    return p.parse_args(argv)


def result_name(split: str) -> str:
    """``eval_<split>.json``: evaluating never overwrites ``eval.json``, the training's result."""
    return f"eval_{split}.json"


def train_seconds_at(workdir: Path, step: int) -> float | None:
    """The training seconds behind ``step``: what the training's ``eval.json`` recorded when it
    is of that step, else that step's ``metrics.jsonl`` row; None where unrecorded."""
    trained = files.read_json(workdir / "eval.json") if (workdir / "eval.json").is_file() else None
    if trained and trained.get("step") == step and trained.get("train_seconds") is not None:
        return float(trained["train_seconds"])
    seconds = None
    path = workdir / "metrics.jsonl"
    if not path.is_file():
        return None
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:  # a torn last line of a killed run
            continue
        if row.get("step") == step and row.get("train_seconds") is not None:
            seconds = float(row["train_seconds"])
    return seconds


def evaluate_workdir(workdir: str | Path, *, split: str = "val", checkpoint: str = "best",
                     num_images: int = 0, overrides: Sequence[str] = (),
                     out: str | Path | None = None, progress: bool = True,
                     plots: bool = False) -> tuple[dict[str, Any], Path]:
    """Evaluate a training workdir's checkpoint on ``split`` and write the summary JSON
    (``iou`` in class-table order); ``plots`` redraws the pictures (:func:`redraw_plots`).

    Returns the summary and the path written (``out``, else :func:`result_name` in the workdir).
    Writing into the workdir holds its lock (``workdir_lock``) from the start; a failed write
    raises ``OSError`` with the computed summary attached as ``.result``.
    """
    workdir = Path(workdir)
    inside = out is None or Path(out).resolve().is_relative_to(workdir.resolve())
    lock = inside and workdir.is_dir() and jax.process_index() == 0
    with workdir_lock.hold(workdir if lock else []):
        return _evaluate(workdir, split, checkpoint, num_images, overrides, out, progress, plots)


def _evaluate(workdir: Path, split: str, checkpoint: str, num_images: int,
              overrides: Sequence[str], out: str | Path | None, progress: bool, plots: bool
              ) -> tuple[dict[str, Any], Path]:
    run = run_lib.load_run(workdir, checkpoint=checkpoint, overrides=overrides)
    summary, examples = evaluation.evaluate_split(
        run.engine, run.state, run.config, split, run.class_names, num_images=num_images,
        num_vis=int(run.config.eval.num_vis) if plots else 0, progress=progress)
    summary["checkpoint"] = checkpoint
    summary["step"] = int(jax.device_get(run.engine.get_state(run.state).step))
    summary["train_seconds"] = train_seconds_at(workdir, summary["step"])
    path = Path(out) if out else workdir / result_name(split)
    if jax.process_index() == 0:
        try:
            evaluation.write_result(path, summary)
        except OSError as e:
            e.result = summary  # nothing computed is lost: main prints it
            raise
        if plots:
            redraw_plots(workdir, summary, examples, run)
    return summary, path


def redraw_plots(workdir: Path, summary: dict[str, Any], examples: list, run: Any) -> list[Path]:
    """The workdir's pictures of this evaluation: the run's own split under the training's names,
    another split with ``_<split>`` added."""
    split = summary["split"]
    tag = "" if split == run.config.eval.split else f"_{split}"
    metrics = workdir / "metrics.jsonl"
    return viz.write_eval_pictures(workdir / "plots", summary, examples, run.class_table,
                                   metrics_path=metrics if metrics.is_file() else None, tag=tag)


def resolution_text(summary: dict[str, Any]) -> str:
    """``480×640`` (or the sizes) the frames were scored at, and the network's input size."""
    sizes = ", ".join(f"{h}×{w}" for h, w in summary.get("scored_sizes") or []) or "?"
    size = summary.get("input_size")
    return sizes + (f", the network seeing {size[0]}×{size[1]}" if size else "")


@files.one_line_errors
def main(argv: list[str] | None = None) -> int:
    args = _parse(sys.argv[1:] if argv is None else argv)
    from sfs_jax.checkpoint import CheckpointError

    try:
        summary, out = evaluate_workdir(args.workdir, split=args.split,
                                        checkpoint=args.checkpoint, num_images=args.num_images,
                                        overrides=args.set, out=args.out or None,
                                        plots=args.plots)
    except OSError as e:
        if getattr(e, "result", None) is not None:  # computed, not written: print it first
            print(json.dumps(files.json_safe(e.result)))
        if isinstance(e, FileNotFoundError):
            print(f"error: {e}", file=sys.stderr)
            return 2
        raise
    except (KeyError, ValueError, CheckpointError, workdir_lock.WorkdirLocked) as e:
        print(f"error: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    print(evaluation.format_table(summary))
    print(f"mIoU {100 * summary['miou']:.2f}% on {summary['num_images']} {args.split} images "
          f"scored at {resolution_text(summary)} (checkpoint {args.checkpoint}, step "
          f"{summary['step']}) → {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
