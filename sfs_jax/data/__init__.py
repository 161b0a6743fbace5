"""Data: sources (folder datasets, CamVid, synthetic SFS scenes), transforms and loaders.

``build_source(data_config, split)`` and ``class_table(data_config)`` read the ``data`` group of
the config (``sfs_jax.config.base_config().data``). The loaders (``make_train_loader``,
``eval_batches``, ``TrainLoader``) import grain, and grain imports jax, so they are loaded on
first use: scanning a dataset does not pay for it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sfs_jax.classes import CAMVID_CLASSES, ClassTable, get_class_table
from sfs_jax.data.sources import (
    DatasetError,
    FolderSource,
    camvid_source,
    folder_source,
    parse_id_map,
)
from sfs_jax.data.synthetic import SyntheticSource, SyntheticStream

# data.source name -> builder(data_config, split, table) of a random-access source.
SOURCES: dict[str, Callable[[Any, str, ClassTable], Any]] = {}
_LOADER_NAMES = ("make_train_loader", "eval_batches", "TrainLoader")


def register_source(name: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator adding a source builder ``fn(data_config, split, table)`` as ``data.source``
    ``name`` (the ``split`` is the canonical train/val/test or another name)."""

    def add(builder: Callable[..., Any]) -> Callable[..., Any]:
        if name in SOURCES and SOURCES[name] is not builder:
            raise ValueError(f"data source '{name}' is already registered")
        SOURCES[name] = builder
        return builder

    return add


__all__ = ["SOURCES", "DatasetError", "FolderSource", "SyntheticSource", "build_source",
           "class_table", "register_source", "split_name", *_LOADER_NAMES]


def class_table(data_config: Any) -> ClassTable:
    """The class table of ``data.classes``; CamVid with the default 'sfs' uses CamVid's table."""
    spec = data_config.classes
    if not str(spec).strip():
        raise ValueError("data.classes is empty (set data.classes to 'sfs', 'camvid' or a "
                         ".json/.yaml class table, see docs/DATA.md)")
    if data_config.source == "camvid" and spec == "sfs":
        return CAMVID_CLASSES
    return get_class_table(spec)


def split_name(data_config: Any, split: str) -> str:
    """'train' | 'val' | 'test' -> the dataset's own name (``data.<split>_split``); other names
    pass through."""
    key = f"{split}_split"
    return str(data_config[key]) if split in ("train", "val", "test") else split


def build_source(data_config: Any, split: str):
    """The random-access source of one split (see ``data.source``)."""
    kind = data_config.source
    if kind not in SOURCES:
        raise ValueError(f"data.source must be one of {sorted(SOURCES)}, got '{kind}'")
    return SOURCES[kind](data_config, split, class_table(data_config))


def reject_root(data_config: Any) -> None:
    """Sources that read no files refuse a set ``data.root`` rather than silently ignore it."""
    if str(data_config.root).strip():
        raise ValueError(f"data.root is set ({data_config.root!r}) but data.source is "
                         f"'{data_config.source}', which reads no files: set "
                         f"data.source=folder (or camvid) to train on that folder, or leave "
                         f"data.root empty")


@register_source("synthetic")
def _synthetic(data_config: Any, split: str, table: ClassTable) -> SyntheticSource:
    reject_root(data_config)
    if split not in ("train", "val", "test"):
        raise ValueError(f"synthetic scenes have splits train/val/test, not '{split}'")
    count = int(data_config.synthetic_count)
    if split != "train":
        count = held_out_count(data_config, split, max(1, count // 4))
    return SyntheticSource(count, tuple(data_config.synthetic_size),
                           seed=int(data_config.synthetic_seed), split=split, table=table)


def held_out_count(data_config: Any, split: str, default: int) -> int:
    """Scenes of the synthetic ``val`` or ``test`` split: ``data.synthetic_<split>_count``, or
    ``default`` (the source's own rule) where that is 0."""
    key = f"synthetic_{split}_count"
    value = data_config.get(key, 0)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"config key 'data.{key}' must be a whole number of scenes >= 0 "
                         f"(0 = the default of {default}), got {value!r}")
    return int(value) or int(default)


@register_source("synthetic_stream")
def _synthetic_stream(data_config: Any, split: str, table: ClassTable):
    """Unbounded training scenes; val/test are fixed sets of ``data.synthetic_count`` each
    (``data.synthetic_val_count`` / ``synthetic_test_count`` where set)."""
    reject_root(data_config)
    if split not in ("train", "val", "test"):
        raise ValueError(f"synthetic scenes have splits train/val/test, not '{split}'")
    size, seed = tuple(data_config.synthetic_size), int(data_config.synthetic_seed)
    if split == "train":
        return SyntheticStream(size, seed=seed, table=table)
    count = held_out_count(data_config, split, int(data_config.synthetic_count))
    return SyntheticSource(count, size, seed=seed, split=split, table=table)


@register_source("camvid")
def _camvid(data_config: Any, split: str, table: ClassTable) -> FolderSource:
    return camvid_source(data_config.root, split_name(data_config, split), table)


@register_source("folder")
def _folder(data_config: Any, split: str, table: ClassTable) -> FolderSource:
    return folder_source(
        data_config.root, split_name(data_config, split), table,
        image_dir=data_config.image_dir, mask_dir=data_config.mask_dir,
        list_file=data_config.list_file, mask_format=data_config.mask_format,
        id_map=parse_id_map(data_config.id_map, len(table)), mask_suffix=data_config.mask_suffix,
        **holdout(data_config))


def holdout(data_config: Any) -> dict[str, Any]:
    """``data.val_list`` and the three split names, as :func:`folder_pairs` takes them."""
    return {"val_list": str(data_config.get("val_list", "") or ""),
            "splits": tuple(str(data_config[f"{s}_split"]) for s in ("train", "val", "test"))}


def __getattr__(name: str):
    if name in _LOADER_NAMES:
        from sfs_jax.data import loader

        return getattr(loader, name)
    raise AttributeError(f"module 'sfs_jax.data' has no attribute '{name}'")
