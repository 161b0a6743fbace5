"""The configuration schema: every key a run may set, with the built-in defaults.

``base_config()`` is the single source of truth for which keys exist. Experiment files in
``configs/`` start from it and change values; command-line overrides (``--config.a.b=v``) and sweep
overrides can only set keys that exist here, so a typo ends in an error naming the key instead of
being silently ignored.
"""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import ml_collections


def base_config() -> ml_collections.ConfigDict:
    """Every key with its schema value: BiSeNet + DCRM on 64 synthetic SFS scenes, small enough
    for a CPU. The command line's default run is :func:`get_config` (these values with
    :data:`DEFAULT_RUN`)."""
    c = ml_collections.ConfigDict()
    c.seed = 0

    c.model = ml_collections.ConfigDict()
    c.model.name = "bisenet"  # bisenet | swiftnet | afpnet | segnet | erfpspnet | inception_fcn
    c.model.backbone = "resnet18"  # resnet18 | resnet34 (for ResNet-based nets)
    c.model.pretrained = ""  # path to torchvision resnet weights (.pth / .npz / .safetensors)
    c.model.scratch_warning = ""  # printed as a warning when model.pretrained is empty
    c.model.width = 128  # decoder / context width where the network has one
    # bisenet: FFM channel attention. v1 (default) = the published BiSeNet V1 (1x1 conv to C/4,
    # ReLU, 1x1 conv, sigmoid; no BN) | bn = conv + BatchNorm (the widely used implementation's)
    c.model.ffm = "v1"
    c.model.init_from = ""  # a trained workdir: start from its best checkpoint (DCRM stays fresh)
    c.model.dcrm = ml_collections.ConfigDict()
    c.model.dcrm.enabled = True
    c.model.dcrm.filter = "dynamic"  # dynamic | conv (Table 2: k×k conv, no pooling) | static
    c.model.dcrm.conv_kernel = 3  # filter='conv': k of the k×k convolution on the scores
    c.model.dcrm.asn = True
    c.model.dcrm.pool = 20  # max-pool window = stride S
    c.model.dcrm.upsample = "bilinear"  # bilinear | nearest
    c.model.dcrm.placement = "output"  # output (the paper: input resolution) | head (native stride)
    c.model.dcrm.hidden = (32,)  # widths of the 3x3 ConvBNReLU layers of the filter generator

    c.data = ml_collections.ConfigDict()
    c.data.source = "synthetic"  # synthetic | synthetic_stream (unbounded train) | folder | camvid
    c.data.root = ""  # folder datasets and CamVid
    c.data.classes = "sfs"  # sfs | camvid | path to a JSON/YAML class table
    c.data.train_split = "train"
    c.data.val_split = "val"
    c.data.test_split = "test"
    c.data.image_dir = "images"  # folder datasets: <root>/<image_dir>/<split>/...
    c.data.mask_dir = "masks"
    c.data.list_file = ""  # folder datasets: optional '<split>.txt' pattern, '{split}' substituted
    c.data.val_list = ""  # folder datasets: names list of the val images; train = all the others
    c.data.mask_suffix = ""  # folder datasets: masks named <image name><suffix>, e.g. '_l'
    c.data.mask_format = "index"  # index | color
    c.data.id_map = ""  # JSON {source_id: target_id}; unmapped ids become ignore
    c.data.synthetic_size = (64, 96)  # (h, w) of synthetic scenes
    # synthetic train scenes (val/test get a quarter); with data.source='synthetic_stream' the
    # train split is unbounded and val/test hold synthetic_count scenes each
    c.data.synthetic_count = 64
    # val / test scenes of the synthetic sources; 0 keeps the rule above (a quarter of
    # synthetic_count, or synthetic_count with 'synthetic_stream')
    c.data.synthetic_val_count = 0
    c.data.synthetic_test_count = 0
    c.data.synthetic_seed = 0  # fixes the synthetic dataset independently of the training seed
    # () = the network sees each evaluated frame at its own size; (h, w) only shrinks the
    # network's input (also predict's and export's): predictions are resized back and every
    # frame is scored at its own resolution
    c.data.eval_size = ()
    c.data.train_resize = ()  # optional (h, w) every training image is resized to before augmenting
    c.data.scale_range = (0.5, 2.0)
    c.data.crop = (64, 96)
    c.data.flip = 0.5
    c.data.color_jitter = 0.0
    c.data.batch_size = 4  # global batch (all devices, all hosts)
    c.data.num_workers = 0
    c.data.prefetch = 2
    c.data.read_threads = 1  # grain reader threads

    c.train = ml_collections.ConfigDict()
    c.train.steps = 300
    c.train.lr = 0.01
    c.train.momentum = 0.9
    c.train.weight_decay = 5e-4
    c.train.power = 0.9
    c.train.warmup = 20
    c.train.head_lr_mult = 1.0  # learning-rate multiplier for non-backbone parameters
    c.train.trainable = "all"  # all | dcrm (the probe: frozen net in inference mode, DCRM learns)
    c.train.loss = "ohem"  # ohem | ce
    c.train.ohem_thresh = 0.7
    c.train.ohem_min_kept_div = 16
    c.train.aux_weight = 1.0
    c.train.dtype = "float32"  # float32 | bfloat16 (compute; parameters stay float32)
    c.train.log_every = 20
    c.train.eval_every = 150
    c.train.checkpoint_every = 150
    c.train.keep = 2  # last k checkpoints kept (the best by mIoU is kept as well)
    c.train.num_seeds = 1  # >1: train that many seeds at once in one compiled program
    c.train.seed_batching = "vmap"  # vmap (seeds batched into every kernel) | map (in turn)
    c.train.progress = True
    # minutes this attempt may train (0 = no limit): then it stops at a step boundary with a
    # checkpoint, and the same command continues it
    c.train.max_minutes = 0.0
    # raising train.steps on a run past its warm-up: continue (the decayed rate goes on to 0) |
    # restart (a new warm-up + poly over the added steps); see sfs_jax/schedule.py
    c.train.extend = ""
    c.train.extensions = ()  # written by the trainer: 'STEP:STEPS_BEFORE:MODE' per extension

    c.parallel = ml_collections.ConfigDict()
    c.parallel.mode = "jit"  # jit | shard_map | pmap
    c.parallel.grad_accum = 1  # micro-batches per step

    c.eval = ml_collections.ConfigDict()
    c.eval.num_images = 0  # 0 = the whole split
    c.eval.num_vis = 4  # validation images in the prediction grid
    c.eval.split = "val"  # split evaluated at the end of training (eval.json)
    # fold each eval-mode BatchNorm into the convolution before it (evaluation, predict, export;
    # never training): the same logits within float32 rounding (sfs_jax/models/fold.py). A
    # Predictor folds once per compiled input size and an export its constant weights, both
    # faster on a CPU; the evaluation's compiled step takes the weights as arguments and rescales
    # them on every call, which costs more than it saves on small frames, so it is off by
    # default (python -m sfs_jax.benchmarks.fold_bn).
    c.eval.fold_batch_norm = False
    return c


