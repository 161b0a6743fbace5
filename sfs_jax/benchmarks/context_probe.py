"""Is context what separates the two curbs? A small-receptive-field classifier, with and without it.

On curb pixels only (traversable vs non-traversable, balanced per scene so chance is 50 %), an
L2-regularised logistic regression is fit on the train split's scenes and scored on the val
split's, with these features per pixel:

- ``patch k``: the RGB values of the k×k patch centred on the pixel (k = 1, 3, 5, ...): a
  classifier whose receptive field is k pixels;
- ``patch k + braille<=r``: the same plus one binary feature, "a braille-block pixel lies within
  r px" (read from the label map: the map of nearby braille blocks a wide receptive field sees).

Prints one JSON object last; ``--figure PATH`` draws accuracy per feature set.

    python -m sfs_jax.benchmarks.context_probe --size 128x192 --scenes 150 \\
        --json docs/results/context_probe.json --figure docs/results/context_probe.png
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sfs_jax import files
from sfs_jax.data.synthetic import BRAILLE, NONTRAV_CURB, TRAV_CURB, context_radius, render_scene


def sample_pixels(size: tuple[int, int], scenes: int, split: str, per_class: int = 40,
                  seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Per scene: the image, the braille distance map and up to ``per_class`` pixels of each
    curb class (the same number of both, so every scene is balanced)."""
    rng = np.random.default_rng([seed, 7])
    out = []
    for i in range(scenes):
        s = render_scene(seed, i, size, split)
        label = s["label"]
        trav, non = np.argwhere(label == TRAV_CURB), np.argwhere(label == NONTRAV_CURB)
        n = min(per_class, len(trav), len(non))
        if n == 0:
            continue
        pts = np.concatenate([trav[rng.choice(len(trav), n, replace=False)],
                              non[rng.choice(len(non), n, replace=False)]])
        y = np.concatenate([np.ones(n), np.zeros(n)])
        dist = cv2.distanceTransform((label != BRAILLE).astype(np.uint8), cv2.DIST_L2,
                                     cv2.DIST_MASK_PRECISE)
        out.append({"image": s["image"], "dist": dist, "pts": pts, "y": y})
    return out


def features(samples: Sequence[dict[str, np.ndarray]], k: int, radius: float | None
             ) -> tuple[np.ndarray, np.ndarray]:
    """Rows of k×k RGB patches (scaled to [-0.5, 0.5]) and, with ``radius``, the braille bit."""
    xs, ys = [], []
    half = k // 2
    for s in samples:
        img = np.pad(s["image"].astype(np.float32) / 255.0 - 0.5,
                     ((half, half), (half, half), (0, 0)), mode="edge")
        r, c = s["pts"][:, 0], s["pts"][:, 1]
        cols = [img[r + dy, c + dx] for dy in range(k) for dx in range(k)]
        x = np.concatenate(cols, axis=1)
        if radius is not None:
            x = np.concatenate([x, (s["dist"][r, c] <= radius)[:, None].astype(np.float32)], 1)
        xs.append(x)
        ys.append(s["y"])
    return np.concatenate(xs), np.concatenate(ys)


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1e-2, iters: int = 25) -> np.ndarray:
    """Newton's method (IRLS) on the L2-regularised mean log-loss; weights incl. a bias last."""
    x1 = np.concatenate([x, np.ones((len(x), 1))], 1).astype(np.float64)
    w = np.zeros(x1.shape[1])
    reg = l2 * np.eye(x1.shape[1])
    reg[-1, -1] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(x1 @ w, -30, 30)))
        grad = x1.T @ (p - y) / len(y) + reg @ w
        hess = (x1 * (p * (1 - p))[:, None]).T @ x1 / len(y) + reg + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-7:
            break
    return w


def accuracy(w: np.ndarray, x: np.ndarray, y: np.ndarray) -> float:
    pred = np.concatenate([x, np.ones((len(x), 1))], 1) @ w > 0
    return float((pred == (y > 0.5)).mean())


def binomial_ci(acc: float, n: int) -> tuple[float, float]:
    """Normal-approximation 95 % interval of an accuracy over ``n`` test pixels."""
    half = 1.96 * np.sqrt(max(acc * (1 - acc), 1e-12) / n)
    return acc - half, acc + half


def measure(size: tuple[int, int], scenes: int, patches: Sequence[int],
            radii: Sequence[float]) -> dict[str, Any]:
    train = sample_pixels(size, scenes, "train")
    val = sample_pixels(size, scenes, "val")
    rows = []
    for k in patches:
        for radius in [None, *radii]:
            xtr, ytr = features(train, k, radius)
            xva, yva = features(val, k, radius)
            w = fit_logistic(xtr, ytr)
            acc = accuracy(w, xva, yva)
            lo, hi = binomial_ci(acc, len(yva))
            rows.append({"patch": k, "braille_radius": radius, "train_acc": accuracy(w, xtr, ytr),
                         "val_acc": acc, "val_ci95": [lo, hi], "val_pixels": int(len(yva)),
                         "train_pixels": int(len(ytr))})
    return {"height": size[0], "width": size[1], "scenes_per_split": scenes,
            "context_radius_px": context_radius(size[1]), "chance": 0.5, "rows": rows}


def plot(result: dict[str, Any], path: str | Path) -> None:
    import matplotlib.pyplot as plt

    from sfs_jax import viz  # chooses the Agg backend

    rows = result["rows"]
    patches = sorted({r["patch"] for r in rows})
    radii = sorted({r["braille_radius"] for r in rows if r["braille_radius"] is not None})
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for radius in [None, *radii]:
        pts = [r for r in rows if r["braille_radius"] == radius]
        acc = [100 * r["val_acc"] for r in pts]
        err = [[100 * (r["val_acc"] - r["val_ci95"][0]) for r in pts],
               [100 * (r["val_ci95"][1] - r["val_acc"]) for r in pts]]
        name = "RGB patch only" if radius is None else f"patch + braille within {radius:.3g} px"
        if radius is not None and abs(radius - result["context_radius_px"]) < 0.01:
            name += " (the labelling rule itself)"
        ax.errorbar([r["patch"] for r in pts], acc, yerr=err, marker="o", capsize=3, label=name)
    ax.axhline(50, color="grey", ls="--", lw=1, label="chance")
    ax.set_xticks(patches)
    ax.set_xlabel("patch size k (receptive field, px)")
    ax.set_ylabel("val accuracy, curb pixels (%)")
    ax.set_title(f"traversable vs non-traversable curb, {result['height']}×{result['width']}")
    ax.set_ylim(40, 101)
    ax.legend(fontsize=7, loc="center left")  # between the 100 % line and the patch-only curve
    viz.save_figure(fig, path, dpi=110)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="128x192")
    p.add_argument("--scenes", type=int, default=150, help="scenes per split (train, val)")
    p.add_argument("--patches", nargs="+", type=int, default=[1, 3, 5, 9])
    p.add_argument("--radii", nargs="+", type=float, default=None,
                   help="braille radii in px (default: the labelling rule's radius)")
    p.add_argument("--json", default="")
    p.add_argument("--figure", default="")
    args = p.parse_args(argv)
    h, w = (int(v) for v in args.size.lower().split("x"))
    radii = args.radii if args.radii is not None else [context_radius(w)]
    result = measure((h, w), args.scenes, args.patches, radii)
    if args.figure:
        plot(result, args.figure)
    files.report_json(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
