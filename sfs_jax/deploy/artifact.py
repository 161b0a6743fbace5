"""The deployed function and its StableHLO artefact: ``jax.export`` serialisation, the JSON
sidecar every artefact carries, and a realistic sample input (see :mod:`sfs_jax.deploy.export`)."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sfs_jax import files
from sfs_jax.classes import ClassTable
from sfs_jax.models import fold

SIDECAR_SUFFIX = ".json"
OUTPUTS = {"scores": "float32 [N, H, W, C], softmax over classes",
           "ids": "int32 [N, H, W], argmax of the logits"}


class ExportError(RuntimeError):
    """An artefact that cannot be written, read or converted; the message names the file."""


def inference_function(model: Any, variables: Any, fold_batch_norm: bool = False
                       ) -> Callable[[jax.Array], tuple[jax.Array, ...]]:
    """``images uint8 [N,H,W,3] RGB -> (softmax scores, int32 ids)`` with ``variables`` closed
    over as constants (so the artefact carries its weights) and BatchNorm in eval mode, folded
    into the convolutions (at trace time, so the artefact holds folded weights) when
    ``fold_batch_norm``."""
    variables = jax.device_get(variables)
    apply = fold.eval_apply(model, fold_batch_norm)

    def fn(images: jax.Array) -> tuple[jax.Array, jax.Array]:
        logits = apply(variables, images)
        return jax.nn.softmax(logits, axis=-1), jnp.argmax(logits, axis=-1).astype(jnp.int32)

    return fn


def preprocessing(frame_size: Sequence[int], network_size: Sequence[int] | None
                  ) -> dict[str, Any]:
    """What the artefact does to a frame before and after the network, for its sidecar: the
    same steps as ``Predictor.predict`` of the run (see :meth:`Predictor.export_function`)."""
    from sfs_jax.models.layers import IMAGENET_MEAN, IMAGENET_STD

    frame = [int(v) for v in frame_size]
    network = frame if network_size is None else [int(v) for v in network_size]
    resized = network != frame
    return {
        "input_size": frame,
        "network_size": network,
        "resize": ("bilinear (antialiased when shrinking), rounded to uint8" if resized
                   else "none"),
        "normalisation": {"mean": [round(v, 4) for v in IMAGENET_MEAN],
                          "std": [round(v, 4) for v in IMAGENET_STD],
                          "scale": "uint8 0..255 RGB, (x - mean) / std inside the artefact"},
        "outputs": ("at the input size: ids by nearest neighbour (half-pixel centres), scores "
                    "bilinear" if resized else "at the input size"),
    }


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


def sample_images(height: int, width: int, batch: int = 1) -> np.ndarray:
    """A synthetic SFS scene at the export size (a realistic input for ``--check``)."""
    from sfs_jax.data.synthetic import SyntheticSource

    source = SyntheticSource(max(batch, 1), (height, width), seed=0, split="val")
    return np.stack([source[i]["image"] for i in range(max(batch, 1))])
