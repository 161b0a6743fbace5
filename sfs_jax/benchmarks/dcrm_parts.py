"""What a trained DCRM's two filter parts each do (the study's mechanism question, end to end).

DCRM's per-pixel filter is ``W(x) = h(x)·K + b`` (``FilterHead``: the generator's features ``h``,
its last layer's kernel ``K`` and bias ``b``). Over a split's pixels it splits into the one
matrix every pixel shares, its mean ``W̄ = E[h]·K + b`` (``h`` are ReLU features, so ``E[h]·K``
is part of it, not only ``b``), and what differs from pixel to pixel, ``(h − E[h])·K``. The
adjustment ``T = W·P`` and ASN are linear in ``(K, b)``, so each part can be switched off exactly
by setting parameters. A run's four versions are evaluated on a split:

* ``full``: the run as trained;
* ``shared_only``: ``K = 0``, ``b = W̄``: every pixel gets the mean filter (one filter shared
  by all pixels, as in Table 2's "pooled shared matrix" row, here this run's own mean);
* ``per_pixel_only``: ``b = −E[h]·K``: the filter's variation around its mean alone;
* ``none``: ``K = b = 0``, the network's scores before DCRM.

In a run trained end to end the network has adapted to its DCRM, so ``none`` is not a vanilla
network: the drops say how much of the trained result each part carries, not what DCRM adds over
training without it (Table 2 answers that). Each version writes
``OUT/<version>/seed=<the run's seed>/eval.json`` (one ``OUT`` per row and split), so

    python -m sfs_jax.benchmarks.dcrm_parts --workdirs W/DCRM/seed=0 W/DCRM/seed=1 --out OUT
    python -m sfs_jax.studies.stats OUT --baseline full

gives the paired differences to the trained module. A rerun keeps the files on record (it resumes)
and refuses one written for another run, split or image count. Prints one JSON object last.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import numpy as np

from sfs_jax import data as data_lib
from sfs_jax import evaluation, files, metrics, run
from sfs_jax.models.dcrm import DCRM
from sfs_jax.models.layers import ConvBNReLU

VERSIONS = ("full", "shared_only", "per_pixel_only", "none")
CURBS = ("Traversable curb", "Non-traversable curb")


def filter_head(params: Mapping[str, Any], workdir: str | Path = "") -> Mapping[str, Any]:
    """The ``gen_out`` parameters (``kernel``, ``bias``) of the run's dynamic DCRM."""
    head = params.get("dcrm", {}).get("gen_out")
    if head is None:
        raise ValueError(f"{workdir or 'the run'} has no dynamic DCRM (model.dcrm.enabled and "
                         f"model.dcrm.filter='dynamic' are needed to split its filter)")
    return head


def mean_features(r: run.Run, params: Mapping[str, Any], batch_stats: Mapping[str, Any],
                  split: str, num_images: int = 0) -> np.ndarray:
    """``E[h]``: the generator's features averaged over every pixel of the split (DCRM's input
    taken from the network as it runs, the generator's layers applied to it in eval mode)."""
    hidden = [int(w) for w in r.config.model.dcrm.hidden]

    def features(variables: Any, images: jax.Array) -> jax.Array:
        inputs = []

        def grab(next_fun, args, kwargs, context):
            if isinstance(context.module, DCRM) and context.method_name == "__call__":
                inputs.append(args[0])
            return next_fun(*args, **kwargs)

        with nn.intercept_methods(grab):
            r.model.apply(variables, images, train=False)
        h = inputs[0]
        for i, width in enumerate(hidden):
            layer = {k: variables[k]["dcrm"][f"gen_{i}"] for k in ("params", "batch_stats")}
            h = ConvBNReLU(width, 3).apply(layer, h, False)
        return h

    features = jax.jit(features)
    variables = {"params": params, "batch_stats": batch_stats}
    total, count = 0.0, 0
    for batch in data_lib.eval_batches(r.config.data, split, num_images=num_images):
        real = np.array([name is not None for name in batch["name"]])
        h = np.asarray(features(variables, batch["image"]), np.float64)[real]
        total, count = total + h.sum(axis=(0, 1, 2)), count + h[..., 0].size
    return np.asarray(total / max(count, 1), np.float32)


def mean_filter(params: Mapping[str, Any], mean_h: np.ndarray) -> np.ndarray:
    """``W̄ = E[h]·K + b``, the filter averaged over the split's pixels (flattened C×C)."""
    head = filter_head(params)
    return mean_h @ np.asarray(head["kernel"])[0, 0] + np.asarray(head["bias"])


