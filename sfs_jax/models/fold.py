"""BatchNorm folded into the convolution before it, for inference (eval mode only).

In eval mode a BatchNorm is an affine map per channel, ``y = (x - mean)·a + beta`` with
``a = scale / sqrt(var + eps)``; after a convolution it folds into that convolution's kernel and
bias (``W·a``, ``(b - mean)·a + beta``), which removes one full pass over the feature map per
pair. Nothing in the model code or its parameter trees changes: the pairs are found by tracing
the model's eval apply, and the folded apply swaps values in through
``flax.linen.intercept_methods``.

The rule for a pair (:func:`find_pairs`): a ``nn.BatchNorm`` call in eval mode
(``use_running_average=True``, channels on the last axis, no mask) whose input **is** the output
of a :class:`~sfs_jax.models.layers.Conv` call (the same traced value), where that output has no
other consumer (checked on the traced program: the value is used exactly once, by that
BatchNorm), and where each module of the pair is called once per apply (a shared module is left
alone). Anything else, e.g. a conv output that is also added to a skip, concatenated before the
BatchNorm (ERFNet's downsampler), or returned, stays as it is. The check is exact, not a guess
from the code, so a network that reuses a raw conv output is computed correctly, just not folded
there. Every BatchNorm keeps its own epsilon (Inception's 1e-3) and output dtype.

Use :func:`apply` inside a traced function (it finds the pairs at the call's shapes, folds and
applies); where the variables are fixed (a predictor, an export), fold them once with
:func:`find_pairs` + :func:`fold_variables` and call :func:`apply_folded`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

from sfs_jax.models.layers import Conv

__all__ = ["FOLDED", "FoldPair", "apply", "apply_folded", "eval_apply", "find_pairs",
           "fold_variables"]

#: The variable collection holding a folded conv's bias when the conv has none of its own.
FOLDED = "folded"
_TAG = 0x5F0D0000  # marker tags in the discovery trace: conv k → _TAG + 2k, its BN → + 1

Path = tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class FoldPair:
    """A convolution and the eval-mode BatchNorm folded into it (module paths from the root)."""

    conv: Path
    bn: Path
    epsilon: float
    conv_bias: bool
    use_scale: bool = True
    use_bias: bool = True


def _abstract(tree: Any) -> Any:
    return jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)),
                                  tree)


def _is_call(context: Any) -> bool:
    return context.method_name == "__call__"


def _eval_bn(module: nn.BatchNorm, args: tuple, kwargs: Mapping[str, Any]) -> bool:
    """A BatchNorm call that normalises with its running statistics over the last axis."""
    if kwargs.get("mask") is not None or len(args) != 1:
        return False
    running = nn.merge_param("use_running_average", module.use_running_average,
                             kwargs.get("use_running_average"))
    axis = module.axis if isinstance(module.axis, int) else tuple(module.axis)
    return bool(running) and axis in (-1, jnp.ndim(args[0]) - 1)


def _subjaxprs(params: Mapping[str, Any]) -> Iterator[Any]:
    for value in params.values():
        for v in value if isinstance(value, (tuple, list)) else (value,):
            if isinstance(v, jcore.ClosedJaxpr):
                yield v.jaxpr
            elif isinstance(v, jcore.Jaxpr):
                yield v


def _single_use_marks(jaxpr: Any, found: dict[int, bool]) -> None:
    """For each conv marker (tag ``_TAG + 2k``) in ``jaxpr`` or its sub-programs: whether its
    value is used exactly once, by the marker of its own BatchNorm (``_TAG + 2k + 1``)."""
    uses: dict[Any, list[Any]] = {}
    marks: dict[int, Any] = {}
    for eqn in jaxpr.eqns:
        for v in eqn.invars:
            if isinstance(v, jcore.Var):
                uses.setdefault(v, []).append(eqn)
        if eqn.primitive.name == "optimization_barrier" and len(eqn.invars) == 2:
            tag = eqn.invars[1]
            if isinstance(tag, jcore.Literal) and np.ndim(tag.val) == 0 \
                    and np.asarray(tag.val).dtype == np.uint32:
                marks[int(tag.val)] = eqn
        for sub in _subjaxprs(eqn.params):
            _single_use_marks(sub, found)
    for v in jaxpr.outvars:
        if isinstance(v, jcore.Var):
            uses.setdefault(v, []).append(None)
    for tag, eqn in marks.items():
        if (tag - _TAG) % 2:
            continue
        consumers = uses.get(eqn.outvars[0], [])
        found[tag] = len(consumers) == 1 and consumers[0] is marks.get(tag + 1)


def find_pairs(model: nn.Module, variables: Any, *args: Any, **kwargs: Any
               ) -> tuple[FoldPair, ...]:
    """The (conv, BatchNorm) pairs of ``model.apply(variables, *args, **kwargs)`` that fold
    exactly (the rule in the module doc). Traces once at the arguments' shapes; any leaf of
    ``variables`` or ``args`` may be an array, a tracer or a ``ShapeDtypeStruct``."""
    convs: list[tuple[Path, Any, Conv]] = []
    bns: list[tuple[int, Path, nn.BatchNorm]] = []
    calls: dict[Path, int] = {}

    def discover(next_fun: Callable, a: tuple, kw: dict, context: Any) -> Any:
        module = context.module
        if not _is_call(context) or not isinstance(module, (Conv, nn.BatchNorm)):
            return next_fun(*a, **kw)
        path = tuple(module.path)
        calls[path] = calls.get(path, 0) + 1
        if isinstance(module, Conv):
            y = next_fun(*a, **kw)
            y, _ = lax.optimization_barrier((y, np.uint32(_TAG + 2 * len(convs))))
            convs.append((path, y, module))
            return y
        source = next((k for k, (_, y, _) in enumerate(convs) if y is a[0]), None) \
            if a else None
        if source is None or not _eval_bn(module, a, kw):
            return next_fun(*a, **kw)
        x, _ = lax.optimization_barrier((a[0], np.uint32(_TAG + 2 * source + 1)))
        bns.append((source, path, module))
        return next_fun(x, *a[1:], **kw)

    def run(v: Any, a: tuple) -> Any:
        with nn.intercept_methods(discover):
            return model.apply(v, *a, **kwargs)

    closed = jax.make_jaxpr(run)(_abstract(variables), _abstract(args))
    single: dict[int, bool] = {}
    _single_use_marks(closed.jaxpr, single)
    pairs = []
    for source, bn_path, bn in bns:
        conv_path, _, conv = convs[source]
        if not single.get(_TAG + 2 * source) or calls[conv_path] != 1 or calls[bn_path] != 1:
            continue
        pairs.append(FoldPair(conv_path, bn_path, float(bn.epsilon), bool(conv.use_bias),
                              bool(bn.use_scale), bool(bn.use_bias)))
    return tuple(pairs)


def _get(tree: Mapping[str, Any], path: Path) -> Any:
    for key in path:
        tree = tree[key]
    return tree


def _without(tree: Any, path: Path) -> Any:
    """``tree`` (nested dicts) without the entry at ``path``, and without parents left empty."""
    if not path or not isinstance(tree, Mapping) or path[0] not in tree:
        return tree
    out = dict(tree)
    if len(path) == 1:
        del out[path[0]]
    else:
        child = _without(out[path[0]], path[1:])
        if child:
            out[path[0]] = child
        else:
            del out[path[0]]
    return out


def _with(tree: Mapping[str, Any], path: Path, leaf: Any) -> dict[str, Any]:
    out = dict(tree)
    if len(path) == 1:
        out[path[0]] = leaf
    else:
        out[path[0]] = _with(out.get(path[0], {}), path[1:], leaf)
    return out


def fold_variables(variables: Mapping[str, Any], pairs: Sequence[FoldPair]) -> dict[str, Any]:
    """``variables`` with each pair's BatchNorm folded into its conv: the kernel scaled per
    output channel, the shift in the conv's ``bias`` (or, for a conv without one, in the
    :data:`FOLDED` collection), the BatchNorm's own variables removed. Folded in float32
    (the parameters' dtype); works on arrays and inside traced functions."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in variables.items()}
    for p in pairs:
        bn_params = _get(variables.get("params", {}), p.bn) if (p.use_scale or p.use_bias) \
            else {}
        stats = _get(variables["batch_stats"], p.bn)
        conv = _get(variables["params"], p.conv)
        kernel = conv["kernel"]
        dtype = jnp.promote_types(kernel.dtype, jnp.float32)
        a = lax.rsqrt(stats["var"].astype(dtype) + p.epsilon)
        if p.use_scale:
            a = a * bn_params["scale"].astype(dtype)
        shift = -stats["mean"].astype(dtype) * a
        if p.use_bias:
            shift = shift + bn_params["bias"].astype(dtype)
        new_conv = dict(conv, kernel=(kernel.astype(dtype) * a).astype(kernel.dtype))
        if p.conv_bias:
            new_conv["bias"] = (conv["bias"].astype(dtype) * a + shift).astype(conv["bias"].dtype)
        else:
            out[FOLDED] = _with(out.get(FOLDED, {}), p.conv, {"bias": shift})
        out["params"] = _with(out["params"], p.conv, new_conv)
        out["params"] = _without(out["params"], p.bn)
        out["batch_stats"] = _without(out["batch_stats"], p.bn)
    return out


def _bn_dtype(module: nn.BatchNorm, x: Any) -> Any:
    """The dtype ``nn.BatchNorm`` returns for input ``x``."""
    if module.dtype is not None:
        return module.dtype
    return jnp.result_type(x, module.param_dtype)


def apply_folded(model: nn.Module, folded: Mapping[str, Any], pairs: Sequence[FoldPair],
                 *args: Any, **kwargs: Any) -> Any:
    """``model.apply`` with :func:`fold_variables`'s output: each folded conv adds its folded
    bias, each folded BatchNorm passes its input on (in its own output dtype)."""
    convs = {p.conv: p for p in pairs}
    bns = {p.bn for p in pairs}
    extra = folded.get(FOLDED, {})

    def swap(next_fun: Callable, a: tuple, kw: dict, context: Any) -> Any:
        module = context.module
        if not _is_call(context):
            return next_fun(*a, **kw)
        if isinstance(module, nn.BatchNorm) and tuple(module.path) in bns:
            return jnp.asarray(a[0]).astype(_bn_dtype(module, a[0]))
        if isinstance(module, Conv) and tuple(module.path) in convs:
            y = next_fun(*a, **kw)
            if not convs[tuple(module.path)].conv_bias:
                y = y + _get(extra, tuple(module.path))["bias"].astype(y.dtype)
            return y
        return next_fun(*a, **kw)

    variables = {k: v for k, v in folded.items() if k != FOLDED}
    with nn.intercept_methods(swap):
        return model.apply(variables, *args, **kwargs)


def apply(model: nn.Module, variables: Mapping[str, Any], *args: Any, **kwargs: Any) -> Any:
    """``model.apply(variables, *args, **kwargs)`` in eval mode with every foldable BatchNorm
    folded into its conv (pairs found at these shapes). Variables passed in as traced arguments
    are folded inside the traced program (once per call); concrete ones, closed over as an
    export's constants, are folded at trace time, so the program holds the folded weights."""
    pairs = find_pairs(model, variables, *args, **kwargs)
    leaves = jax.tree_util.tree_leaves(variables)
    if not any(isinstance(v, jax.core.Tracer) for v in leaves):
        # closed-over weights (an export): folded now, not in the traced program
        with jax.ensure_compile_time_eval():
            folded = fold_variables(variables, pairs)
    else:
        folded = fold_variables(variables, pairs)
    return apply_folded(model, folded, pairs, *args, **kwargs)


def eval_apply(model: nn.Module, fold: bool = True) -> Callable[[Any, jax.Array], jax.Array]:
    """``(variables, images) -> logits`` of ``model`` in eval mode (``train=False``), with the
    BatchNorms folded when ``fold`` (``eval.fold_batch_norm``)."""
    if not fold:
        return lambda variables, images: model.apply(variables, images, train=False)
    return lambda variables, images: apply(model, variables, images, train=False)