#: What the built-in default run (``python -m sfs_jax.train`` with no flags) changes in the
#: schema's values: the candidate of ``experiments/default_run.py`` with the best val mIoU, its
#: steps the most that stay near five minutes of a 2-core CPU over three seeds (docs/BENCHMARKS.md,
#: "The default run"). Unbounded scenes instead of 64 repeated ones; every key is one that sweep
#: sets, so its runs do not depend on this table.
DEFAULT_RUN = {
    "data.source": "synthetic_stream",
    "data.batch_size": 8,
    "data.scale_range": (0.75, 1.5),
    "train.lr": 0.02,
    "train.steps": 650,
    "train.eval_every": 100,
    "train.checkpoint_every": 100,
    "train.log_every": 50,
}


def get_config() -> ml_collections.ConfigDict:
    """The built-in default run; this module is also a config file (the command line's default
    ``--config``). Experiment files and tests start from :func:`base_config` instead."""
    return apply_overrides(base_config(), DEFAULT_RUN)


def call_python_file(path: str | Path, function: str, kind: str) -> Any:
    """Import the Python file ``path`` (a config or sweep file) and return ``function()``'s value;
    a missing file or function is an error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{kind} file not found: {path}")
    spec = importlib.util.spec_from_file_location(f"sfs_{kind}_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(module)
    if not hasattr(module, function):
        raise ValueError(f"{kind} file {path} has no {function}()")
    return getattr(module, function)()


def load_config_file(path: str | Path) -> ml_collections.ConfigDict:
    """Import a Python config file and call its ``get_config()``."""
    return call_python_file(path, "get_config", "config")


def check_keys(config: ml_collections.ConfigDict, schema: ml_collections.ConfigDict | None = None,
               prefix: str = "") -> None:
    """Refuse any key that the schema (``base_config()``) does not have, naming the key."""
    schema = base_config() if schema is None else schema
    for key, value in config.items():
        full = f"{prefix}{key}"
        if key not in schema:
            raise KeyError(f"unknown config key '{full}'")
        if isinstance(value, ml_collections.ConfigDict):
            if not isinstance(schema[key], ml_collections.ConfigDict):
                raise KeyError(f"config key '{full}' is not a group")
            check_keys(value, schema[key], prefix=f"{full}.")


def parse_value(text: str) -> Any:
    """Parse an override value the way a user types it: JSON/Python literals, else a string."""
    low = text.strip()
    if low in ("True", "true"):
        return True
    if low in ("False", "false"):
        return False
    try:
        return json.loads(low)
    except ValueError:
        pass
    try:
        import ast

        return ast.literal_eval(low)
    except (ValueError, SyntaxError):
        return text


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """``['train.lr=0.1', …]`` → ``{'train.lr': 0.1, …}`` (values by :func:`parse_value`)."""
    pairs = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"override '{item}' is not of the form key=value")
        key, value = item.split("=", 1)
        pairs[key.strip()] = parse_value(value)
    return pairs


def apply_overrides(config: ml_collections.ConfigDict,
                    overrides: Mapping[str, Any] | Iterable[str]) -> ml_collections.ConfigDict:
    """Return a copy of ``config`` with dotted-key overrides set (``{'train.lr': 0.1}`` or
    ``['train.lr=0.1']``); an unknown key raises ``KeyError`` naming it."""
    config = ml_collections.ConfigDict(config.to_dict())
    if not isinstance(overrides, Mapping):
        overrides = parse_overrides(overrides)
    for key, value in overrides.items():
        node = config
        parts = key.split(".")
        for part in parts[:-1]:
            if part not in node or not isinstance(node[part], ml_collections.ConfigDict):
                raise KeyError(f"unknown config key '{key}'")
            node = node[part]
        if parts[-1] not in node:
            raise KeyError(f"unknown config key '{key}'")
        old = node[parts[-1]]
        if isinstance(old, tuple) and isinstance(value, list):
            value = tuple(value)
        if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        with config.unlocked():
            node[parts[-1]] = value
    return config


def to_json(config: ml_collections.ConfigDict) -> str:
    return json.dumps(config.to_dict(), indent=2, sort_keys=True, default=list)


def from_json(text: str) -> ml_collections.ConfigDict:
    """Rebuild a config saved with ``to_json`` (lists become tuples where the schema has them)."""
    return from_dict(json.loads(text))


def from_dict(data: Mapping[str, Any]) -> ml_collections.ConfigDict:
    """The schema with every value of the nested dict ``data`` set (unknown keys are errors)."""
    return apply_overrides(base_config(), flatten(data))


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` → ``{"a.b": 1}`` (the dotted keys overrides use)."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out
