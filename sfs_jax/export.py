"""Deployment artefacts: a serialised ``jax.export`` module and an ONNX model.

``python -m sfs_jax.export --workdir DIR --height H --width W [--format onnx|stablehlo|both]
[--out DIR] [--checkpoint best] [--batch N] [--check] [--bench N]``

Both artefacts compute the same function of one uint8 NHWC RGB batch (eval mode, every variable
closed over as a constant, BatchNorm reduced to a per-channel affine map)::

    images uint8 [N, H, W, 3]  ->  scores float32 [N, H, W, C] (softmax),  ids int32 [N, H, W]

and each is written with a JSON sidecar ``<file>.json`` (input shape, colour order, class table,
model config, source checkpoint), so a deployment needs the artefact, the sidecar and a runtime:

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

``--check`` compares each artefact with the JAX model on a synthetic scene; ``--bench N`` times it.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import itertools
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sfs_jax import files
from sfs_jax.classes import ClassTable

FORMATS = ("onnx", "stablehlo", "both")
SIDECAR_SUFFIX = ".json"
OUTPUTS = {"scores": "float32 [N, H, W, C], softmax over classes",
           "ids": "int32 [N, H, W], argmax of the logits"}


class ExportError(RuntimeError):
    """An artefact that cannot be written, read or converted; the message names the file."""


# ---------------------------------------------------------------------------------------------
# The exported function
# ---------------------------------------------------------------------------------------------


def inference_function(model: Any, variables: Any) -> Callable[[jax.Array], tuple[jax.Array, ...]]:
    """``images uint8 [N,H,W,3] RGB -> (softmax scores, int32 ids)`` with ``variables`` closed
    over as constants (so the artefact carries its weights) and BatchNorm in eval mode."""
    variables = jax.device_get(variables)

    def fn(images: jax.Array) -> tuple[jax.Array, jax.Array]:
        logits = model.apply(variables, images, train=False)
        return jax.nn.softmax(logits, axis=-1), jnp.argmax(logits, axis=-1).astype(jnp.int32)

    return fn


def sidecar(input_shape: Sequence[Any], class_table: ClassTable, *, fmt: str,
            info: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """What a deployment needs to know besides the artefact itself."""
    return {
        "format": fmt,
        "input_shape": [d if isinstance(d, int) else str(d) for d in input_shape],
        "input_dtype": "uint8",
        "color": "rgb",
        "layout": "NHWC",
        "outputs": OUTPUTS,
        "classes": class_table.to_dict(),
        "jax_version": jax.__version__,
        **dict(info or {}),
    }


def sidecar_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + SIDECAR_SUFFIX)


# ---------------------------------------------------------------------------------------------
# StableHLO (jax.export)
# ---------------------------------------------------------------------------------------------


def input_spec(height: int, width: int, batch: int | None = 1) -> jax.ShapeDtypeStruct:
    """uint8 ``[batch, height, width, 3]``; ``batch=None`` is a symbolic (any) batch size."""
    n: Any = jax.export.symbolic_shape("n")[0] if batch is None else int(batch)
    return jax.ShapeDtypeStruct((n, int(height), int(width), 3), jnp.uint8)


def export_stablehlo(fn: Callable, spec: jax.ShapeDtypeStruct, path: str | Path,
                     meta: Mapping[str, Any]) -> Path:
    """Serialise ``jax.export.export(jax.jit(fn))(spec)`` to ``path`` and its sidecar."""
    path = Path(path)
    try:
        exported = jax.export.export(jax.jit(fn))(spec)
        blob = exported.serialize()
    except Exception as e:
        raise ExportError(f"cannot export {path}: {type(e).__name__}: {e}") from e
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(bytes(blob))
    tmp.replace(path)
    files.write_json_atomic(sidecar_path(path), dict(meta))
    return path


def load_sidecar(path: str | Path) -> dict[str, Any]:
    side = sidecar_path(path)
    if not side.is_file():
        raise ExportError(f"sidecar {side} of {path} not found")
    try:
        meta = json.loads(side.read_text())
    except ValueError as e:
        raise ExportError(f"sidecar {side} is not valid JSON: {e}") from e
    for key in ("input_shape", "classes"):
        if key not in meta:
            raise ExportError(f"sidecar {side} lacks '{key}'")
    return meta


def load_stablehlo(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """``(jax.export.Exported, sidecar dict)``; call it as ``exported.call(images)``."""
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"exported module not found: {path}")
    meta = load_sidecar(path)
    try:
        exported = jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception as e:
        raise ExportError(f"cannot deserialize {path}: {type(e).__name__}: {e}") from e
    return exported, meta


# ---------------------------------------------------------------------------------------------
# ONNX (jax2onnx)
# ---------------------------------------------------------------------------------------------


def max_pool_by_slices(x: jax.Array, *, window_dimensions: Sequence[int],
                       window_strides: Sequence[int], padding: Sequence[tuple[int, int]],
                       base_dilation: Sequence[int] | None = None,
                       window_dilation: Sequence[int] | None = None) -> jax.Array:
    """``lax.reduce_window_max`` (any rank) as pad(-inf) + reshape/max or strided slices + max.

    Exact (max is order-independent); uses only Pad, Slice, Reshape, ReduceMax and Max.
    """
    if any(d != 1 for d in (base_dilation or ())) or any(d != 1 for d in (window_dilation or ())):
        raise ExportError("max pooling with dilation is not supported by the ONNX rewrite")
    neg = jnp.array(-jnp.inf if jnp.issubdtype(x.dtype, jnp.floating)
                    else jnp.iinfo(x.dtype).min, x.dtype)
    x = lax.pad(x, neg, [(int(lo), int(hi), 0) for lo, hi in padding])
    window, strides = tuple(map(int, window_dimensions)), tuple(map(int, window_strides))
    out = [(n - k) // s + 1 for n, k, s in zip(x.shape, window, strides, strict=True)]
    if window == strides:
        x = x[tuple(slice(0, o * k) for o, k in zip(out, window, strict=True))]
        split = [d for o, k in zip(out, window, strict=True) for d in (o, k)]
        return jnp.max(x.reshape(split), axis=tuple(range(1, 2 * x.ndim, 2)))
    result = None
    for offset in itertools.product(*(range(k) for k in window)):
        limit = [o + (n - 1) * s + 1 for o, n, s in zip(offset, out, strides, strict=True)]
        part = lax.slice(x, offset, limit, strides)
        result = part if result is None else jnp.maximum(result, part)
    return result


FOLD_MAX_GROWTH = 4096  # elements: a folded value may exceed its inputs by at most this


def _inline(jaxpr: Any, consts: Sequence[Any], *args: Any, rewrite_max_pool: bool) -> list[Any]:
    """Evaluate a jaxpr eqn by eqn, inlining sub-jaxprs (jit, custom_jvp/vjp) and, with
    ``rewrite_max_pool``, replacing ``reduce_window_max`` by :func:`max_pool_by_slices`."""
    from jax.extend.core import Literal

    env: dict[Any, Any] = {}

    def read(v: Any) -> Any:
        return v.val if isinstance(v, Literal) else env[v]

    env.update(zip(jaxpr.constvars, consts, strict=True))
    env.update(zip(jaxpr.invars, args, strict=True))
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        sub = None
        if name in ("jit", "pjit", "closed_call", "core_call"):
            sub = eqn.params.get("jaxpr") or eqn.params.get("call_jaxpr")
        elif name in ("custom_jvp_call", "custom_vjp_call", "custom_vjp_call_jaxpr"):
            sub = eqn.params.get("call_jaxpr") or eqn.params.get("fun_jaxpr")
        if sub is not None:
            outs = _inline(getattr(sub, "jaxpr", sub), getattr(sub, "consts", ()), *ins,
                           rewrite_max_pool=rewrite_max_pool)
        elif name == "reduce_window_max" and rewrite_max_pool:
            outs = [max_pool_by_slices(ins[0], **eqn.params)]
        else:
            outs = eqn.primitive.bind(*ins, **eqn.params)
            if not eqn.primitive.multiple_results:
                outs = [outs]
        env.update(zip(eqn.outvars, outs, strict=True))
    return [read(v) for v in jaxpr.outvars]


def _size(var: Any) -> int:
    return int(np.prod(getattr(var.aval, "shape", ()), dtype=np.int64))


def _fold_constants(closed: Any) -> tuple[list[Any], dict[Any, Any]]:
    """Split a flat jaxpr into the equations that depend on its inputs and the values of every
    constant sub-expression they read, computed in ONE jitted call (not op by op).

    Pure expansions (a broadcast of a BatchNorm vector to a whole feature map) stay in the graph
    so the artefact does not grow with the image size: an equation is folded only if its output
    is at most ``FOLD_MAX_GROWTH`` elements larger than its largest input.
    """
    from jax.extend.core import Literal

    jaxpr = closed.jaxpr
    known = set(jaxpr.constvars)
    folded_eqns, rest = [], []
    for eqn in jaxpr.eqns:
        ins = [v for v in eqn.invars if not isinstance(v, Literal)]
        biggest = max((_size(v) for v in ins), default=0)
        if (all(v in known for v in ins) and not eqn.effects
                and all(_size(o) <= biggest + FOLD_MAX_GROWTH for o in eqn.outvars)):
            folded_eqns.append(eqn)
            known.update(eqn.outvars)
        else:
            rest.append(eqn)
    computed = {o for e in folded_eqns for o in e.outvars}
    needed = list(dict.fromkeys(
        v for e in rest for v in e.invars if not isinstance(v, Literal) and v in computed))
    needed += [v for v in jaxpr.outvars
               if not isinstance(v, Literal) and v in computed and v not in needed]

    def constants(*consts: Any) -> list[Any]:
        env = dict(zip(jaxpr.constvars, consts, strict=True))
        for eqn in folded_eqns:
            ins = [v.val if isinstance(v, Literal) else env[v] for v in eqn.invars]
            outs = eqn.primitive.bind(*ins, **eqn.params)
            env.update(zip(eqn.outvars, outs if eqn.primitive.multiple_results else [outs],
                           strict=True))
        return [env[v] for v in needed]

    values = jax.device_get(jax.jit(constants)(*closed.consts)) if needed else []
    env = dict(zip(jaxpr.constvars, closed.consts, strict=True))
    env.update(zip(needed, (np.asarray(v) for v in values), strict=True))
    return rest, env


def simplified(fn: Callable, spec: jax.ShapeDtypeStruct, *, fold: bool = True,
               rewrite_max_pool: bool = True) -> Callable:
    """``fn`` traced once with plain JAX and flattened (sub-jaxprs inlined, max-pools rewritten),
    its constant sub-expressions folded; same outputs, a flat graph of primitives."""
    from jax.extend.core import Literal

    closed = jax.make_jaxpr(fn)(spec)
    tree = jax.tree_util.tree_structure(jax.eval_shape(fn, spec))
    flat = jax.make_jaxpr(lambda x: _inline(closed.jaxpr, closed.consts, x,
                                            rewrite_max_pool=rewrite_max_pool))(spec)
    if fold:
        eqns, consts = _fold_constants(flat)
    else:
        eqns, consts = flat.jaxpr.eqns, dict(zip(flat.jaxpr.constvars, flat.consts, strict=True))
    jaxpr = flat.jaxpr

    def run(images: jax.Array) -> Any:
        env = dict(consts)
        env[jaxpr.invars[0]] = images

        def read(v: Any) -> Any:
            return v.val if isinstance(v, Literal) else env[v]

        for eqn in eqns:
            outs = eqn.primitive.bind(*(read(v) for v in eqn.invars), **eqn.params)
            env.update(zip(eqn.outvars, outs if eqn.primitive.multiple_results else [outs],
                           strict=True))
        return jax.tree_util.tree_unflatten(tree, [read(v) for v in jaxpr.outvars])

    return run


def _jax2onnx() -> Any:
    """Import jax2onnx with only its ``jax.lax`` primitive plugins.

    Its default import of every plugin builds and compiles example Equinox/Flax models (about
    40 s on a 2-core CPU); the simplified graphs we convert hold lax primitives only. Checked
    against jax2onnx 0.12.5; falls back to the full import if its internals differ.
    """
    try:
        import jax2onnx
    except ImportError as e:
        raise ExportError("ONNX export needs jax2onnx, onnx and onnxruntime "
                          "(pip install 'sfs_jax[export]')") from e
    try:
        from jax2onnx.plugins import plugin_system as ps

        if not getattr(ps, "_already_imported_plugins", True):
            lax_dir = Path(ps.__file__).parent / "jax" / "lax"
            if lax_dir.is_dir():
                ps._import_tree(lax_dir, "jax2onnx.plugins.jax.lax")
                ps._already_imported_plugins = True
    except Exception:  # noqa: BLE001 - any drift in the private API: use the default import
        pass
    return jax2onnx


def export_onnx(fn: Callable, spec: jax.ShapeDtypeStruct, path: str | Path,
                meta: Mapping[str, Any], *, opset: int | None = None) -> Path:
    """Convert ``fn`` at the static ``spec`` to ONNX at ``path`` (+ sidecar)."""
    path = Path(path)
    if not all(isinstance(d, int) for d in spec.shape):
        raise ExportError(f"{path}: ONNX export needs a fixed batch size, got {spec.shape}")
    j2o = _jax2onnx()
    import logging

    level = logging.getLogger("jax2onnx").level
    logging.getLogger("jax2onnx").setLevel(logging.ERROR)
    try:
        kwargs = {"opset": opset} if opset else {}
        # jax2onnx 0.12 prints debug lines from its conv plugin; keep stdout for our report.
        with contextlib.redirect_stdout(io.StringIO()):
            proto = j2o.to_onnx(simplified(fn, spec), [spec], model_name=path.stem,
                                input_names=["images"], output_names=["scores", "ids"],
                                **kwargs)
    except Exception as e:
        raise ExportError(f"jax2onnx cannot convert the model for {path}: "
                          f"{type(e).__name__}: {e}") from e
    finally:
        logging.getLogger("jax2onnx").setLevel(level)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(proto.SerializeToString())
    tmp.replace(path)
    ops = sorted({node.op_type for node in proto.graph.node})
    files.write_json_atomic(sidecar_path(path), {**dict(meta), "onnx_operators": ops})
    return path


class OnnxRunner:
    """An exported ``.onnx`` in onnxruntime (CPU): ``runner(images) -> (scores, ids)``."""

    def __init__(self, path: str | Path, threads: int = 0) -> None:
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise ExportError("running ONNX models needs onnxruntime "
                              "(pip install 'sfs_jax[export]')") from e
        self.path = Path(path)
        if not self.path.is_file():
            raise ExportError(f"ONNX model not found: {self.path}")
        self.meta = load_sidecar(self.path)
        options = ort.SessionOptions()
        options.log_severity_level = 3  # shape-merge warnings of the converter are noise
        if threads:
            options.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(self.path), options,
                                                providers=["CPUExecutionProvider"])
        except Exception as e:
            raise ExportError(f"onnxruntime cannot load {self.path}: {e}") from e
        self.input_name = self.session.get_inputs()[0].name
        self.class_table = ClassTable.from_dict(self.meta["classes"], source=str(self.path))

    def __call__(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        scores, ids = self.session.run(None, {self.input_name: np.asarray(images, np.uint8)})
        return scores, ids.astype(np.int32)


# ---------------------------------------------------------------------------------------------
# Checks and timing
# ---------------------------------------------------------------------------------------------


def agreement(reference: tuple[Any, Any], other: tuple[Any, Any]) -> dict[str, float]:
    """Fraction of pixels with the same id, and the largest score difference."""
    ref_scores, ref_ids = (np.asarray(a) for a in reference)
    scores, ids = (np.asarray(a) for a in other)
    if ref_ids.shape != ids.shape or ref_scores.shape != scores.shape:
        raise ValueError(f"shapes differ: {ref_scores.shape}/{ref_ids.shape} vs "
                         f"{scores.shape}/{ids.shape}")
    return {"same_ids": float(np.mean(ref_ids == ids)),
            "max_score_diff": float(np.max(np.abs(ref_scores - scores)))}


def time_calls(fn: Callable[[], Any], runs: int, warmup: int = 2) -> dict[str, float]:
    """Median / min latency (ms) of ``fn()`` (which must return host data or block)."""
    for _ in range(warmup):
        fn()
    seconds = []
    for _ in range(max(1, runs)):
        t = time.perf_counter()
        fn()
        seconds.append(time.perf_counter() - t)
    med = float(np.median(seconds))
    return {"latency_ms": 1e3 * med, "min_ms": 1e3 * float(np.min(seconds)),
            "runs": len(seconds)}


def sample_images(height: int, width: int, batch: int = 1) -> np.ndarray:
    """A synthetic SFS scene at the export size (a realistic input for ``--check``)."""
    from sfs_jax.data.synthetic import SyntheticSource

    source = SyntheticSource(max(batch, 1), (height, width), seed=0, split="val")
    return np.stack([source[i]["image"] for i in range(max(batch, 1))])


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def export_workdir(workdir: str | Path, height: int, width: int, *, fmt: str = "both",
                   out: str | Path | None = None, checkpoint: str = "best", batch: int = 1,
                   check: bool = False, bench: int = 0) -> dict[str, Any]:
    """Export the model of a training workdir; returns paths (+ checks / timings)."""
    from sfs_jax.predictor import Predictor

    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got '{fmt}'")
    predictor = Predictor.from_workdir(workdir, checkpoint, resize_to=None)
    fn = inference_function(predictor.model, predictor.variables)
    out = Path(out) if out else Path(workdir) / "export"
    stem = f"model_{height}x{width}"
    report: dict[str, Any] = {"workdir": str(workdir), "height": height, "width": width,
                              "batch": batch or "any"}
    info = {"model": predictor.info.get("model"),
            "source": {k: predictor.info.get(k) for k in ("workdir", "checkpoint", "step")}}
    images = sample_images(height, width, batch or 1) if (check or bench) else None
    reference = jax.device_get(jax.jit(fn)(images)) if images is not None else None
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
    p.add_argument("--check", action="store_true",
                   help="compare each artefact with the JAX model on a synthetic scene")
    p.add_argument("--bench", type=int, default=0, metavar="N",
                   help="time N calls of the JAX model and of each artefact")
    return p.parse_args(list(argv))


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.height < 1 or args.width < 1 or args.batch < 0:
        print("error: --height/--width must be positive and --batch >= 0", file=sys.stderr)
        return 2
    try:
        report = export_workdir(args.workdir, args.height, args.width, fmt=args.format,
                                out=args.out, checkpoint=args.checkpoint, batch=args.batch,
                                check=args.check, bench=args.bench)
    except (ExportError, FileNotFoundError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # checkpoint errors and the like: one line, not a traceback
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
