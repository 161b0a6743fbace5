"""Is the budget long enough? Val curves of training runs side by side, and the plateau rule.

A budget is long enough when val mIoU has stopped rising: it gains less than ``--tol`` points
over the last ``--fraction`` of training (the study's rule: half a point over the last quarter). The
gain is the last val mIoU minus the val mIoU at the last evaluation at or before
``(1 − fraction) · last step``; a run whose curve has no evaluation that early is "too short to
tell". The curves also show per-class val IoU (``--classes``, default the two curbs) where the
run logged it.

    python -m sfs_jax.studies.budget WORKDIR [WORKDIR …] [--labels A B …] --out DIR

writes ``DIR/budget.{json,md,png}`` and prints the JSON last.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sfs_jax import files, viz
from sfs_jax.studies.confusion import NONTRAV, TRAV


def val_curve(workdir: str | Path) -> list[dict[str, Any]]:
    """The run's val evaluations from ``metrics.jsonl``, one per step (a resumed run's repeat
    of a step keeps the later row), in step order."""
    path = Path(workdir) / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no metrics (is {workdir} a training workdir?)")
    by_step = {int(r["step"]): r for r in viz.read_metrics(path) if "val_miou" in r}
    return [by_step[s] for s in sorted(by_step)]


def plateau(steps: Sequence[int], values: Sequence[float], fraction: float = 0.25,
            tol: float = 0.005) -> dict[str, Any]:
    """The plateau rule on one curve (values as fractions, ``tol`` too)."""
    if len(steps) != len(values) or not steps:
        raise ValueError("plateau needs one value per step and at least one step")
    last = int(steps[-1])
    start = (1.0 - fraction) * last
    earlier = [i for i, s in enumerate(steps) if s <= start]
    best = max(range(len(values)), key=lambda i: values[i])
    out: dict[str, Any] = {"last_step": last, "final": float(values[-1]),
                           "best": float(values[best]), "best_step": int(steps[best]),
                           "fraction": fraction, "tol": tol}
    if not earlier:
        return {**out, "ref_step": None, "gain": None, "plateau": None}
    ref = earlier[-1]
    gain = float(values[-1]) - float(values[ref])
    return {**out, "ref_step": int(steps[ref]), "gain": gain, "plateau": gain < tol}


def summarise_run(workdir: str | Path, label: str, fraction: float, tol: float,
                  classes: Sequence[str]) -> dict[str, Any]:
    curve = val_curve(workdir)
    if not curve:
        raise ValueError(f"{Path(workdir) / 'metrics.jsonl'}: no val evaluation yet")
    steps = [int(r["step"]) for r in curve]
    miou = [float(r["val_miou"]) for r in curve]
    config = files.read_json(Path(workdir) / "config.json") or {}
    planned = (config.get("train") or {}).get("steps")
    per_class = {c: [(r.get("val_iou") or {}).get(c) for r in curve] for c in classes}
    return {"label": label, "workdir": str(workdir), "planned_steps": planned,
            "complete": planned is not None and steps[-1] >= int(planned),
            **plateau(steps, miou, fraction, tol),
            "curve": {"step": steps, "miou": miou, **per_class}}


def to_markdown(runs: Sequence[dict[str, Any]]) -> str:
    def pts(v: float | None) -> str:
        return "—" if v is None else f"{100 * v:+.2f}"

    lines = ["| run | steps (planned) | final val mIoU | best (step) | gain over last quarter "
             "| plateau |", "|---|---|---|---|---|---|"]
    for r in runs:
        verdict = {True: "yes", False: "no", None: "too short to tell"}[r["plateau"]]
        lines.append(f"| {r['label']} | {r['last_step']} ({r['planned_steps']}) | "
                     f"{100 * r['final']:.2f} | {100 * r['best']:.2f} ({r['best_step']}) | "
                     f"{pts(r['gain'])} (from step {r['ref_step']}) | {verdict} |")
    tol = runs[0]["tol"] if runs else 0.005
    frac = runs[0]["fraction"] if runs else 0.25
    lines.append(f"\nPlateau: val mIoU gains < {100 * tol:.2f} points over the last "
                 f"{frac:.0%} of the steps.")
    return "\n".join(lines) + "\n"


def plot(runs: Sequence[dict[str, Any]], classes: Sequence[str], path: str | Path) -> Path:
    import matplotlib.pyplot as plt  # viz has chosen the Agg backend

    panels = ["miou", *classes]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, key in zip(axes[0], panels, strict=True):
        for r in runs:
            pairs = [(s, v) for s, v in zip(r["curve"]["step"], r["curve"][key], strict=True)
                     if v is not None]
            if pairs:
                ax.plot([s for s, _ in pairs], [100 * v for _, v in pairs], marker="o", ms=3,
                        label=r["label"])
        ax.set_title("val mIoU (%)" if key == "miou" else f"val IoU (%): {key}")
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    return viz.save_figure(fig, path, dpi=110)


@files.one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("workdirs", nargs="+")
    p.add_argument("--labels", nargs="+", default=None, help="default: the workdirs' names")
    p.add_argument("--out", required=True, help="folder for budget.{json,md,png}")
    p.add_argument("--fraction", type=float, default=0.25)
    p.add_argument("--tol", type=float, default=0.5, help="points of mIoU")
    p.add_argument("--classes", nargs="*", default=[TRAV, NONTRAV])
    args = p.parse_args(argv)
    labels = args.labels or [Path(w).name for w in args.workdirs]
    if len(labels) != len(args.workdirs):
        p.error(f"{len(labels)} labels for {len(args.workdirs)} workdirs")
    try:
        runs = [summarise_run(w, lab, args.fraction, args.tol / 100, args.classes)
                for w, lab in zip(args.workdirs, labels, strict=True)]
    except ValueError as e:
        p.error(str(e))
    out = Path(args.out)
    files.write_text_atomic(out / "budget.md", to_markdown(runs))
    plot(runs, args.classes, out / "budget.png")
    files.report_json(runs, out / "budget.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
