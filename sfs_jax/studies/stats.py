"""Seed-paired differences to a baseline row with 95 % t-intervals, and their every-seed figure.

For a row R and the baseline B run with the same seeds, the paired difference of a metric is
``d_s = R_s − B_s`` per seed ``s``; its interval is ``mean(d) ± t_{n−1, 0.975} · sd(d) / √n``
(sample sd, ddof = 1). Pairing removes what the seed shares between rows (initial weights and
data order, see tests/test_study.py), so it is tighter than comparing the rows' means.

    python -m sfs_jax.studies.stats SWEEP_DIR --baseline vanilla [--split test] [--name STEM]

writes ``STEM.{json,md,png}`` (default ``paired[_SPLIT]``) next to ``sweep.json`` and prints the
JSON last; a second baseline needs its own ``--name``, or it overwrites the first's files.

``--earlier PAIRED.json`` (repeatable) adds the per-seed differences of an earlier ``paired.json``
for seeds whose run folders are gone (a machine that went with its scratch disk): the intervals
are then over the union of seeds, and ``earlier_seeds`` names the seeds taken from each file. A
seed both sources hold must have the same difference (``checked_seeds``): only such a seed checks
that the two describe one study, so keep one run's files where both can see them.

Both rows of a pair must have trained on the same code. Where the runs recorded it (``code`` in
each ``run.json``, written by the sweep), a pair whose rows differ is refused, naming the seed and
both commits, unless ``--allow-mixed-code``; ``code`` in the output lists, per row, the seeds
checked equal, those that differ and those that cannot be checked (a run that recorded no commit,
or trained on a modified checkout).
"""

from __future__ import annotations

import argparse
import json
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sfs_jax import files, viz
from sfs_jax.metrics import metric_value
from sfs_jax.studies.aggregate import RunResult, load_results, result_file
from sfs_jax.studies.confusion import NONTRAV, TRAV

#: Default metrics: mIoU, both curbs' IoU, and how often each curb is taken for the other.
METRICS = ("miou", TRAV, NONTRAV, f"{TRAV}→{NONTRAV}", f"{NONTRAV}→{TRAV}")


def t_interval(diffs: Sequence[float], level: float = 0.95) -> dict[str, Any]:
    """Mean, sample sd, n and the two-sided t-interval of ``diffs`` (None bounds when n < 2)."""
    from scipy import stats

    d = np.asarray([float(x) for x in diffs], np.float64)
    n = int(d.size)
    mean = float(d.mean()) if n else math.nan
    if n < 2:
        return {"mean": mean, "sd": None, "n": n, "lo": None, "hi": None, "t": None}
    sd = float(d.std(ddof=1))
    t = float(stats.t.ppf(0.5 + level / 2, n - 1))
    half = t * sd / math.sqrt(n)
    return {"mean": mean, "sd": sd, "n": n, "lo": mean - half, "hi": mean + half, "t": t}


def _finished_by_row(results: Sequence[RunResult]) -> dict[str, dict[int, RunResult]]:
    """Finished runs as ``{row label: {seed: run}}`` (the row label is the group folder)."""
    out: dict[str, dict[int, RunResult]] = {}
    for r in results:
        seed = r.seed
        if seed is None:  # a folder of workdirs: the seed is in the run's folder name
            found = re.fullmatch(r"seed=(-?\d+)", Path(r.name).name)
            seed = int(found.group(1)) if found else None
        if r.eval is None or seed is None:
            continue
        out.setdefault(r.label or r.group, {})[int(seed)] = r
    return out


def by_group_and_seed(results: Sequence[RunResult]) -> dict[str, dict[int, Mapping[str, Any]]]:
    """Finished runs as ``{row label: {seed: eval}}`` (the row label is the group folder)."""
    return {label: {s: r.eval for s, r in seeds.items()}
            for label, seeds in _finished_by_row(results).items()}


def same_code(a: Sequence[Mapping[str, Any]] | None,
              b: Sequence[Mapping[str, Any]] | None) -> bool | None:
    """Whether two runs' ``code`` records (:func:`sfs_jax.studies.record.with_code`) are one
    code: False where their versions or commits differ, True where both name the same unmodified
    commits, None where that cannot be told (a record missing, no commit, a modified checkout)."""
    if not a or not b:
        return None
    key = [[(c.get("version"), c.get("commit")) for c in codes] for codes in (a, b)]
    if key[0] != key[1]:
        return False
    return True if all(c.get("commit") and not c.get("modified") for c in (*a, *b)) else None


def _commits(codes: Sequence[Mapping[str, Any]]) -> str:
    """A code record for a message: short commits (or versions) in order of the starts."""
    def one(c: Mapping[str, Any]) -> str:
        name = str(c["commit"])[:12] if c.get("commit") else f"version {c.get('version')}"
        return name + (" (modified)" if c.get("modified") else "")

    return " then ".join(one(c) for c in codes)


