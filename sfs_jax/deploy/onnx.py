"""ONNX export via jax2onnx and its onnxruntime runner.

Two rewrites make the traced graph exportable, both exact: the jaxpr is flattened with its
constant sub-expressions folded (BatchNorm's ``scale·rsqrt(var+eps)``; see :func:`simplified`),
and max-pooling (``reduce_window_max``) is re-expressed as pad + strided slices + maximum (or a
reshape + max when window = stride, as in DCRM), because jax2onnx 0.12 lowers it to a MaxPool
that onnxruntime rejects ("Unsupported pooling size"), and its patched ``flax.linen.max_pool``
drops explicit padding.
"""

from __future__ import annotations

import contextlib
import io
import itertools
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sfs_jax import files
from sfs_jax.classes import ClassTable
from sfs_jax.deploy.artifact import ExportError, load_sidecar, sidecar_path
from sfs_jax.models import dcrm_tiled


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
        with contextlib.redirect_stdout(io.StringIO()), dcrm_tiled.untiled():
            model = j2o.to_onnx(simplified(fn, spec), [spec], model_name=path.stem,
                                input_names=["images"], output_names=["scores", "ids"],
                                return_mode="ir", **kwargs)
        proto = _to_proto(model)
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


# ONNX operators whose output is boolean whatever their inputs are.
_BOOLEAN_OPS = frozenset({"Equal", "Greater", "GreaterOrEqual", "Less", "LessOrEqual", "Not",
                          "And", "Or", "Xor", "IsNaN", "IsInf"})


def _to_proto(model: Any) -> Any:
    """The jax2onnx IR model as a ``ModelProto``, with the element type of boolean values set.

    jax2onnx 0.12's ``lax.ne`` lowering (``Not(Equal(a, b))``, used by ``jax.image.resize``'s
    weight normalisation, once per bilinear resize axis) gives the inner ``Equal`` output a shape
    but no type; onnx_ir then drops that value's optional shape annotation and logs "The value
    type for shape [1,640] is not known" per value. The graph itself was complete; typing the
    value as BOOL (what ``Equal`` returns) makes the annotation serialise and the warning go.
    """
    import onnx_ir as ir

    for node in ir.traversal.RecursiveGraphIterator(model.graph):
        if node.op_type in _BOOLEAN_OPS and node.domain in ("", "ai.onnx"):
            for value in node.outputs:
                if value.type is None:
                    value.type = ir.TensorType(ir.DataType.BOOL)
    return ir.to_proto(model)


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
