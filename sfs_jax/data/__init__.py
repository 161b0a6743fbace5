"""Data: sources (folder datasets, CamVid, synthetic SFS scenes), transforms and loaders.

``build_source(data_config, split)`` and ``class_table(data_config)`` read the ``data`` group of
the config (``sfs_jax.config.base_config().data``). The loaders (``make_train_loader``,
``eval_batches``, ``TrainLoader``) import grain, and grain imports jax, so they are loaded on
first use: scanning a dataset does not pay for it.
"""

from __future__ import annotations

from typing import Any

from sfs_jax.classes import CAMVID_CLASSES, ClassTable, get_class_table
from sfs_jax.data.sources import (
    DatasetError,
    FolderSource,
    camvid_source,
    folder_source,
    parse_id_map,
)
from sfs_jax.data.synthetic import SyntheticSource

SOURCES = ("synthetic", "folder", "camvid")
_LOADER_NAMES = ("make_train_loader", "eval_batches", "TrainLoader")

__all__ = ["SOURCES", "DatasetError", "FolderSource", "SyntheticSource", "build_source",
           "class_table", "split_name", *_LOADER_NAMES]


def class_table(data_config: Any) -> ClassTable:
    """The class table of ``data.classes``; CamVid with the default 'sfs' uses CamVid's table."""
    spec = data_config.get("classes", "sfs")
    if data_config.get("source", "synthetic") == "camvid" and spec == "sfs":
        return CAMVID_CLASSES
    return get_class_table(spec)


def split_name(data_config: Any, split: str) -> str:
    """'train' | 'val' | 'test' -> the dataset's own name (``data.<split>_split``); other names
    pass through."""
    key = f"{split}_split"
    return str(data_config.get(key, split)) if split in ("train", "val", "test") else split


def build_source(data_config: Any, split: str):
    """The random-access source of one split (see ``data.source``)."""
    kind = data_config.get("source", "synthetic")
    table = class_table(data_config)
    if kind == "synthetic":
        if split not in ("train", "val", "test"):
            raise ValueError(f"synthetic scenes have splits train/val/test, not '{split}'")
        count = int(data_config.synthetic_count)
        if split != "train":
            count = max(1, count // 4)
        return SyntheticSource(count, tuple(data_config.synthetic_size),
                               seed=int(data_config.get("synthetic_seed", 0)), split=split,
                               table=table)
    name = split_name(data_config, split)
    root = data_config.get("root", "")
    if kind == "camvid":
        return camvid_source(root, name, table)
    if kind == "folder":
        return folder_source(
            root, name, table, image_dir=data_config.get("image_dir", "images"),
            mask_dir=data_config.get("mask_dir", "masks"),
            list_file=data_config.get("list_file", ""),
            mask_format=data_config.get("mask_format", "index"),
            id_map=parse_id_map(data_config.get("id_map", ""), len(table)))
    raise ValueError(f"data.source must be one of {SOURCES}, got '{kind}'")


def __getattr__(name: str):
    if name in _LOADER_NAMES:
        from sfs_jax.data import loader

        return getattr(loader, name)
    raise AttributeError(f"module 'sfs_jax.data' has no attribute '{name}'")
