"""Load torchvision ResNet-18/34 checkpoints into :class:`~sfs_jax.models.resnet.ResNet` variables.

torchvision key                         → Flax variable (collection / path)
``conv1.weight`` (OIHW)                 → ``params/conv1/kernel`` (HWIO)
``bn1.{weight,bias}``                   → ``params/bn1/{scale,bias}``
``bn1.{running_mean,running_var}``      → ``batch_stats/bn1/{mean,var}``
``layer2.0.conv1.weight``               → ``params/layer2_0/conv1/kernel``
``layer2.0.downsample.{0,1}.*``         → ``…/layer2_0/downsample_{conv,bn}/…``

``fc.*`` (the ImageNet classifier) is dropped and ``*.num_batches_tracked`` ignored; every other
difference (a missing, unexpected or wrong-shape key) ends in one ``ValueError`` that lists them all
and names the file. Files: ``.pth``/``.pt`` (needs torch; read with ``weights_only=True``), ``.npz``
and ``.safetensors`` (no torch needed), each holding the torch key names.

Three levels of use:

* :func:`load_torchvision_resnet` — a backbone's own variables ``{'params', 'batch_stats'}``;
* :func:`load_backbone_weights` — a whole model's variables, the ResNet at ``backbone_path``
  (found automatically when ``None``: the unique sub-tree that looks like a ResNet);
* :func:`apply_pretrained` — what the trainer calls after ``init``: reads ``model.pretrained``
  (empty = nothing to do) and ``model.backbone``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from sfs_jax.models.resnet import STAGES, resnet_depth

StateDict = Mapping[str, Any]
# (collection, path inside the backbone, transpose OIHW → HWIO?)
Target = tuple[str, tuple[str, ...], bool]

_IGNORED_SUFFIXES = ("num_batches_tracked",)
_DROPPED_PREFIXES = ("fc.",)


def torchvision_key_map(depth: int = 18) -> dict[str, Target]:
    """Every torchvision ``resnet{depth}`` key we load, with where it goes in our backbone."""
    out: dict[str, Target] = {}

    def conv(torch_name: str, path: tuple[str, ...]) -> None:
        out[f"{torch_name}.weight"] = ("params", (*path, "kernel"), True)

    def bn(torch_name: str, path: tuple[str, ...]) -> None:
        out[f"{torch_name}.weight"] = ("params", (*path, "scale"), False)
        out[f"{torch_name}.bias"] = ("params", (*path, "bias"), False)
        out[f"{torch_name}.running_mean"] = ("batch_stats", (*path, "mean"), False)
        out[f"{torch_name}.running_var"] = ("batch_stats", (*path, "var"), False)

    conv("conv1", ("conv1",))
    bn("bn1", ("bn1",))
    for stage, blocks in enumerate(STAGES[depth], start=1):
        for b in range(blocks):
            t, f = f"layer{stage}.{b}", f"layer{stage}_{b}"
            conv(f"{t}.conv1", (f, "conv1"))
            bn(f"{t}.bn1", (f, "bn1"))
            conv(f"{t}.conv2", (f, "conv2"))
            bn(f"{t}.bn2", (f, "bn2"))
            if b == 0 and stage > 1:
                conv(f"{t}.downsample.0", (f, "downsample_conv"))
                bn(f"{t}.downsample.1", (f, "downsample_bn"))
    return out


def read_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    """Read a checkpoint's tensors as NumPy arrays keyed by the torch names."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained weights not found: {path}")
    suffix = path.suffix.lower()
    try:
        if suffix in (".pth", ".pt"):
            return _read_torch(path)
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                return {k: np.asarray(data[k]) for k in data.files}
        if suffix == ".safetensors":
            from safetensors.numpy import load_file

            return dict(load_file(str(path)))
    except (ImportError, FileNotFoundError):
        raise
    except Exception as e:  # a corrupt or foreign file: say which one
        raise ValueError(f"cannot read pretrained weights {path}: {e}") from e
    raise ValueError(f"pretrained weights {path}: unsupported file type '{suffix}' "
                     "(expected .pth, .pt, .npz or .safetensors)")


def _read_torch(path: Path) -> dict[str, np.ndarray]:
    try:
        import torch
    except ImportError as e:
        raise ImportError(f"reading {path} needs PyTorch (pip install torch), or convert it to "
                          ".npz / .safetensors first") from e
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]  # a training checkpoint wrapping the weights
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path} holds a {type(obj).__name__}, not a state_dict")
    return {k: v.detach().cpu().float().numpy() if v.is_floating_point() else v.numpy()
            for k, v in obj.items() if isinstance(v, torch.Tensor)}


def _get(tree: Mapping[str, Any], path: Sequence[str]) -> Any:
    for key in path:
        if not isinstance(tree, Mapping) or key not in tree:
            return None
        tree = tree[key]
    return tree


def _set(tree: Mapping[str, Any], path: Sequence[str], value: Any) -> dict[str, Any]:
    """Copy of nested ``tree`` with ``path`` set (dicts copied along the path only)."""
    out = dict(tree)
    out[path[0]] = value if len(path) == 1 else _set(tree[path[0]], path[1:], value)
    return out


