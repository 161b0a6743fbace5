"""What a trained DCRM's two filter parts each do (issue 17's mechanism question, end to end).

DCRM's per-pixel filter is ``W(x) = h(x)·K + b`` (``FilterHead``, the generator's last layer): the
kernel ``K`` makes it differ from pixel to pixel (the *dynamic* part, what the paper is about) and
the bias ``b`` is one C×C matrix every pixel shares (the *static* part: Table 2's "pooled shared
matrix" row). The adjustment ``T = W·P`` is linear in ``(K, b)``, and so is ASN, so switching one
part off (its parameters set to zero) leaves exactly the other part's adjustment. Each of a run's
four versions is evaluated on a split:

* ``full``: the run as trained;
* ``static_only``: ``K = 0``, every pixel gets the same filter;
* ``dynamic_only``: ``b = 0``;
* ``none``: both zero, the network's scores before DCRM.

In a run trained end to end the network has adapted to its DCRM, so ``none`` is not a vanilla
network: the drops say how much of the trained result each part carries, not what DCRM adds over
training without it (Table 2 answers that). Each version writes
``OUT/<version>/seed=<the run's seed>/eval.json``, so for several seeds of a row

    python -m sfs_jax.benchmarks.dcrm_parts --workdirs W/DCRM/seed=0 W/DCRM/seed=1 --out OUT
    python -m sfs_jax.studies.stats OUT --baseline full

gives the paired differences to the trained module. Existing files are kept (a rerun resumes).
Prints one JSON object last.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from sfs_jax import evaluation, files, run

VERSIONS = {  # name: (keep the dynamic part K, keep the static part b)
    "full": (True, True),
    "static_only": (False, True),
    "dynamic_only": (True, False),
    "none": (False, False),
}
CURBS = ("Traversable curb", "Non-traversable curb")


def filter_head(params: Mapping[str, Any], workdir: str | Path = "") -> Mapping[str, Any]:
    """The ``gen_out`` parameters (``kernel``, ``bias``) of the run's dynamic DCRM."""
    head = params.get("dcrm", {}).get("gen_out")
    if head is None:
        raise ValueError(f"{workdir or 'the run'} has no dynamic DCRM (model.dcrm.enabled and "
                         f"model.dcrm.filter='dynamic' are needed to split its filter)")
    return head


def version_params(params: Mapping[str, Any], keep_dynamic: bool, keep_static: bool
                   ) -> dict[str, Any]:
    """``params`` with DCRM's dynamic (``kernel``) and/or static (``bias``) part set to zero."""
    head = filter_head(params)
    kept = {"kernel": head["kernel"] if keep_dynamic else np.zeros_like(head["kernel"]),
            "bias": head["bias"] if keep_static else np.zeros_like(head["bias"])}
    return {**params, "dcrm": {**params["dcrm"], "gen_out": kept}}


def curb_figures(summary: Mapping[str, Any]) -> dict[str, float | None]:
    """mIoU, both curbs' IoU and each curb's share taken for the other, in points (``None``
    where the split has none of the class)."""
    names = list(summary["iou"])
    cm = np.asarray(summary["confusion"], np.float64)
    t, n = (names.index(c) for c in CURBS)

    def points(value: float | None) -> float | None:
        return None if value is None else 100 * float(value)

    return {"miou": points(summary["miou"]), **{c: points(summary["iou"][c]) for c in CURBS},
            "trav→non-trav": points(cm[t, n] / cm[t].sum()) if cm[t].sum() else None,
            "non-trav→trav": points(cm[n, t] / cm[n].sum()) if cm[n].sum() else None}


def curb_contrast(params: Mapping[str, Any], names: Sequence[str]) -> dict[str, float]:
    """Row ``b[trav] − b[non-trav]`` of the static part's C×C matrix: how much each class's pooled
    score raises the traversable curb's adjustment over the non-traversable curb's (the context
    rule would put braille block first), largest magnitude first."""
    c = len(names)
    b = np.asarray(filter_head(params)["bias"], np.float64).reshape(c, c)
    t, n = (list(names).index(k) for k in CURBS)
    row = b[t] - b[n]
    return {names[j]: float(row[j]) for j in np.argsort(-np.abs(row))}


def evaluate_versions(workdir: str | Path, out: str | Path, split: str = "val",
                      num_images: int = 0, progress: bool = False) -> dict[str, Any]:
    """Evaluate the four versions of one run's DCRM; returns ``{version: figures}`` and its seed."""
    r = run.load_run(workdir)
    params = jax.device_get(r.state.params)
    filter_head(params, workdir)
    seed = int(r.config.seed)
    names = list(r.class_table.names)
    figures = {}
    for version, (keep_dynamic, keep_static) in VERSIONS.items():
        path = Path(out) / version / f"seed={seed}" / "eval.json"
        if path.is_file():
            summary = json.loads(path.read_text())
        else:
            state = r.engine.put_state(r.state.replace(
                params=version_params(params, keep_dynamic, keep_static)))
            summary, _ = evaluation.evaluate_split(r.engine, state, r.config, split, names,
                                                   num_images=num_images, progress=progress)
            summary["workdir"] = str(workdir)
            files.write_text_atomic(path, json.dumps(summary, indent=1))
        figures[version] = curb_figures(summary)
    return {"workdir": str(workdir), "seed": seed, "split": split, "versions": figures,
            "curb_contrast": curb_contrast(params, names)}


def format_markdown(results: Sequence[Mapping[str, Any]]) -> str:
    """One table row per (run, version)."""
    head = ["run", "version", "mIoU", *CURBS, "trav→non-trav", "non-trav→trav"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for res in results:
        for version, f in res["versions"].items():
            lines.append(f"| seed {res['seed']} | {version} | " + " | ".join(
                "–" if f[k] is None else f"{f[k]:.2f}"
                for k in ("miou", *CURBS, "trav→non-trav", "non-trav→trav")) + " |")
    lines.append("\nStatic matrix, traversable − non-traversable curb row (pooled input: weight), "
                 "largest three:\n")
    for res in results:
        top = list(res["curb_contrast"].items())[:3]
        lines.append(f"- seed {res['seed']}: " + ", ".join(f"{k} {v:+.3f}" for k, v in top))
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdirs", nargs="+", required=True, help="runs trained with dynamic DCRM")
    p.add_argument("--out", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--num-images", type=int, default=0, help="0: the whole split")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    results = []
    for workdir in args.workdirs:
        results.append(evaluate_versions(workdir, args.out, args.split, args.num_images,
                                         progress=not args.no_progress))
        print(format_markdown(results[-1:]), end="", flush=True)
    files.write_text_atomic(Path(args.out) / f"dcrm_parts_{args.split}.md",
                            format_markdown(results))
    print(json.dumps({"split": args.split, "runs": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