def version_params(params: Mapping[str, Any], version: str, mean_h: np.ndarray
                   ) -> dict[str, Any]:
    """``params`` with DCRM's last layer set for ``version`` (see the module docstring)."""
    head = filter_head(params)
    kernel, bias = np.asarray(head["kernel"]), np.asarray(head["bias"])
    shared = mean_filter(params, mean_h)
    zero = np.zeros_like(kernel)
    kept = {"full": (kernel, bias), "shared_only": (zero, shared),
            "per_pixel_only": (kernel, bias - shared), "none": (zero, np.zeros_like(bias))}
    if version not in kept:
        raise ValueError(f"unknown version {version!r} (known: {VERSIONS})")
    k, b = kept[version]
    return {**params, "dcrm": {**params["dcrm"], "gen_out": {"kernel": k, "bias": b}}}


def curb_figures(summary: Mapping[str, Any]) -> dict[str, float | None]:
    """mIoU, both curbs' IoU and each curb's share taken for the other, in points (``None``
    where the split has none of the class)."""
    t, n = CURBS
    read = {"miou": "miou", t: t, n: n, "trav→non-trav": f"{t}→{n}", "non-trav→trav": f"{n}→{t}"}
    values = {key: metrics.metric_value(summary, metric) for key, metric in read.items()}
    return {key: None if v is None else 100 * v for key, v in values.items()}


def curb_contrast(shared: np.ndarray, names: Sequence[str]) -> dict[str, float]:
    """Row ``W̄[trav] − W̄[non-trav]`` of the mean filter (flattened C×C ``shared``): how much
    each class's pooled score raises the traversable curb's adjustment over the non-traversable
    curb's, largest magnitude first."""
    c = len(names)
    w = np.asarray(shared, np.float64).reshape(c, c)
    t, n = (list(names).index(k) for k in CURBS)
    row = w[t] - w[n]
    return {names[j]: float(row[j]) for j in np.argsort(-np.abs(row))}


def _on_record(path: Path, expected: Mapping[str, Any]) -> dict[str, Any] | None:
    """The summary already at ``path``, if any; one written for another run is an error."""
    if not path.is_file():
        return None
    summary = json.loads(path.read_text())
    for key, value in expected.items():
        if summary.get(key) != value:
            raise ValueError(f"{path} holds {key}={summary.get(key)!r}, not {value!r}: "
                             f"use another --out for another run, split or image count")
    return summary


def evaluate_versions(workdir: str | Path, out: str | Path, split: str = "val",
                      num_images: int = 0, progress: bool = False) -> dict[str, Any]:
    """Evaluate the four versions of one run's DCRM; returns their figures and the run's seed."""
    r = run.load_run(workdir)
    host = jax.device_get(r.engine.get_state(r.state))
    filter_head(host.params, workdir)
    seed, names = int(r.config.seed), list(r.class_table.names)
    mean_h = mean_features(r, host.params, host.batch_stats, split, num_images)
    expected = {"workdir": str(workdir), "split": split, "requested_images": num_images}
    figures = {}
    for version in VERSIONS:
        path = Path(out) / version / f"seed={seed}" / "eval.json"
        summary = _on_record(path, expected)
        if summary is None:
            state = r.engine.put_state(host.replace(
                params=version_params(host.params, version, mean_h)))
            summary, _ = evaluation.evaluate_split(r.engine, state, r.config, split, names,
                                                   num_images=num_images, progress=progress)
            summary.update(expected)
            files.write_text_atomic(path, json.dumps(summary, indent=1))
        figures[version] = curb_figures(summary)
    return {"workdir": str(workdir), "seed": seed, "split": split, "versions": figures,
            "curb_contrast": curb_contrast(mean_filter(host.params, mean_h), names)}


def format_markdown(results: Sequence[Mapping[str, Any]]) -> str:
    """One table row per (run, version), then each run's largest curb-contrast weights."""
    head = ["run", "version", "mIoU", *CURBS, "trav→non-trav", "non-trav→trav"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for res in results:
        for version, f in res["versions"].items():
            lines.append(f"| seed {res['seed']} | {version} | " + " | ".join(
                "–" if f[k] is None else f"{f[k]:.2f}"
                for k in ("miou", *CURBS, "trav→non-trav", "non-trav→trav")) + " |")
    lines.append("\nMean filter W̄, traversable − non-traversable curb row (pooled input: "
                 "weight), largest three:\n")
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