def convert_state_dict(state_dict: StateDict, variables: Mapping[str, Any], depth: int = 18,
                       source: str = "state_dict") -> dict[str, Any]:
    """Map ``state_dict`` onto a backbone's ``variables``, checking keys and shapes.

    Returns new variables (inputs untouched); values take the dtype of the leaves they replace.
    Raises one ``ValueError`` naming ``source`` and every missing / unexpected / wrong-shape key.
    """
    key_map = torchvision_key_map(depth)
    given = {k: v for k, v in state_dict.items()
             if not k.endswith(_IGNORED_SUFFIXES) and not k.startswith(_DROPPED_PREFIXES)}
    missing = sorted(set(key_map) - set(given))
    unexpected = sorted(set(given) - set(key_map))
    bad_shape, no_target = [], []
    out = dict(variables)
    for key, (collection, path, transpose) in key_map.items():
        leaf = _get(variables.get(collection, {}), path)
        if leaf is None or not hasattr(leaf, "shape"):
            no_target.append(f"{collection}/{'/'.join(path)}")
            continue
        if key not in given:
            continue
        value = np.asarray(given[key])
        if transpose and value.ndim == 4:
            value = value.transpose(2, 3, 1, 0)  # OIHW → HWIO
        if tuple(value.shape) != tuple(leaf.shape):
            want = tuple(leaf.shape)
            want = (want[3], want[2], want[0], want[1]) if transpose and len(want) == 4 else want
            bad_shape.append(f"{key}: expected {want}, got {tuple(np.shape(given[key]))}")
            continue
        out[collection] = _set(out[collection], path, jnp.asarray(value, dtype=leaf.dtype))
    problems = []
    if no_target:
        problems.append(f"the target variables are not a resnet{depth} (no {', '.join(no_target)})")
    if missing:
        problems.append(f"missing keys: {', '.join(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {', '.join(unexpected)}")
    if bad_shape:
        problems.append(f"wrong shapes: {'; '.join(bad_shape)}")
    if problems:
        raise ValueError(f"{source} does not match torchvision resnet{depth}: "
                         + " | ".join(problems))
    return out


def load_torchvision_resnet(path_or_state_dict: str | Path | StateDict,
                            variables: Mapping[str, Any], depth: int = 18) -> dict[str, Any]:
    """Backbone ``variables`` with every tensor replaced by the checkpoint's (see module doc)."""
    if isinstance(path_or_state_dict, Mapping):
        return convert_state_dict(path_or_state_dict, variables, depth)
    state = read_state_dict(path_or_state_dict)
    return convert_state_dict(state, variables, depth,
                              source=f"pretrained weights {path_or_state_dict}")


def find_backbone_paths(params: Mapping[str, Any], path: tuple[str, ...] = ()
                        ) -> list[tuple[str, ...]]:
    """Paths of the sub-trees of ``params`` that look like our ResNet (``conv1``, ``layer4_0``)."""
    if not isinstance(params, Mapping):
        return []
    if "conv1" in params and "bn1" in params and "layer4_0" in params:
        return [path]
    found: list[tuple[str, ...]] = []
    for key, sub in params.items():
        found.extend(find_backbone_paths(sub, (*path, key)))
    return found


def load_backbone_weights(variables: Mapping[str, Any], path: str | Path | StateDict,
                          backbone_path: Sequence[str] | None = None,
                          depth: int = 18) -> dict[str, Any]:
    """A whole model's variables with the ResNet at ``backbone_path`` loaded from ``path``.

    ``backbone_path`` is the module path of the ResNet (``('net', 'backbone')`` in a
    :class:`~sfs_jax.models.SegmentationModel`); ``None`` finds it, and fails unless exactly one
    ResNet is present.
    """
    if backbone_path is None:
        found = find_backbone_paths(variables.get("params", {}))
        if len(found) != 1:
            where = ", ".join("/".join(p) for p in found) or "none"
            raise ValueError(f"cannot place pretrained weights {path}: expected one ResNet "
                             f"backbone in the model, found {len(found)} ({where})")
        backbone_path = found[0]
    backbone_path = tuple(backbone_path)
    sub = {}
    for collection in ("params", "batch_stats"):
        node = _get(variables.get(collection, {}), backbone_path)
        if node is None:
            raise ValueError(f"model has no {collection} at backbone path "
                             f"'{'/'.join(backbone_path)}'")
        sub[collection] = node
    loaded = load_torchvision_resnet(path, sub, depth)
    out = dict(variables)
    for collection in ("params", "batch_stats"):
        if backbone_path:
            out[collection] = _set(variables[collection], backbone_path, loaded[collection])
        else:
            out[collection] = loaded[collection]
    return out


def apply_pretrained(variables: Mapping[str, Any], model_config: Any) -> Mapping[str, Any]:
    """Load ``model_config.pretrained`` (if set) into the model's ResNet, else return ``variables``.

    Call it after ``model.init``; ``model.backbone`` gives the depth.
    """
    path = model_config.get("pretrained", "") if hasattr(model_config, "get") else ""
    if not path:
        return variables
    depth = resnet_depth(model_config.backbone)
    return load_backbone_weights(variables, path, None, depth)
