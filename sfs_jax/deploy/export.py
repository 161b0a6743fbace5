"""Deployment artefacts: a serialised ``jax.export`` module and an ONNX model.

``python -m sfs_jax.export --workdir DIR --height H --width W [--format onnx|stablehlo|both]
[--out DIR] [--checkpoint best] [--batch N] [--resize h w | --no-resize] [--check] [--bench N]``

Both artefacts compute the same function of one uint8 NHWC RGB batch of frames of ``H × W``
(eval mode, every variable closed over as a constant, BatchNorm reduced to a per-channel affine
map)::

    images uint8 [N, H, W, 3]  ->  scores float32 [N, H, W, C] (softmax),  ids int32 [N, H, W]

with the run's own preprocessing inside: the frame is resized to the run's ``data.eval_size``
(else ``data.train_resize``; ``--resize h w`` or ``--no-resize`` to choose) exactly as
``predict`` does, the network normalises it, and ids and scores come back at ``H × W``. So the
artefact and ``Predictor.from_workdir(DIR).predict`` answer the same for the same frame. Each is
written with a JSON sidecar ``<file>.json`` (input shape, colour order, ``preprocessing``, class
table, model config, source checkpoint), so a deployment needs the artefact, the sidecar and a
runtime:

* ``model_HxW.jaxexport``: ``jax.export.export(jax.jit(fn))(spec).serialize()``; load with
  :func:`load_stablehlo` (``jax.export.deserialize`` + ``.call``; no model code) or
  ``Predictor.from_export``. ``--batch 0`` exports a batch-polymorphic module.
* ``model_HxW.onnx``: via jax2onnx, run by onnxruntime (:class:`OnnxRunner`). Two rewrites make the
  traced graph exportable, both exact: the jaxpr is flattened with its constant sub-expressions
  folded (BatchNorm's ``scale·rsqrt(var+eps)``; see :func:`simplified`), and max-pooling
  (``reduce_window_max``) is re-expressed as pad + strided slices + maximum (or a reshape + max
  when window = stride, as in DCRM), because jax2onnx 0.12 lowers it to a MaxPool that
  onnxruntime rejects ("Unsupported pooling size"), and its patched ``flax.linen.max_pool`` drops
  explicit padding.

``--check`` compares each artefact with ``Predictor.predict`` on a synthetic scene of the export
size; ``--bench N`` times it.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from sfs_jax import files
from sfs_jax.deploy.artifact import (
    ExportError,
    export_stablehlo,
    input_spec,
    load_stablehlo,
    preprocessing,
    sample_images,
    sidecar,
)
from sfs_jax.deploy.onnx import OnnxRunner, agreement, export_onnx
from sfs_jax.deploy.predictor import Predictor
from sfs_jax.timing import time_calls

FORMATS = ("onnx", "stablehlo", "both")


def export_workdir(workdir: str | Path, height: int, width: int, *, fmt: str = "both",
                   out: str | Path | None = None, checkpoint: str = "best", batch: int = 1,
                   check: bool = False, bench: int = 0,
                   resize: Sequence[int] | str | None = "config") -> dict[str, Any]:
    """Export the model of a training workdir for ``height × width`` frames; returns paths
    (+ checks / timings). ``resize``: ``'config'`` (the run's eval size, as ``predict``),
    ``(h, w)`` or ``None`` (the network runs at the frame size)."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got '{fmt}'")
    predictor = Predictor.from_workdir(workdir, checkpoint, resize_to=resize)
    fn = predictor.export_function()
    out = Path(out) if out else Path(workdir) / "export"
    stem = f"model_{height}x{width}"
    steps = preprocessing((height, width), predictor.resize_to)
    report: dict[str, Any] = {"workdir": str(workdir), "height": height, "width": width,
                              "batch": batch or "any", "network_size": steps["network_size"]}
    info = {"model": predictor.info.get("model"), "preprocessing": steps,
            "source": {k: predictor.info.get(k) for k in ("workdir", "checkpoint", "step")}}
    images = sample_images(height, width, batch or 1) if (check or bench) else None
    reference = None
    if images is not None:  # what predict answers for these frames
        ids, scores = predictor.predict(images, return_scores=True)
        reference = (scores, ids.astype(np.int32))
    if fmt in ("stablehlo", "both"):
        spec = input_spec(height, width, batch or None)
        path = export_stablehlo(fn, spec, out / f"{stem}.jaxexport",
                                sidecar(spec.shape, predictor.class_table, fmt="jax.export",
                                        info=info))
        report["stablehlo"] = str(path)
        if images is not None:
            exported, _ = load_stablehlo(path)
            call = jax.jit(exported.call)
            report["stablehlo_check"] = agreement(reference, jax.device_get(call(images)))
            if bench:
                report["stablehlo_bench"] = time_calls(
                    lambda: jax.block_until_ready(call(images)), bench)
    if fmt in ("onnx", "both"):
        spec = input_spec(height, width, batch or 1)
        path = export_onnx(fn, spec, out / f"{stem}.onnx",
                           sidecar(spec.shape, predictor.class_table, fmt="onnx", info=info))
        report["onnx"] = str(path)
        if images is not None:
            runner = OnnxRunner(path)
            report["onnx_check"] = agreement(reference, runner(images))
            if bench:
                report["onnx_bench"] = time_calls(lambda: runner(images), bench)
    if bench and images is not None:
        jitted = jax.jit(fn)
        report["jax_bench"] = time_calls(lambda: jax.block_until_ready(jitted(images)), bench)
    for key in ("jax_bench", "stablehlo_bench", "onnx_bench"):
        if key in report:
            report[key]["fps"] = (batch or 1) * 1e3 / report[key]["latency_ms"]
    return report


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.export", description=__doc__.split("\n")[0])
    p.add_argument("--workdir", required=True, help="training workdir (config.json, checkpoints/)")
    p.add_argument("--height", type=int, required=True)
    p.add_argument("--width", type=int, required=True)
    p.add_argument("--format", default="both", choices=FORMATS)
    p.add_argument("--out", default=None, help="output folder (default WORKDIR/export)")
    p.add_argument("--checkpoint", default="best", help="best | last | STEP")
    p.add_argument("--batch", type=int, default=1,
                   help="batch size; 0 = any (StableHLO only; ONNX then uses 1)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--resize", nargs=2, type=int, metavar=("H", "W"), default=None,
                      help="run the network at H×W inside the artefact (default: the run's "
                           "data.eval_size, else data.train_resize, as predict does)")
    size.add_argument("--no-resize", action="store_true",
                      help="run the network at the frame size (--height × --width)")
    p.add_argument("--check", action="store_true",
                   help="compare each artefact with predict on a synthetic scene")
    p.add_argument("--bench", type=int, default=0, metavar="N",
                   help="time N calls of the JAX model and of each artefact")
    return p.parse_args(list(argv))


@files.one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.height < 1 or args.width < 1 or args.batch < 0:
        print("error: --height/--width must be positive and --batch >= 0", file=sys.stderr)
        return 2
    try:
        report = export_workdir(args.workdir, args.height, args.width, fmt=args.format,
                                out=args.out, checkpoint=args.checkpoint, batch=args.batch,
                                check=args.check, bench=args.bench,
                                resize=None if args.no_resize else (args.resize or "config"))
    except (ExportError, FileNotFoundError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # checkpoint errors and the like: one line, not a traceback
        why = files.error_line(e) if isinstance(e, OSError) else f"{type(e).__name__}: {e}"
        print(f"error: {why}", file=sys.stderr)
        return 1
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
