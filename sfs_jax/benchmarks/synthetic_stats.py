"""How thick are curbs and braille blocks in the synthetic scenes, per scene size?

Vertical thickness: in every image column, the length in pixels of each maximal run of one class
(a curb seen from a low camera is a horizontal band, so its thickness is vertical). Reported per
class as quantiles over all runs (``median``: every run counts once) and over the class's pixels
(``pixel_median``: the thickness of the run a random pixel of the class lies in), with the
class's share of all pixels. Prints one JSON object last; ``--figure PATH`` draws the
run-length histograms.

    python -m sfs_jax.benchmarks.synthetic_stats --sizes 64x96 128x192 --scenes 200 \\
        --json docs/results/synthetic_stats.json --figure docs/results/synthetic_thickness.png
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sfs_jax import files
from sfs_jax.classes import SFS_CLASSES
from sfs_jax.data.synthetic import BRAILLE, GRASS, NONTRAV_CURB, TRAV_CURB, render_scene

CLASSES = {"traversable_curb": TRAV_CURB, "non_traversable_curb": NONTRAV_CURB,
           "braille_block": BRAILLE, "grass": GRASS}


def vertical_runs(mask: np.ndarray) -> np.ndarray:
    """Lengths of the vertical runs of True in a boolean H×W mask (all columns together)."""
    padded = np.zeros((mask.shape[0] + 2, mask.shape[1]), np.int8)
    padded[1:-1] = mask
    diff = np.diff(padded, axis=0).T  # per column: +1 at a run's start, -1 one past its end
    starts = np.flatnonzero(diff.ravel() == 1)
    ends = np.flatnonzero(diff.ravel() == -1)
    return (ends - starts).astype(np.int64)


def pixel_weighted(runs: np.ndarray) -> dict[str, float]:
    """Quantiles of the thickness of the run a random pixel of the class lies in."""
    if not runs.size:
        return {"pixel_p25": 0.0, "pixel_median": 0.0, "pixel_p75": 0.0,
                "pixel_share_ge_3px": 0.0}
    per_pixel = np.repeat(runs, runs)
    q = np.percentile(per_pixel, [25, 50, 75]).tolist()
    return {"pixel_p25": q[0], "pixel_median": q[1], "pixel_p75": q[2],
            "pixel_share_ge_3px": float((per_pixel >= 3).mean())}


def size_stats(size: tuple[int, int], scenes: int, seed: int = 0,
               split: str = "val") -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Thickness quantiles and pixel shares of :data:`CLASSES` over ``scenes`` scenes."""
    runs: dict[str, list[np.ndarray]] = {k: [] for k in CLASSES}
    counts = np.zeros(len(SFS_CLASSES), np.int64)
    for i in range(scenes):
        label = render_scene(seed, i, size, split)["label"]
        counts += np.bincount(label.ravel(), minlength=len(SFS_CLASSES))[:len(SFS_CLASSES)]
        for name, cls in CLASSES.items():
            runs[name].append(vertical_runs(label == cls))
    total = counts.sum()
    out: dict[str, Any] = {"height": size[0], "width": size[1], "scenes": scenes}
    all_runs = {}
    for name, cls in CLASSES.items():
        r = np.concatenate(runs[name]) if runs[name] else np.zeros(0, np.int64)
        all_runs[name] = r
        q = np.percentile(r, [10, 25, 50, 75, 90]).tolist() if r.size else [0.0] * 5
        out[name] = {"pixel_share": float(counts[cls] / total), "runs": int(r.size),
                     "p10": q[0], "p25": q[1], "median": q[2], "p75": q[3], "p90": q[4],
                     "mean": float(r.mean()) if r.size else 0.0,
                     "share_runs_ge_3px": float((r >= 3).mean()) if r.size else 0.0,
                     **pixel_weighted(r)}
    return out, all_runs


def plot(results: Sequence[tuple[dict[str, Any], dict[str, np.ndarray]]], path: str | Path) -> None:
    import matplotlib.pyplot as plt

    from sfs_jax import viz  # chooses the Agg backend

    fig, axes = plt.subplots(1, len(CLASSES), figsize=(4 * len(CLASSES), 3.2), squeeze=False)
    for ax, name in zip(axes[0], CLASSES, strict=True):
        top = max(int(np.percentile(r[name], 99)) if r[name].size else 1 for _, r in results)
        bins = np.arange(0.5, top + 1.5)
        for stats, r in results:
            label = f"{stats['height']}×{stats['width']} (median {stats[name]['median']:g})"
            ax.hist(r[name], bins=bins, histtype="step", density=True, label=label)
        ax.set_title(name.replace("_", " "))
        ax.set_xlabel("vertical thickness (px)")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("share of runs")
    viz.save_figure(fig, path, dpi=110)


def _size(text: str) -> tuple[int, int]:
    h, w = text.lower().split("x")
    return int(h), int(w)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", nargs="+", type=_size, default=[(64, 96), (128, 192)])
    p.add_argument("--scenes", type=int, default=200)
    p.add_argument("--split", default="val")
    p.add_argument("--json", default="")
    p.add_argument("--figure", default="")
    args = p.parse_args(argv)
    results = [size_stats(s, args.scenes, split=args.split) for s in args.sizes]
    if args.figure:
        plot(results, args.figure)
    summary = {"split": args.split, "sizes": [r for r, _ in results]}
    files.report_json(summary, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
