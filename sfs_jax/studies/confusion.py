"""Where each class's pixels go: the row-normalised confusion matrix of ``eval.json`` files.

IoU says a class is poor, not what it is taken for. For the curbs that is the question: a
traversable curb lost to the non-traversable one is a context failure, one lost to the crosswalk
or sidewalk beside it is a localisation failure of a thin class.

    python -m sfs_jax.studies.confusion EVAL.json [EVAL.json …] [--labels …] \\
        [--classes "Traversable curb" …] [--out DIR]

prints, per file and class, the shares of the class's pixels predicted as each class (≥ 1 %),
and with ``--out`` writes ``confusion.md`` and one heatmap per file (``confusion_<label>.png``,
the label made file-safe: ``vanilla 3200`` → ``confusion_vanilla_3200.png``).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sfs_jax import files, viz
from sfs_jax.metrics import labelled_confusion
from sfs_jax.studies.naming import safe_name

TRAV, NONTRAV = "Traversable curb", "Non-traversable curb"


def row_shares(evaluation: Mapping[str, Any]) -> tuple[list[str], np.ndarray]:
    """Class names and the confusion matrix with each true-class row divided by its sum (a row
    without pixels stays zero)."""
    names, cm = labelled_confusion(evaluation)
    if cm is None:
        raise ValueError("no 'confusion' in the evaluation (older eval.json files lack it: "
                         "python -m sfs_jax.evaluate writes an eval_<split>.json with it)")
    sums = cm.sum(axis=1, keepdims=True)
    return names, np.divide(cm, sums, out=np.zeros_like(cm), where=sums > 0)


def where_pixels_go(evaluation: Mapping[str, Any], cls: str, min_share: float = 0.01
                    ) -> dict[str, float]:
    """``{predicted class: share}`` of the true ``cls`` pixels, largest first, ≥ ``min_share``."""
    names, shares = row_shares(evaluation)
    if cls not in names:
        raise ValueError(f"class '{cls}' not among {names}")
    row = shares[names.index(cls)]
    order = np.argsort(-row)
    return {names[i]: float(row[i]) for i in order if row[i] >= min_share}


def to_markdown(labelled: Sequence[tuple[str, Mapping[str, Any]]], classes: Sequence[str],
                min_share: float) -> str:
    lines = [f"Share of each true class's pixels predicted as (≥ {100 * min_share:.0f} %)", "",
             "| run | true class | predicted as |", "|---|---|---|"]
    for label, ev in labelled:
        for cls in classes:
            cells = ", ".join(f"{n} {100 * v:.1f} %" for n, v in
                              where_pixels_go(ev, cls, min_share).items())
            lines.append(f"| {label} | {cls} | {cells} |")
    return "\n".join(lines) + "\n"


def plot_heatmap(evaluation: Mapping[str, Any], title: str, path: str | Path) -> Path:
    import matplotlib.pyplot as plt

    names, shares = row_shares(evaluation)
    fig, ax = plt.subplots(figsize=(0.45 * len(names) + 2.2, 0.42 * len(names) + 1.8))
    ax.imshow(100 * shares, cmap="Blues", vmin=0, vmax=100)
    for t in range(len(names)):
        for p in range(len(names)):
            if shares[t, p] >= 0.005:
                ax.text(p, t, f"{100 * shares[t, p]:.0f}", ha="center", va="center", fontsize=6,
                        color="white" if shares[t, p] > 0.5 else "black")
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(f"{title}: % of each true class's pixels", fontsize=9)
    return viz.save_figure(fig, path, dpi=110)


@files.one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("evals", nargs="+", help="eval.json files")
    p.add_argument("--labels", nargs="+", default=None, help="default: the files' folder names")
    p.add_argument("--classes", nargs="+", default=[TRAV, NONTRAV])
    p.add_argument("--min-share", type=float, default=0.01)
    p.add_argument("--out", default="", help="folder for confusion.md and the heatmaps")
    args = p.parse_args(argv)
    labels = args.labels or [Path(e).parent.name for e in args.evals]
    if len(labels) != len(args.evals):
        p.error(f"{len(labels)} labels for {len(args.evals)} files")
    labelled = []
    for label, path in zip(labels, args.evals, strict=True):
        ev = files.read_json(path)
        if ev is None:
            raise FileNotFoundError(2, "no such evaluation file", str(path))
        labelled.append((label, ev))
    try:
        text = to_markdown(labelled, args.classes, args.min_share)
    except ValueError as e:
        p.error(str(e))
    print(text, end="")
    if args.out:
        files.write_text_atomic(Path(args.out) / "confusion.md", text)
        for label, ev in labelled:
            plot_heatmap(ev, label, Path(args.out) / f"confusion_{safe_name(label)}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
