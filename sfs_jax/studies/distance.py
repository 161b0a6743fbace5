"""Where the curb errors are: ground-truth curb pixels binned by their distance to braille.

On the synthetic benchmark only context separates the two curb classes: the labelling rule
(``sfs_jax.data.synthetic.render.curb_context_rule``) makes a curb pixel a traversable curb
when it lies within ``context_radius(width)`` = 0.06 · width pixels of a braille-block pixel
(Euclidean distance, ``dist <= radius``) and a non-traversable curb otherwise. At the
benchmark's 128×192 that radius is 0.06 · 192 = 11.52 px, so the bins sit around it: 0–4, 4–8
and 8–11.5 px lie inside the radius (every curb pixel there is traversable by the rule), 11.5–16
just outside it, > 16 px far from any braille, and frames without braille apart (all their
curbs are non-traversable). Errors piled up in the bins next to 11.5 px are errors at the
labelling radius, where only the exact distance to the braille strip decides; errors spread over
every bin are not about reach. Frames of another width have another radius (0.06 · width):
``--edges`` moves the bins, and each result records its frames' sizes.

Distances are from pixel centre to pixel centre (``scipy.ndimage.distance_transform_edt``, exact,
as the labelling rule's ``cv2.distanceTransform`` with ``DIST_MASK_PRECISE``); bins are closed on
the right (a pixel at exactly 4 px is in 0–4), like the rule's ``<=``. Ignored label pixels (255)
are neither curb nor braille.

    python -m sfs_jax.studies.distance RUN_DIR [RUN_DIR …] [--split val] [--checkpoint best] \\
        [--labels A B …] [--out DIR] [--limit N] [--edges 4 8 11.5 16]

loads each run's checkpoint as ``python -m sfs_jax.evaluate`` does, predicts the split with each
frame scored at its own resolution, and writes ``distance_<split>.{json,md}`` per run (into the
run folder, or ``OUT/<label>/`` with ``--out``); with several runs also
``distance_<split>.{md,png}`` side by side (into ``--out``, default the runs' common folder):
the share of each curb class's pixels predicted as the other curb, per bin and run.

A RUN_DIR may also be a saved ``distance_<split>.json`` (an archived result): it is read, not
predicted again, so committed comparisons can be redrawn without their checkpoints:

    python -m sfs_jax.studies.distance A/distance_val.json B/distance_val.json \
        --labels A B --out DIR
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from sfs_jax import files, viz
from sfs_jax.classes import ClassTable
from sfs_jax.studies.naming import safe_name

TRAV, NONTRAV, BRAILLE = "Traversable curb", "Non-traversable curb", "Braille block"

#: The labelling radius at the benchmark's width of 192 px (0.06 · 192 = 11.52, rounded down
#: to a value no pixel distance falls between: distances are square roots of whole numbers).
RADIUS = 11.5
#: Right edges (px) of the distance bins; a last bin holds everything beyond the last edge.
EDGES = (4.0, 8.0, RADIUS, 16.0)
NO_BRAILLE = "no braille"
#: Counts kept per bin and true curb class, in this order.
FIELDS = ("pixels", "correct", "as_other_curb", "elsewhere")
CURBS = ("traversable", "non_traversable")


def class_ids(table: ClassTable) -> dict[str, int]:
    """The ids of the two curb classes and of the braille block, found by name in ``table``."""
    return {"traversable": table.index(TRAV), "non_traversable": table.index(NONTRAV),
            "braille": table.index(BRAILLE)}


def bin_names(edges: Sequence[float] = EDGES) -> list[str]:
    """``['0–4', '4–8', …, '>16', 'no braille']`` for ``edges``."""
    def fmt(x: float) -> str:
        return f"{x:g}"

    bounds = [0.0, *[float(e) for e in edges]]
    names = [f"{fmt(a)}–{fmt(b)}" for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    return [*names, f">{fmt(bounds[-1])}", NO_BRAILLE]


def check_edges(edges: Sequence[float]) -> np.ndarray:
    """``edges`` as a float array; a ``ValueError`` unless they are positive and increasing."""
    out = np.asarray(edges, np.float64)
    if out.ndim != 1 or out.size == 0 or np.any(np.diff(out) <= 0) or out[0] <= 0:
        raise ValueError(f"distance bin edges must be positive and increasing, got "
                         f"{list(np.ravel(out))}")
    return out


def braille_distance(label: np.ndarray, braille_id: int) -> np.ndarray | None:
    """Per pixel, the Euclidean distance (px) to the nearest braille pixel of ``label``; None when
    the frame has no braille."""
    braille = np.asarray(label) == braille_id
    if not braille.any():
        return None
    return ndimage.distance_transform_edt(~braille)


def frame_counts(label: np.ndarray, pred: np.ndarray, ids: Mapping[str, int],
                 edges: Sequence[float] = EDGES) -> np.ndarray:
    """``[bins, 2, 4]`` int64 counts of one frame: per distance bin (:func:`bin_names`), per true
    curb class (traversable, non-traversable) the :data:`FIELDS` (pixels, correct, predicted as
    the other curb, predicted as anything else)."""
    label, pred = np.asarray(label), np.asarray(pred)
    if label.shape != pred.shape:
        raise ValueError(f"label {label.shape} and prediction {pred.shape} differ in size")
    edges = check_edges(edges)
    counts = np.zeros((edges.size + 2, len(CURBS), len(FIELDS)), np.int64)
    distance = braille_distance(label, ids["braille"])
    for c, (true_key, other_key) in enumerate((("traversable", "non_traversable"),
                                               ("non_traversable", "traversable"))):
        mask = label == ids[true_key]
        if not mask.any():
            continue
        if distance is None:
            bins = np.full(int(mask.sum()), edges.size + 1)
        else:
            bins = np.searchsorted(edges, distance[mask], side="left")  # (lo, hi]
        p = pred[mask]
        n = edges.size + 2
        correct, other = p == ids[true_key], p == ids[other_key]
        counts[:, c, 0] += np.bincount(bins, minlength=n)
        counts[:, c, 1] += np.bincount(bins[correct], minlength=n)
        counts[:, c, 2] += np.bincount(bins[other], minlength=n)
        counts[:, c, 3] += np.bincount(bins[~correct & ~other], minlength=n)
    return counts


def count_frames(frames: Iterable[tuple[np.ndarray, np.ndarray]], table: ClassTable,
                 edges: Sequence[float] = EDGES) -> dict[str, Any]:
    """The diagnostic over ``(label, prediction)`` pairs (class ids, 255 = ignore): plain,
    JSON-serialisable data (:func:`summarise`)."""
    ids = class_ids(table)
    total = np.zeros((len(edges) + 2, len(CURBS), len(FIELDS)), np.int64)
    num_frames = no_braille = 0
    sizes: set[tuple[int, int]] = set()
    for label, pred in frames:
        total += frame_counts(label, pred, ids, edges)
        num_frames += 1
        no_braille += int(not (np.asarray(label) == ids["braille"]).any())
        sizes.add(tuple(int(v) for v in np.shape(label)))
    return summarise(total, edges, num_frames=num_frames, frames_without_braille=no_braille,
                     frame_sizes=[list(v) for v in sorted(sizes)])


def _rate(part: int, whole: int) -> float | None:
    return part / whole if whole else None


def summarise(counts: np.ndarray, edges: Sequence[float] = EDGES, **extra: Any
              ) -> dict[str, Any]:
    """``counts`` ([bins, 2, 4], :func:`frame_counts`) as a dict: one row per bin with, per true
    curb class, the counts and the shares ``confusion`` (as the other curb) and ``accuracy``
    (None for a bin without pixels of that class), and the totals over all bins."""
    counts = np.asarray(counts, np.int64)
    names = bin_names(edges)
    if counts.shape != (len(names), len(CURBS), len(FIELDS)):
        raise ValueError(f"counts of shape {counts.shape} do not fit {len(names)} bins")

    def entry(row: np.ndarray) -> dict[str, Any]:
        out: dict[str, Any] = {f: int(v) for f, v in zip(FIELDS, row, strict=True)}
        out["confusion"] = _rate(out["as_other_curb"], out["pixels"])
        out["accuracy"] = _rate(out["correct"], out["pixels"])
        return out

    bins = [{"bin": name, **{k: entry(counts[b, c]) for c, k in enumerate(CURBS)}}
            for b, name in enumerate(names)]
    totals = {k: entry(counts[:, c].sum(0)) for c, k in enumerate(CURBS)}
    return {"edges": [float(e) for e in edges], "bins": bins, "total": totals,
            "classes": {"traversable": TRAV, "non_traversable": NONTRAV, "braille": BRAILLE},
            **extra}


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def to_markdown(result: Mapping[str, Any], title: str = "") -> str:
    """One run's table: per bin, each curb class's pixels, % predicted as the other curb and %
    correct."""
    head = [f"### {title}", ""] if title else []
    lines = [*head,
             f"Curb pixels by distance to the nearest braille pixel (px); "
             f"{result.get('num_frames', '?')} frames, "
             f"{result.get('frames_without_braille', '?')} without braille", "",
             "| distance | trav. pixels | trav.→non-trav. % | trav. correct % "
             "| non-trav. pixels | non-trav.→trav. % | non-trav. correct % |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for row in [*result["bins"], {"bin": "all", **result["total"]}]:
        t, n = row["traversable"], row["non_traversable"]
        lines.append(f"| {row['bin']} | {t['pixels']} | {_pct(t['confusion'])} "
                     f"| {_pct(t['accuracy'])} | {n['pixels']} | {_pct(n['confusion'])} "
                     f"| {_pct(n['accuracy'])} |")
    return "\n".join(lines) + "\n"


def side_by_side(labelled: Sequence[tuple[str, Mapping[str, Any]]]) -> str:
    """Several runs' confusion shares per bin in one table (pixels in brackets)."""
    labels = [label for label, _ in labelled]
    lines = ["Share of each curb class's pixels predicted as the other curb, % (pixels), by "
             "distance to the nearest braille pixel (px)", "",
             "| distance | " + " | ".join(f"{lab}: trav.→non-trav." for lab in labels) + " | "
             + " | ".join(f"{lab}: non-trav.→trav." for lab in labels) + " |",
             "|---|" + "---:|" * (2 * len(labels))]
    names = [row["bin"] for row in labelled[0][1]["bins"]] + ["all"]
    for b, name in enumerate(names):
        cells = []
        for key in CURBS:
            for _, result in labelled:
                rows = [*result["bins"], {"bin": "all", **result["total"]}]
                if rows[b]["bin"] != name:
                    raise ValueError("the runs' results have different distance bins")
                e = rows[b][key]
                cells.append(f"{_pct(e['confusion'])} ({e['pixels']})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def rates_figure(labelled: Sequence[tuple[str, Mapping[str, Any]]], title: str = "") -> Any:
    """Grouped bars: per bin, each run's share of traversable curb pixels predicted
    non-traversable (left) and the reverse (right); a bin without pixels has no bar. Each panel
    has its own scale, up to its tallest bar: the reverse confusion next to the labelling radius
    is several times the other panel's largest."""
    import matplotlib.pyplot as plt  # Agg: set by sfs_jax.viz

    names = [row["bin"] for row in labelled[0][1]["bins"]]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    width = 0.8 / max(1, len(labelled))
    x = np.arange(len(names))
    edges = list(labelled[0][1]["edges"])
    for ax, key, what in zip(axes, CURBS, ("traversable → non-traversable",
                                             "non-traversable → traversable"), strict=True):
        tallest = 0.0
        for r, (label, result) in enumerate(labelled):
            rates = [row[key]["confusion"] for row in result["bins"]]
            heights = [100 * v if v is not None else np.nan for v in rates]
            tallest = max([tallest, *(h for h in heights if not np.isnan(h))])
            ax.bar(x - 0.4 + width * (r + 0.5), heights, width, label=label)
        if RADIUS in edges:  # the labelling radius, between its two bins
            ax.axvline(edges.index(RADIUS) + 0.5, color="grey", lw=0.8, ls="--")
        ax.set_xticks(x, names, fontsize=8)
        ax.set_xlim(-0.5, len(names) - 0.5)
        ax.set_ylim(0, max(1.0, 1.08 * tallest))
        ax.set_xlabel("distance of the curb pixel to the nearest braille pixel (px)")
        ax.set_ylabel("% of the class's pixels")
        ax.set_title(what, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def plot_rates(labelled: Sequence[tuple[str, Mapping[str, Any]]], path: str | Path,
               title: str = "") -> Path:
    """:func:`rates_figure`, saved to ``path``."""
    return viz.save_figure(rates_figure(labelled, title), path, dpi=110)


# ----------------------------------------------------------------------------- command line


def result_name(split: str, suffix: str = "json") -> str:
    return f"distance_{split}.{suffix}"


def run_folder(workdir: str | Path) -> Path:
    """The run's folder, resolved: the workdir itself, or a saved result's own folder."""
    path = Path(workdir).resolve()
    return path.parent if is_saved_result(path) else path


def run_label(workdir: str | Path) -> str:
    """``DCRM/seed=3`` for a sweep's ``…/DCRM/seed=3``, else the folder's name (a saved
    result's own folder)."""
    path = run_folder(workdir)
    if path.name.startswith("seed=") and path.parent.name:
        return f"{path.parent.name}/{path.name}"
    return path.name


def is_saved_result(path: str | Path) -> bool:
    """Whether ``path`` names a saved result (a ``.json`` file) rather than a workdir."""
    return Path(path).suffix == ".json"


def load_result(path: str | Path, split: str) -> dict[str, Any]:
    """A saved ``distance_<split>.json``, checked to be this diagnostic's result for ``split``;
    a ``ValueError`` names the file otherwise."""
    path = Path(path)
    try:
        result = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable JSON result ({e})") from e
    missing = [k for k in ("bins", "total", "split", "step") if k not in result] \
        if isinstance(result, dict) else ["bins"]
    if missing:
        raise ValueError(f"{path}: not a distance result (no {', '.join(missing)})")
    if result["split"] != split:
        raise ValueError(f"{path}: holds split '{result['split']}', not '{split}' "
                         f"(give --split {result['split']})")
    return result


def check_run_dir(workdir: str | Path) -> str | None:
    """Why ``workdir`` cannot be diagnosed (no config.json, no checkpoints), else None."""
    workdir = Path(workdir)
    if not (workdir / "config.json").is_file():
        return f"{workdir}: no config.json (not a training workdir)"
    ckpts = workdir / "checkpoints"
    steps = [p for p in ckpts.iterdir() if p.is_dir() and p.name.isdigit()] \
        if ckpts.is_dir() else []
    if not steps:
        return (f"{workdir}: no checkpoints in {ckpts} (archived runs keep none; the "
                f"diagnostic needs a training workdir)")
    return None


def diagnose_run(workdir: str | Path, *, split: str = "val", checkpoint: str = "best",
                 limit: int = 0, edges: Sequence[float] = EDGES, progress: bool = True
                 ) -> dict[str, Any]:
    """Restore ``workdir``'s checkpoint (``run.load_run``, as ``evaluate`` does), predict
    ``split`` at each frame's own resolution (``evaluation.frame_predictions``) and count."""
    import jax

    from sfs_jax import evaluation
    from sfs_jax import run as run_lib

    run = run_lib.load_run(workdir, checkpoint=checkpoint)
    frames = ((label, pred) for _, label, pred in evaluation.frame_predictions(
        run.engine, run.state, run.config, split, num_images=limit, progress=progress))
    result = count_frames(frames, run.class_table, edges)
    step = int(jax.device_get(run.engine.get_state(run.state).step))
    result.update(split=split, checkpoint=checkpoint, step=step, workdir=str(workdir))
    return result


def write_run(result: Mapping[str, Any], folder: Path, label: str) -> list[Path]:
    split = result["split"]
    text = json.dumps(files.json_safe(dict(result)), indent=2) + "\n"
    return [files.write_text_atomic(folder / result_name(split), text),
            files.write_text_atomic(folder / result_name(split, "md"),
                                    to_markdown(result, f"{label}, {split}, step "
                                                        f"{result['step']}"))]


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.studies.distance", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN_DIR",
                   help="training workdirs, or saved distance_<split>.json results to redraw")
    p.add_argument("--split", default="val")
    p.add_argument("--checkpoint", default="best", help="best | last | STEP")
    p.add_argument("--labels", nargs="+", default=None,
                   help="one per run (default: the folder, with its parent for seed=K)")
    p.add_argument("--out", default="", help="folder for the results (default: each run's "
                   "folder; the comparison in the runs' common folder)")
    p.add_argument("--limit", type=int, default=0, help="only the split's first N frames")
    p.add_argument("--edges", type=float, nargs="+", default=list(EDGES),
                   help="right edges of the distance bins in px (default: %(default)s, around "
                        "the labelling radius of 192-px-wide frames)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(list(argv))
    if args.labels is not None and len(args.labels) != len(args.runs):
        p.error(f"{len(args.labels)} labels for {len(args.runs)} runs")
    if args.limit < 0:
        p.error(f"--limit must be >= 0, got {args.limit}")
    try:
        check_edges(args.edges)
    except ValueError as e:
        p.error(f"--edges: {e}")
    return args


@files.one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    args = _parse(sys.argv[1:] if argv is None else argv)
    from sfs_jax import workdir_lock
    from sfs_jax.checkpoint import CheckpointError

    saved, problems = {}, []
    for w in args.runs:  # saved results are read here, with the workdirs' checks
        if is_saved_result(w):
            try:
                saved[w] = load_result(w, args.split)
            except ValueError as e:
                problems.append(str(e))
        elif why := check_run_dir(w):
            problems.append(why)
    if problems:  # every run is checked before the first one is predicted
        for why in problems:
            print(f"error: {why}", file=sys.stderr)
        return 2
    labels = args.labels or [run_label(w) for w in args.runs]
    if len({safe_name(label) for label in labels}) < len(labels):
        print(f"error: the runs' labels {labels} are not distinct: give --labels",
              file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else None
    labelled = []
    for workdir, label in zip(args.runs, labels, strict=True):
        if workdir in saved:
            labelled.append((label, saved[workdir]))
            print(f"{label}: read {workdir}")
            continue
        folder = out / safe_name(label) if out else Path(workdir)
        try:
            with workdir_lock.hold([] if out else [workdir]):
                result = diagnose_run(workdir, split=args.split, checkpoint=args.checkpoint,
                                      limit=args.limit, edges=args.edges,
                                      progress=not args.no_progress)
                written = write_run(result, folder, label)
        except (KeyError, ValueError, CheckpointError, workdir_lock.WorkdirLocked) as e:
            print(f"error: {workdir}: {e.args[0] if isinstance(e, KeyError) else e}",
                  file=sys.stderr)
            return 2
        print(to_markdown(result, label))
        print(f"→ {', '.join(str(p) for p in written)}")
        labelled.append((label, result))
    if len(labelled) > 1:
        where = out or Path(os.path.commonpath([str(run_folder(w)) for w in args.runs]))
        text = side_by_side(labelled)
        md = files.write_text_atomic(where / result_name(args.split, "md"), text)
        png = plot_rates(labelled, where / result_name(args.split, "png"),
                         title=f"curb confusion by distance to braille ({args.split})")
        print(text)
        print(f"→ {md}, {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
