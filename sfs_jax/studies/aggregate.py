"""Aggregate a sweep: ``python -m sfs_jax.aggregate SWEEP_DIR [--group-by KEY,KEY]``.

Reads every finished run's ``eval.json`` and ``config.json``, groups the runs by the sweep's
``group_by`` keys (read from each run's config, so the table shows what actually ran) and writes,
next to ``sweep.json``:

* ``summary.md``: the paper-style table, rows = groups ("BiSeNet / DCRM"), columns = n, mIoU and
  every class IoU, as mean ± sample standard deviation (ddof=1) over seeds, in %; then the
  safety table (non-traversable pixels predicted traversable, of all and of each such class:
  :func:`sfs_jax.metrics.traversability_confusion`); then every run;
* ``summary.csv``: the same numbers, one column per mean / std / n;
* ``summary.png``: per-class IoU bars with ±1 std error bars (one panel per network when the sweep
  is a product, e.g. vanilla vs DCRM side by side).

Without ``sweep.json`` (a folder of workdirs), runs are found by their ``eval.json`` and grouped by
``--group-by``, or by every config key that differs between them except the seed.

``--split test`` tabulates each run's ``eval_test.json`` instead (what ``python -m sfs_jax.evaluate
--split test`` or ``sweep --eval-split test`` writes) into ``summary_test.{md,csv,png}``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sfs_jax import files, metrics
from sfs_jax.config import flatten
from sfs_jax.run import NEUTRAL_KEYS
from sfs_jax.studies.naming import abbreviations, format_value
from sfs_jax.studies.record import RUN_RECORD

_SEED_DIR = re.compile(r"[A-Za-z_.]*seed=-?\d+")


@dataclasses.dataclass(frozen=True)
class RunResult:
    """One run of the sweep as found on disk (``eval`` is None unless it finished)."""

    name: str
    group: str
    label: str | None
    seed: int | None
    state: str
    config: dict[str, Any] | None  # flattened config.json (or the sweep's overrides)
    eval: dict[str, Any] | None
    error: str | None = None
    train_seconds: float | None = None  # from the run's own eval.json, whatever the split
    code: list[dict[str, Any]] | None = None  # the code versions it trained on (run.json)


@dataclasses.dataclass(frozen=True)
class Stat:
    """Mean and sample standard deviation (None when n < 2) of the values present, in %."""

    mean: float | None
    std: float | None
    n: int


@dataclasses.dataclass(frozen=True)
class GroupSummary:
    label: str
    values: dict[str, Any]  # group_by key → value
    parts: tuple[str, ...]  # the label's pieces, one per group_by key
    runs: tuple[str, ...]  # finished runs in the group
    miou: Stat
    iou: dict[str, Stat]
    unsafe: Stat = Stat(None, None, 0)  # non-traversable pixels predicted traversable
    unsafe_per_class: dict[str, Stat] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Summary:
    name: str
    group_by: tuple[str, ...]
    class_names: tuple[str, ...]
    groups: tuple[GroupSummary, ...]
    results: tuple[RunResult, ...]
    split: str | None = None
    hazard_classes: tuple[str, ...] = ()  # the non-traversable classes of the safety table


def mean_std(values: Sequence[float | None], scale: float = 100.0) -> Stat:
    """Statistics over the finite values (a class absent from a run's split gives None there)."""
    xs = np.asarray([scale * float(v) for v in values
                     if v is not None and math.isfinite(float(v))], np.float64)
    if xs.size == 0:
        return Stat(None, None, 0)
    std = float(np.std(xs, ddof=1)) if xs.size > 1 else None
    return Stat(float(np.mean(xs)), std, int(xs.size))


def result_file(split: str | None) -> str:
    """The per-run result a summary reads: ``eval.json`` (the run's own split) or
    ``eval_<split>.json``."""
    return "eval.json" if split is None else f"eval_{split}.json"


def _result(sweep_dir: Path, name: str, entry: Mapping[str, Any], split: str | None = None
            ) -> RunResult:
    workdir = sweep_dir / name
    evaluation = files.read_json(workdir / result_file(split))
    config = files.read_json(workdir / "config.json")
    config = flatten(config) if config is not None else dict(entry.get("overrides") or {})
    error = entry.get("error")
    if error is None and (workdir / "error.json").is_file():
        error = (files.read_json(workdir / "error.json") or {}).get("traceback")
    state = "done" if evaluation is not None else entry.get("state") or "pending"
    if state == "done" and evaluation is None:
        state = "partial"
    own = evaluation if split is None else files.read_json(workdir / "eval.json")
    code = entry.get("code") or (files.read_json(workdir / RUN_RECORD) or {}).get("code")
    return RunResult(name=name, group=entry.get("group") or str(Path(name).parent),
                     label=entry.get("label"), seed=entry.get("seed"), state=state,
                     config=config, eval=evaluation, error=error if evaluation is None else None,
                     train_seconds=(own or {}).get("train_seconds"), code=code)


def load_results(sweep_dir: str | Path, split: str | None = None
                 ) -> tuple[list[RunResult], dict[str, Any]]:
    """The runs of ``sweep_dir`` (``sweep.json``, else every ``**/eval.json``) and its metadata;
    with ``split``, their ``eval_<split>.json`` results."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise FileNotFoundError(f"sweep folder not found: {sweep_dir}")
    meta = files.read_json(sweep_dir / "sweep.json")
    if meta is not None:
        runs = [_result(sweep_dir, r["name"], r, split) for r in meta.get("runs", [])]
        return runs, meta
    runs = []
    for path in sorted(sweep_dir.rglob(result_file(split))):
        name = path.parent.relative_to(sweep_dir).as_posix()
        parent = Path(name).parent.as_posix()
        group = parent if _SEED_DIR.fullmatch(Path(name).name) and parent != "." else name
        runs.append(_result(sweep_dir, name, {"group": group}, split))
    return runs, {"name": sweep_dir.name, "group_by": None, "display": {}, "seed_key": "seed"}


def _class_table(done: Sequence[RunResult]) -> Any:
    """The runs' class table (their one ``data.classes``), None when they differ or it is gone."""
    specs = {(r.config or {}).get("data.classes") for r in done} - {None}
    if len(specs) != 1:
        return None
    from sfs_jax import classes

    try:
        return classes.get_class_table(specs.pop())
    except (ValueError, OSError):  # a table file that moved
        return None


def traversability(result: RunResult, table: Any) -> dict[str, Any] | None:
    """The run's safety figures: stored in its eval file, or (older files) computed from its
    confusion matrix with the class table's ``traversable`` flags."""
    names = list((result.eval or {}).get("iou") or {})
    flags = None
    if table is not None and all(n in table.names for n in names):
        flags = [bool(table.traversable[table.index(n)]) for n in names]
    return metrics.traversability_of(result.eval or {}, flags)


def class_order(done: Sequence[RunResult]) -> tuple[str, ...]:
    """The classes in their table's index order (eval.json files written before the class-order
    fix store them sorted by name).

    The table comes from the runs' ``data.classes``; names it does not know follow in the order
    the eval files list them.
    """
    found = list(dict.fromkeys(c for r in done for c in (r.eval.get("iou") or {})))
    table = _class_table(done)
    order = [n for n in table.names if n in found] if table is not None else []
    return tuple(order + [n for n in found if n not in order])


def auto_group_by(results: Sequence[RunResult], seed_key: str = "seed") -> tuple[str, ...]:
    """Config keys whose values differ between finished runs (the seed and neutral keys aside)."""
    configs = [r.config for r in results if r.eval is not None and r.config]
    if len(configs) < 2:
        return ()
    keys = list(dict.fromkeys(k for c in configs for k in c))
    return tuple(k for k in keys if k != seed_key and k not in NEUTRAL_KEYS
                 and len({json.dumps(c.get(k), sort_keys=True) for c in configs}) > 1)


def _display(display: Mapping[str, Any], key: str, value: Any, abbrev: Mapping[str, str]) -> str:
    pairs = display.get(key, [])
    pairs = pairs.items() if isinstance(pairs, Mapping) else pairs
    for v, text in pairs:
        if json.dumps(v) == json.dumps(value):
            return str(text)
    return f"{abbrev.get(key, key)}={format_value(value)}"


def summarise(results: Sequence[RunResult], group_by: Sequence[str] | None = None,
              display: Mapping[str, Any] | None = None, name: str = "sweep") -> Summary:
    """Group the finished runs and compute mean ± std over each group's seeds (a pure function).

    ``group_by=None`` makes each sweep entry (a run folder without its seed) one row; ``()`` makes
    all runs one row.
    """
    display = display or {}
    done = [r for r in results if r.eval is not None]
    class_names = class_order(done)
    abbrev = abbreviations(list(group_by or ()))
    order: dict[str, list[RunResult]] = {}
    values: dict[str, dict[str, Any]] = {}
    parts: dict[str, tuple[str, ...]] = {}
    for r in results:  # sweep order, so rows come in the order the sweep file lists them
        if group_by:
            vals = {k: (r.config or {}).get(k) for k in group_by}
            key = json.dumps(list(vals.values()), sort_keys=True)
            label = tuple(_display(display, k, v, abbrev) for k, v in vals.items())
        elif group_by is not None:  # no key: all runs are one group
            vals, key, label = {}, "", (name,)
        else:
            vals, key, label = {}, r.group, (r.label or r.group,)
        order.setdefault(key, [])
        values.setdefault(key, vals)
        parts.setdefault(key, label)
        if r.eval is not None:
            order[key].append(r)
    table = _class_table(done)
    safety = {r.name: traversability(r, table) or {} for r in done}
    hazards = tuple(dict.fromkeys(c for t in safety.values()
                                  for c in t.get("unsafe_per_class") or {}))
    groups = []
    for key, members in order.items():
        if not members:
            continue
        iou = {c: mean_std([(m.eval.get("iou") or {}).get(c) for m in members])
               for c in class_names}
        per = [safety[m.name] for m in members]
        groups.append(GroupSummary(
            label=" / ".join(parts[key]), values=values[key], parts=parts[key],
            runs=tuple(m.name for m in members),
            miou=mean_std([m.eval.get("miou") for m in members]), iou=iou,
            unsafe=mean_std([t.get("unsafe") for t in per]),
            unsafe_per_class={c: mean_std([(t.get("unsafe_per_class") or {}).get(c)
                                           for t in per]) for c in hazards}))
    splits = {r.eval.get("split") for r in done if r.eval.get("split")}
    return Summary(name=name, group_by=tuple(group_by or ()), class_names=class_names,
                   groups=tuple(groups), results=tuple(results),
                   split=splits.pop() if len(splits) == 1 else None, hazard_classes=hazards)


# ----------------------------------------------------------------------------- files


def format_stat(stat: Stat, n_expected: int | None = None, digits: int = 2) -> str:
    """``72.31 ± 0.45`` (just the mean when n = 1; ``–`` when absent; ``(n=3)`` when short)."""
    if stat.mean is None:
        return "–"
    text = f"{stat.mean:.{digits}f}"
    if stat.std is not None:
        text += f" ± {stat.std:.{digits}f}"
    if n_expected is not None and stat.n != n_expected:
        text += f" (n={stat.n})"
    return text


def _best(groups: Sequence[GroupSummary], get: Any, pick: Any = max) -> float | None:
    means = [get(g).mean for g in groups if get(g).mean is not None]
    if len(groups) < 2 or not means or min(means) == max(means):
        return None  # nothing to single out
    return pick(means)


def to_markdown(summary: Summary) -> str:
    """The paper-style table (best mean per column in bold), then the list of runs."""
    split = f" on the {summary.split} split" if summary.split else ""
    out = [f"# {summary.name}", "",
           f"IoU{split} in %, mean ± sample standard deviation (ddof=1) over seeds; n = finished "
           "runs in the group (a class absent from some runs' split shows its own n).", ""]
    head = " / ".join(abbreviations(list(summary.group_by)).values()) or "Group"
    columns = ["mIoU", *summary.class_names]
    getters = [lambda g: g.miou] + [lambda g, c=c: g.iou[c] for c in summary.class_names]
    if summary.groups:
        out.append("| " + " | ".join([head, "n", *columns]) + " |")
        out.append("|" + "---|" + "--:|" * (len(columns) + 1))
        bests = [_best(summary.groups, get) for get in getters]
        for g in summary.groups:
            n = len(g.runs)
            cells = []
            for get, best in zip(getters, bests, strict=True):
                text = format_stat(get(g), n)
                if best is not None and get(g).mean == best:
                    text = f"**{text}**"
                cells.append(text)
            out.append("| " + " | ".join([g.label, str(n), *cells]) + " |")
    else:
        out.append("No run has finished yet.")
    out += _safety_markdown(summary, head)
    out += ["", "## Runs", "", "| run | state | mIoU (%) | training (h) |", "|---|---|--:|--:|"]
    for r in summary.results:
        miou = (r.eval or {}).get("miou")
        hours = "" if r.train_seconds is None else f"{r.train_seconds / 3600:.2f}"
        out.append(f"| {r.name} | {r.state} | {'' if miou is None else f'{100 * miou:.2f}'} "
                   f"| {hours} |")
    failed = [r for r in summary.results if r.state == "failed" and r.error]
    if failed:
        out += ["", "## Failures", ""]
        for r in failed:
            last = r.error.strip().splitlines()[-1] if r.error.strip() else ""
            out.append(f"- `{r.name}`: {last}")
    return "\n".join(out) + "\n"


def _safety_markdown(summary: Summary, head: str) -> list[str]:
    """The safety table: how often each group calls drivable what is not (lowest in bold)."""
    if not summary.groups or all(g.unsafe.mean is None for g in summary.groups):
        return []
    columns = ["all non-traversable", *summary.hazard_classes]
    getters = [lambda g: g.unsafe] + [lambda g, c=c: g.unsafe_per_class[c]
                                      for c in summary.hazard_classes]
    out = ["", "## Traversability", "",
           "Non-traversable pixels predicted traversable (a robot would drive there), in % of "
           "each class's pixels, mean ± std over seeds; lower is safer.", "",
           "| " + " | ".join([head, "n", *columns]) + " |",
           "|" + "---|" + "--:|" * (len(columns) + 1)]
    lows = [_best(summary.groups, get, pick=min) for get in getters]
    for g in summary.groups:
        cells = []
        for get, low in zip(getters, lows, strict=True):
            text = format_stat(get(g), len(g.runs))
            cells.append(f"**{text}**" if low is not None and get(g).mean == low else text)
        out.append("| " + " | ".join([g.label, str(len(g.runs)), *cells]) + " |")
    return out


def to_csv(summary: Summary) -> str:
    """One row per group: label, the group_by values, n, then mean / std / n per metric (in %)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    names = ["mIoU", *summary.class_names, "unsafe",
             *[f"unsafe: {c}" for c in summary.hazard_classes]]
    header = ["group", *summary.group_by, "n"]
    for m in names:
        header += [f"{m} mean (%)", f"{m} std (%)", f"{m} n"]
    writer.writerow(header)

    def cell(x: float | None) -> str:
        return "" if x is None else f"{x:.4f}"

    for g in summary.groups:
        row = [g.label, *[json.dumps(g.values.get(k)) if not isinstance(g.values.get(k), str)
                          else g.values.get(k) for k in summary.group_by], len(g.runs)]
        for stat in [g.miou, *[g.iou[c] for c in summary.class_names], g.unsafe,
                     *[g.unsafe_per_class[c] for c in summary.hazard_classes]]:
            row += [cell(stat.mean), cell(stat.std), stat.n]
        writer.writerow(row)
    return buf.getvalue()


def _panels(summary: Summary) -> list[tuple[str, list[tuple[str, GroupSummary]]]]:
    """Panels of (legend, group) bars: one per leading-key value when the groups form a product."""
    groups = list(summary.groups)
    keys = summary.group_by
    if len(keys) >= 2:
        lead = {json.dumps([g.values[k] for k in keys[:-1]]) for g in groups}
        last = {json.dumps(g.values[keys[-1]]) for g in groups}
        if len(lead) * len(last) == len(groups) and len(lead) > 1 and len(last) > 1:
            panels: dict[str, list[tuple[str, GroupSummary]]] = {}
            for g in groups:
                panels.setdefault(" / ".join(g.parts[:-1]), []).append((g.parts[-1], g))
            return list(panels.items())
    return [("", [(g.label, g) for g in groups])]


def plot_summary(summary: Summary, path: str | Path) -> Path | None:
    """Per-class IoU bars (mIoU first) with ±1 std error bars; None when nothing has finished."""
    if not summary.groups:
        return None
    import matplotlib.pyplot as plt

    from sfs_jax import viz  # chooses the Agg backend

    panels = _panels(summary)
    cats = ["mIoU", *summary.class_names]
    most = max(len(bars) for _, bars in panels)
    width_in = min(18.0, max(10.0, len(cats) * (0.32 * most + 0.55)))
    fig, axes = plt.subplots(len(panels), 1, figsize=(width_in, max(5.0, 3.3 * len(panels) + 1.2)),
                             squeeze=False, sharex=True)
    colors = plt.get_cmap("tab10").colors
    x = np.arange(len(cats), dtype=float)
    for ax, (title, bars) in zip(axes[:, 0], panels, strict=True):
        w = 0.8 / len(bars)
        for i, (legend, g) in enumerate(bars):
            stats = [g.miou, *[g.iou[c] for c in summary.class_names]]
            mean = [np.nan if s.mean is None else s.mean for s in stats]
            err = [0.0 if s.std is None else s.std for s in stats]
            ax.bar(x + (i - (len(bars) - 1) / 2) * w, mean, w, yerr=err, capsize=2,
                   color=colors[i % len(colors)], label=f"{legend} (n={len(g.runs)})",
                   error_kw={"elinewidth": 0.8})
        ax.axvline(0.5, color="0.6", lw=0.8)
        ax.set_ylim(0, 100)
        ax.set_ylabel("IoU (%)")
        ax.grid(axis="y", alpha=0.3)
        ax.set_axisbelow(True)
        if title:
            ax.set_title(title, loc="left", fontsize=11)
        ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=9, frameon=False)
    axes[-1, 0].set_xticks(x, cats, rotation=30, ha="right")
    split = f" ({summary.split})" if summary.split else ""
    fig.suptitle(f"{summary.name}: IoU per class{split}, mean ± std over seeds", fontsize=12)
    return viz.save_figure(fig, path, dpi=110)


def aggregate(sweep_dir: str | Path, group_by: Sequence[str] | None = None,
              split: str | None = None) -> Summary:
    """Summarise ``sweep_dir`` and write ``summary.md``, ``summary.csv`` and ``summary.png``
    (``summary_<split>.*`` from the runs' ``eval_<split>.json`` with ``split``)."""
    sweep_dir = Path(sweep_dir)
    results, meta = load_results(sweep_dir, split)
    if group_by is None:
        group_by = meta.get("group_by")
        if group_by is None and not (sweep_dir / "sweep.json").is_file():
            group_by = auto_group_by(results, meta.get("seed_key", "seed"))
    name = meta.get("name") or sweep_dir.name
    summary = summarise(results, group_by, meta.get("display") or {},
                        name=name if split is None else f"{name} ({split})")
    stem = "summary" if split is None else f"summary_{split}"
    files.write_text_atomic(sweep_dir / f"{stem}.md", to_markdown(summary))
    files.write_text_atomic(sweep_dir / f"{stem}.csv", to_csv(summary))
    plot_summary(summary, sweep_dir / f"{stem}.png")
    return summary


@files.one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.aggregate",
                                description=__doc__.split("\n")[0])
    p.add_argument("sweep_dir")
    p.add_argument("--group-by", help="comma-separated config keys (default: the sweep's)")
    p.add_argument("--split", help="tabulate the runs' eval_<split>.json (default: eval.json)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    group_by = [k for k in args.group_by.split(",") if k] if args.group_by else None
    try:
        summary = aggregate(args.sweep_dir, group_by, args.split)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(to_markdown(summary), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