def code_check(results: Sequence[RunResult], baseline: str) -> dict[str, Any]:
    """Per row but ``baseline``: the seeds whose two runs trained on the same code (``same``),
    on different code (``different``: seed → [row's, baseline's commits]) and those that cannot
    be checked (``unknown``)."""
    runs = _finished_by_row(results)
    base = runs.get(baseline, {})
    out: dict[str, Any] = {}
    for label, seeds in runs.items():
        if label == baseline:
            continue
        row: dict[str, Any] = {"same": [], "different": {}, "unknown": []}
        for s in sorted(set(seeds) & set(base)):
            verdict = same_code(seeds[s].code, base[s].code)
            if verdict is False:
                row["different"][s] = [_commits(seeds[s].code), _commits(base[s].code)]
            else:
                row["same" if verdict else "unknown"].append(s)
        out[label] = row
    return out


def mixed_code_error(check: Mapping[str, Any], baseline: str) -> str | None:
    """One message naming every pair whose rows trained on different code, or None."""
    found = [f"row '{label}' seed {s} trained on {mine}, '{baseline}' on {theirs}"
             for label, row in check.items() for s, (mine, theirs) in row["different"].items()]
    if not found:
        return None
    return ("not seed pairs, their rows trained on different code: " + "; ".join(found)
            + " (train the partner on its row's commit, or pass --allow-mixed-code)")


def paired_differences(rows: Mapping[str, Mapping[int, Mapping[str, Any]]], baseline: str,
                       metrics: Sequence[str] = METRICS) -> dict[str, Any]:
    """For every row but ``baseline`` and every metric: per-seed differences (in IoU points,
    ×100) over the seeds both rows finished, and their :func:`t_interval`."""
    if baseline not in rows:
        raise ValueError(f"baseline row '{baseline}' not among the finished rows {sorted(rows)}")
    base = rows[baseline]
    out: dict[str, Any] = {"baseline": baseline, "metrics": list(metrics), "rows": {}}
    for label, seeds in rows.items():
        if label == baseline:
            continue
        per_metric = {}
        for m in metrics:
            pairs = {s: (metric_value(seeds[s], m), metric_value(base[s], m))
                     for s in sorted(set(seeds) & set(base))}
            diffs = {s: 100 * (a - b) for s, (a, b) in pairs.items()
                     if a is not None and b is not None}
            per_metric[m] = {"per_seed": diffs, **t_interval(list(diffs.values()))}
        out["rows"][label] = per_metric
    return out


def merge_earlier(paired: Mapping[str, Any], earlier: Mapping[str, Any], source: str = "earlier"
                  ) -> dict[str, Any]:
    """``paired`` with the per-seed differences of ``earlier`` added for the seeds it lacks, over
    ``paired``'s metrics, intervals recomputed; a row only ``earlier`` holds is added.

    Refused (``ValueError`` naming ``source``): another baseline, another split (``result_file``,
    where both files name theirs), or a seed in both whose differences are further apart than
    1e-6 points. Seeds in both are what checks that the two describe one study;
    ``checked_seeds`` lists them per row and source, ``earlier_seeds`` the seeds taken from
    each source."""
    if earlier.get("baseline") != paired["baseline"]:
        raise ValueError(f"{source}: baseline '{earlier.get('baseline')}', not "
                         f"'{paired['baseline']}'")
    theirs, ours = earlier.get("result_file"), paired.get("result_file")
    if theirs and ours and theirs != ours:
        raise ValueError(f"{source}: differences of {theirs}, not of {ours}")
    metrics = list(paired["metrics"])
    rows: dict[str, Any] = {}
    taken: dict[str, set[int]] = {}
    checked: dict[str, set[int]] = {}
    for label in list(paired["rows"]) + [r for r in earlier["rows"] if r not in paired["rows"]]:
        now, old = paired["rows"].get(label, {}), earlier["rows"].get(label, {})
        rows[label] = {}
        for m in metrics:
            seeds = {int(s): float(d) for s, d in (now.get(m) or {}).get("per_seed", {}).items()}
            for s, d in (old.get(m) or {}).get("per_seed", {}).items():
                s = int(s)
                if s not in seeds:
                    seeds[s] = float(d)
                    taken.setdefault(label, set()).add(s)
                elif abs(seeds[s] - float(d)) > 1e-6:
                    raise ValueError(f"{source}: row '{label}', {m}, seed {s}: {float(d):+.6f} "
                                     f"there, {seeds[s]:+.6f} here; not the same study")
                else:
                    checked.setdefault(label, set()).add(s)
            ordered = dict(sorted(seeds.items()))
            rows[label][m] = {"per_seed": ordered, **t_interval(list(ordered.values()))}

    def add(field: str, found: dict[str, set[int]]) -> dict[str, Any]:
        out = {label: dict(by) for label, by in paired.get(field, {}).items()}
        for label, seeds in found.items():
            out.setdefault(label, {})[source] = sorted(seeds)
        return out

    return {**paired, "rows": rows, "earlier_seeds": add("earlier_seeds", taken),
            "checked_seeds": add("checked_seeds", checked)}


