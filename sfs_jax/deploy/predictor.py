"""Segment frames with a trained model: ``Predictor.from_workdir(DIR).predict(frame)``.

One object that a robot's perception loop (or a notebook) holds on to::

    predictor = Predictor.from_workdir("workdirs/default")            # best checkpoint
    ids = predictor.predict(frame_bgr, color="bgr")                  # H×W uint8 class ids
    ids, scores = predictor.predict(batch_rgb, return_scores=True)   # N×H×W, N×H×W×C
    tmap = predictor.traversability(ids)                             # 0 / 1 / 2 / 255

Why it is built this way:

* **Colour order is explicit.** OpenCV decodes BGR; the models were trained on RGB. ``predict``
  takes ``color='rgb'|'bgr'`` and flips inside the compiled function (no host copy).
* **One compile per input signature, cached in plain sight.** The whole pipeline (channel flip,
  optional resize, the network, argmax, resizing back) is compiled ahead of time per
  ``(shape, dtype, color, resize_to, return_scores)`` and kept in a dict, ``cache_keys`` lists
  them; a video stream of fixed size compiles once.
* **Optional resizing to the training resolution.** ``resize_to=(h, w)`` runs the network at
  ``h × w`` (bilinear, rounded back to uint8 like a camera frame) and resizes the answer to the
  input size: class ids with nearest-neighbour (half-pixel centres), scores bilinearly.
* **The same API over an exported artefact.** ``Predictor.from_export(path)`` runs a serialised
  ``jax.export`` module (:mod:`sfs_jax.deploy.export`) without the model code; inputs of any size
  are resized to the size it was exported at.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sfs_jax.classes import ClassTable
from sfs_jax.deploy import traversability as trav
from sfs_jax.models import fold

COLORS = ("rgb", "bgr")
Size = tuple[int, int]
# forward(params, images uint8 [B, h, w, 3] RGB, need_scores) -> (probabilities | None, ids)
Forward = Callable[[Any, jax.Array, bool], tuple[jax.Array | None, jax.Array]]


def _size(value: Any, what: str = "resize_to") -> Size | None:
    if value is None or (isinstance(value, (tuple, list)) and len(value) == 0):
        return None
    try:
        h, w = (int(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be (height, width), got {value!r}") from None
    if h < 1 or w < 1:
        raise ValueError(f"{what} must be positive, got {value!r}")
    return h, w


def resize_nearest(ids: jax.Array, size: Size) -> jax.Array:
    """Nearest-neighbour resize of ``[B, H, W]`` integer maps with half-pixel centres (exact: a
    gather, no arithmetic on the labels)."""
    h, w = ids.shape[1], ids.shape[2]
    rows = jnp.clip(((jnp.arange(size[0]) + 0.5) * (h / size[0])).astype(jnp.int32), 0, h - 1)
    cols = jnp.clip(((jnp.arange(size[1]) + 0.5) * (w / size[1])).astype(jnp.int32), 0, w - 1)
    return ids[:, rows][:, :, cols]


def _to_uint8(x: jax.Array) -> jax.Array:
    return jnp.clip(jnp.round(x), 0, 255).astype(jnp.uint8)


def model_forward(model: Any, fold_batch_norm: bool = False,
                  pairs: tuple[fold.FoldPair, ...] | None = None) -> Forward:
    """A Flax :class:`~sfs_jax.models.SegmentationModel` in eval mode as a :data:`Forward`:
    ids are the argmax of the logits (not of rounded probabilities). ``fold_batch_norm`` folds
    BatchNorms into their convolutions (:mod:`sfs_jax.models.fold`) inside the call; with
    ``pairs`` the variables passed in are already folded (:func:`fold.fold_variables`)."""
    if pairs is not None:
        def apply(variables: Any, images: jax.Array) -> jax.Array:
            return fold.apply_folded(model, variables, pairs, images, train=False)
    else:
        apply = fold.eval_apply(model, fold_batch_norm)

    def forward(variables: Any, images: jax.Array, need_scores: bool):
        logits = apply(variables, images)
        ids = jnp.argmax(logits, axis=-1)
        return (jax.nn.softmax(logits, axis=-1) if need_scores else None), ids

    return forward


class Predictor:
    """Class ids (and optionally softmax scores) for one frame or a batch; see the module doc.

    ``Predictor(model, variables, class_table)`` wraps a Flax model and its
    ``{'params', 'batch_stats'}``; ``resize_to`` is the default network resolution (``None``:
    run at the input's own size); ``policy`` the traversability policy (see
    :mod:`sfs_jax.deploy.traversability`; ``None``: the default policy for this class table);
    ``fold_batch_norm`` folds BatchNorms into their convolutions (predictions and exports),
    once per compiled input signature: the compiled pipeline takes the folded weights, so no
    call pays for the folding (``python -m sfs_jax.benchmarks.fold_bn``, "folded once").
    """

    def __init__(self, model: Any, variables: Any, class_table: ClassTable, *,
                 resize_to: Size | None = None, policy: Any = None,
                 info: Mapping[str, Any] | None = None, fold_batch_norm: bool = False) -> None:
        self._setup(model_forward(model), jax.device_put(variables), class_table,
                    resize_to=resize_to, policy=policy, info=info,
                    fold_batch_norm=fold_batch_norm)
        self.model = model

    def _setup(self, forward: Forward, params: Any, class_table: ClassTable, *,
               resize_to: Size | None, policy: Any, info: Mapping[str, Any] | None,
               fixed_size: Size | None = None, fold_batch_norm: bool = False) -> None:
        self._forward = forward
        self._params = params
        self.class_table = class_table
        self.resize_to = _size(resize_to)
        self.fixed_size = fixed_size  # an exported module only accepts this H×W
        self.policy = trav.resolve_policy(policy, class_table)
        self._lut = self.policy.lut(class_table)
        self.info = dict(info or {})
        self.fold_batch_norm = bool(fold_batch_norm)
        # key -> (compiled pipeline, the variables it takes: folded ones where folding is on)
        self._compiled: dict[tuple, tuple[Any, Any]] = {}

    # -- constructors ----------------------------------------------------------------------------
    @classmethod
    def from_workdir(cls, workdir: str | Path, checkpoint: str | int = "best", *,
                     resize_to: Size | str | None = "config", policy: Any = None) -> Predictor:
        """The model of a training workdir (``config.json`` + ``checkpoints/``).

        ``checkpoint``: ``'best'`` (by validation mIoU), ``'last'`` or a step. ``resize_to``:
        ``'config'`` uses the resolution the run evaluated at (``data.eval_size``, else
        ``data.train_resize``, else none), or give ``(h, w)`` / ``None``.
        """
        from sfs_jax import run as run_lib  # building a run is only needed here

        run = run_lib.load_run(workdir, checkpoint=str(checkpoint))
        state = run.engine.get_state(run.state)
        variables = {"params": state.params, "batch_stats": state.batch_stats}
        if resize_to == "config":
            data = run.config.data
            resize_to = _size(data.eval_size) or _size(data.train_resize)
        info = {"workdir": str(workdir), "checkpoint": str(checkpoint),
                "step": int(jax.device_get(state.step)), "model": run.config.model.to_dict()}
        return cls(run.model, variables, run.class_table, resize_to=resize_to, policy=policy,
                   info=info, fold_batch_norm=run_lib.fold_batch_norm(run.config))

    @classmethod
    def from_export(cls, path: str | Path, *, policy: Any = None) -> Predictor:
        """A serialised ``jax.export`` artefact and its JSON sidecar (``<path>.json``), as
        written by :func:`sfs_jax.deploy.artifact.export_stablehlo`; needs no model code."""
        from sfs_jax.deploy import artifact

        exported, meta = artifact.load_stablehlo(path)
        table = ClassTable.from_dict(meta["classes"], source=f"{path}.json")
        size = (int(meta["input_shape"][1]), int(meta["input_shape"][2]))

        def forward(_params: Any, images: jax.Array, need_scores: bool):
            scores, ids = exported.call(images)
            return (scores if need_scores else None), ids

        self = cls.__new__(cls)
        self._setup(forward, (), table, resize_to=size, policy=policy,
                    info={"export": str(path),
                          **{k: meta[k] for k in ("model", "source", "preprocessing")
                             if k in meta}},
                    fixed_size=size)
        self.model = None
        self._export_batch = meta["input_shape"][0]
        return self

    # -- the pipeline ----------------------------------------------------------------------------
    @property
    def variables(self) -> Any:
        """The model's ``{'params', 'batch_stats'}`` on device (``()`` for an export)."""
        return self._params

    @property
    def num_classes(self) -> int:
        return len(self.class_table)

    @property
    def cache_keys(self) -> tuple[tuple, ...]:
        """``(shape, dtype, color, resize_to, return_scores)`` of every compiled pipeline."""
        return tuple(self._compiled)

    def _pipeline(self, forward: Forward, params: Any, images: jax.Array, *, color: str,
                  size: Size | None, scores: bool) -> tuple[jax.Array, jax.Array | None]:
        in_size = (images.shape[1], images.shape[2])
        x = self._network_input(images, color, size)
        probs, ids = forward(params, x, scores)
        if size is not None and size != in_size:
            ids = resize_nearest(ids, in_size)
            if probs is not None:
                probs = jax.image.resize(probs, (probs.shape[0], *in_size, probs.shape[-1]),
                                         "bilinear")
        return ids.astype(jnp.uint8), probs

    def _network_input(self, images: jax.Array, color: str, size: Size | None) -> jax.Array:
        """The frames as the network sees them: RGB, resized to ``size`` and rounded to uint8."""
        in_size = (images.shape[1], images.shape[2])
        x = images[..., ::-1] if color == "bgr" else images
        if size is not None and size != in_size:
            x = jax.image.resize(x.astype(jnp.float32), (x.shape[0], *size, 3), "bilinear")
            x = _to_uint8(x)
        elif x.dtype != jnp.uint8 and self.fixed_size is not None:
            x = _to_uint8(x)  # exported modules take uint8
        return x

    def _forward_for(self, spec: jax.ShapeDtypeStruct, color: str, size: Size | None
                     ) -> tuple[Forward, Any]:
        """The network call for inputs like ``spec`` and the variables it takes: with
        ``fold_batch_norm`` the pairs are found at the network's input shape and the weights
        folded here, once, instead of inside every call."""
        if not self.fold_batch_norm:
            return self._forward, self._params
        x = jax.eval_shape(lambda images: self._network_input(images, color, size), spec)
        pairs = fold.find_pairs(self.model, self._params, x, train=False)
        folded = jax.jit(fold.fold_variables, static_argnums=1)(self._params, pairs)
        return model_forward(self.model, pairs=pairs), folded

    def compile(self, shape: tuple[int, ...], dtype: Any = np.uint8, *, color: str = "rgb",
                resize_to: Size | None = None, return_scores: bool = False) -> Any:
        """The compiled pipeline for ``[N, H, W, 3]`` inputs (compiling it once if needed),
        called as ``fn(weights, images)`` with the weights :meth:`compile_with_weights` gives."""
        return self.compile_with_weights(shape, dtype, color=color, resize_to=resize_to,
                                         return_scores=return_scores)[0]

    def compile_with_weights(self, shape: tuple[int, ...], dtype: Any = np.uint8, *,
                             color: str = "rgb", resize_to: Size | None = None,
                             return_scores: bool = False) -> tuple[Any, Any]:
        """``(compiled pipeline, the weights it takes)`` for ``[N, H, W, 3]`` inputs: the
        model's variables, or their folded form with ``fold_batch_norm``."""
        size = _size(resize_to) or self.resize_to
        if self.fixed_size is not None:
            size = self.fixed_size  # an exported module runs at its own size only
        key = (tuple(int(s) for s in shape), np.dtype(dtype).name, color, size,
               bool(return_scores))
        entry = self._compiled.get(key)
        if entry is None:
            if self.fixed_size is not None and isinstance(self._export_batch, int) \
                    and self._export_batch != shape[0]:
                raise ValueError(f"{self.info.get('export')} was exported for batch "
                                 f"{self._export_batch}, got {shape[0]} images")
            spec = jax.ShapeDtypeStruct(key[0], np.dtype(dtype))
            forward, weights = self._forward_for(spec, color, size)

            def pipeline(params, images):
                return self._pipeline(forward, params, images, color=color, size=size,
                                      scores=return_scores)

            entry = (jax.jit(pipeline).lower(weights, spec).compile(), weights)
            self._compiled[key] = entry
        return entry

    def predict(self, images: Any, *, color: str = "rgb", return_scores: bool = False,
                resize_to: Size | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Class ids for one ``H×W×3`` frame (→ ``H×W``) or an ``N×H×W×3`` batch (→ ``N×H×W``).

        ``images``: uint8 (or float on the 0..255 scale) in ``color`` channel order. Returns
        uint8 ids at the input's size, and with ``return_scores`` also float32 softmax scores
        (``…×C``). ``resize_to=(h, w)`` overrides the predictor's network resolution.
        """
        if color not in COLORS:
            raise ValueError(f"color must be one of {COLORS}, got '{color}'")
        x = images if isinstance(images, jax.Array) else np.asarray(images)
        single = x.ndim == 3
        if single:
            x = x[None]
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"expected an H×W×3 frame or an N×H×W×3 batch, got shape "
                             f"{tuple(np.shape(images))}")
        if not (x.dtype == np.uint8 or np.issubdtype(x.dtype, np.floating)):
            raise ValueError(f"images must be uint8 (or float on the 0..255 scale), got {x.dtype}")
        fn, weights = self.compile_with_weights(x.shape, x.dtype, color=color,
                                                resize_to=resize_to, return_scores=return_scores)
        ids, probs = jax.device_get(fn(weights, x))
        if single:
            ids = ids[0]
            probs = None if probs is None else probs[0]
        return (ids, probs) if return_scores else ids

    def __call__(self, images: Any, **kwargs: Any) -> Any:
        return self.predict(images, **kwargs)

    # -- export ----------------------------------------------------------------------------------
    def export_function(self, resize_to: Size | None | str = "default") -> Callable:
        """``images uint8 [N, H, W, 3] RGB -> (softmax scores [N, H, W, C], int32 ids [N, H, W])``
        at the input's size through this predictor's own pipeline (resize to ``resize_to``,
        default :attr:`resize_to`; the network, which normalises; ids and scores resized back)
        with the variables closed over as constants: the function an export writes, so the
        artefact answers what :meth:`predict` answers."""
        if self.model is None:
            raise ValueError(f"{self.info.get('export')} is already an export")
        variables = jax.device_get(self._params)
        size = self.resize_to if resize_to == "default" else _size(resize_to)
        # closed-over constants: with folding on, folded at trace time (fold.apply)
        forward = model_forward(self.model, self.fold_batch_norm)

        def fn(images: jax.Array) -> tuple[jax.Array, jax.Array]:
            ids, probs = self._pipeline(forward, variables, images, color="rgb", size=size,
                                        scores=True)
            return probs, ids.astype(jnp.int32)

        return fn

    # -- traversability --------------------------------------------------------------------------
    def traversability(self, ids: Any) -> np.ndarray:
        """Class ids → uint8 traversability map under this predictor's policy."""
        ids = np.asarray(ids)
        inside = (ids >= 0) & (ids < self.num_classes)
        return self._lut[np.where(inside, ids, 255).astype(np.intp)]

    def summarize(self, ids: Any, bands: int = 8, lower_fraction: float = 0.5) -> dict[str, Any]:
        """:func:`sfs_jax.deploy.traversability.summarize` of one frame's class ids."""
        return trav.summarize(self.traversability(ids), bands=bands,
                              lower_fraction=lower_fraction)

    def describe(self) -> str:
        return json.dumps({"classes": self.class_table.names, "resize_to": self.resize_to,
                           **self.info}, default=str)