def to_markdown(paired: Mapping[str, Any]) -> str:
    metrics = paired["metrics"]
    lines = [f"Paired difference to **{paired['baseline']}** (points ×100 of IoU, or of the share "
             "of A's pixels predicted B for A→B; mean [95 % t-interval],"
             " n seeds)", "", "| row | " + " | ".join(metrics) + " |",
             "|---|" + "---|" * len(metrics)]
    for label, per in paired["rows"].items():
        cells = []
        for m in metrics:
            s = per[m]
            if s["lo"] is None:
                cells.append(f"{s['mean']:+.2f} (n={s['n']})" if s["n"] else "–")
            else:
                cells.append(f"{s['mean']:+.2f} [{s['lo']:+.2f}, {s['hi']:+.2f}] (n={s['n']})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for label, by_source in paired.get("earlier_seeds", {}).items():
        for source, seeds in by_source.items():
            same = paired.get("checked_seeds", {}).get(label, {}).get(source, [])
            check = (f"seed(s) {', '.join(map(str, same))} in both agree" if same else
                     "no seed in both, so nothing checks that it is the same study")
            lines.append(f"\n{label}: seed(s) {', '.join(map(str, seeds))} from {source} "
                         f"(not among this folder's finished runs); {check}.")
    for label, row in paired.get("code", {}).items():
        parts = []
        if row["same"]:
            parts.append(f"seed(s) {', '.join(map(str, row['same']))} on the same commit")
        for s, (mine, theirs) in row["different"].items():
            parts.append(f"seed {s} on different code ({mine} against {theirs})")
        if row["unknown"]:
            parts.append(f"seed(s) {', '.join(map(str, row['unknown']))} not checkable (no "
                         "commit recorded, or a modified checkout)")
        if parts:
            lines.append(f"\nCode, {label} against {paired['baseline']}: " + "; ".join(parts)
                         + ".")
    return "\n".join(lines) + "\n"


def plot_paired(paired: Mapping[str, Any], path: str | Path) -> Path:
    """One panel per metric: every seed's difference (dots) and the mean with its interval."""
    import matplotlib.pyplot as plt  # viz has chosen the Agg backend

    metrics, labels = paired["metrics"], list(paired["rows"])
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.4), squeeze=False)
    for ax, m in zip(axes[0], metrics, strict=True):
        for i, label in enumerate(labels):
            s = paired["rows"][label][m]
            ys = list(s["per_seed"].values())
            ax.scatter([i] * len(ys), ys, s=14, alpha=0.7, color="tab:blue")
            for seed, y in s["per_seed"].items():
                ax.annotate(str(seed), (i, y), xytext=(4, 0), textcoords="offset points",
                            fontsize=6, color="grey")
            if s["lo"] is not None:
                ax.errorbar([i + 0.18], [s["mean"]], color="black", capsize=4, marker="s",
                            yerr=[[s["mean"] - s["lo"]], [s["hi"] - s["mean"]]])
        ax.axhline(0, color="grey", lw=1, ls="--")
        ax.set_xlim(-0.5, len(labels) - 0.5)  # a lone row keeps its dots beside its interval
        ax.set_xticks(range(len(labels)), labels, rotation=20, fontsize=7)
        ax.set_title(f"{m}: row − {paired['baseline']}", fontsize=9)
        ax.set_ylabel("points")
    return viz.save_figure(fig, path, dpi=110)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sweep_dir")
    p.add_argument("--baseline", default="vanilla")
    p.add_argument("--baseline-eval", default="",
                   help="an eval.json that is the baseline of every seed (e.g. a frozen net's)")
    p.add_argument("--split", default=None)
    p.add_argument("--metrics", nargs="+", default=list(METRICS))
    p.add_argument("--earlier", action="append", default=[], metavar="PAIRED_JSON",
                   help="an earlier paired.json whose seeds' folders are gone (repeatable)")
    p.add_argument("--name", default="",
                   help="stem of the output files (default: paired[_SPLIT])")
    p.add_argument("--allow-mixed-code", action="store_true",
                   help="pair rows that recorded different code (marked in the output)")
    args = p.parse_args(argv)
    sweep_dir = Path(args.sweep_dir)
    results, _ = load_results(sweep_dir, args.split)
    rows = by_group_and_seed(results)
    check: dict[str, Any] = {}
    if args.baseline_eval:
        fixed = json.loads(Path(args.baseline_eval).read_text())
        rows[args.baseline] = {s: fixed for seeds in rows.values() for s in seeds}
    else:
        check = code_check(results, args.baseline)
        error = mixed_code_error(check, args.baseline)
        if error and not args.allow_mixed_code:
            raise SystemExit(f"error: {sweep_dir}: {error}")
    paired = {**paired_differences(rows, args.baseline, args.metrics),
              "result_file": result_file(args.split), "code": check}
    for path in args.earlier:
        earlier = files.read_json(path)
        if earlier is None:
            raise SystemExit(f"error: {path}: no such paired.json")
        paired = merge_earlier(paired, earlier, str(path))
    stem = args.name or "paired" + (f"_{args.split}" if args.split else "")
    files.write_text_atomic(sweep_dir / f"{stem}.json", json.dumps(paired, indent=1) + "\n")
    files.write_text_atomic(sweep_dir / f"{stem}.md", to_markdown(paired))
    plot_paired(paired, sweep_dir / f"{stem}.png")
    print(json.dumps(paired))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
