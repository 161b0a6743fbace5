"""Scenes by (seed, split, index) and the random-access source the loader reads."""

from __future__ import annotations

from typing import Any

import numpy as np

from sfs_jax.classes import SFS_CLASSES, ClassTable
from sfs_jax.data.synthetic.layouts import make_scene
from sfs_jax.data.synthetic.render import render
from sfs_jax.data.synthetic.scene import TRAV_CURB

SPLIT_OFFSETS = {"train": 0, "val": 1, "test": 2}


def render_scene(seed: int, index: int, size: tuple[int, int] = (96, 128), split: str = "train",
                 layout: str | None = None) -> dict[str, Any]:
    """Scene ``index`` of ``split`` for ``seed``: ``{'image', 'label', 'name', 'layout'}``.

    The same arguments always give the same scene; the split offsets the seed so train, val and
    test never share scenes. A sampled scene with fewer than 0.2 % curb pixels in view is redrawn
    (deterministically), so every scene contains curbs.
    """
    if split not in SPLIT_OFFSETS:
        raise ValueError(f"unknown split '{split}' for synthetic scenes ({list(SPLIT_OFFSETS)})")
    h, w = int(size[0]), int(size[1])
    if h < 8 or w < 8:
        raise ValueError(f"synthetic scene size {size} is too small (at least 8x8)")
    for attempt in range(16):
        rng = np.random.default_rng([int(seed), SPLIT_OFFSETS[split], int(index), attempt])
        scene = make_scene(rng, layout)
        image, label = render(scene, (h, w), rng)
        curbs = np.count_nonzero(label >= TRAV_CURB)
        if curbs >= 0.002 * h * w:
            break
    return {"image": image, "label": label, "name": f"synthetic_{split}_{index:05d}",
            "layout": scene.layout}


class SyntheticSource:
    """``count`` synthetic scenes of one split, rendered on demand and kept in a small cache."""

    def __init__(self, count: int, size: tuple[int, int] = (96, 128), seed: int = 0,
                 split: str = "train", table: ClassTable = SFS_CLASSES,
                 cache_bytes: int = 256 << 20):
        if count <= 0:
            raise ValueError(f"data.synthetic_count must be positive, got {count}")
        if table.names != SFS_CLASSES.names:
            raise ValueError(f"data.classes: synthetic scenes are labelled with the "
                             f"{len(SFS_CLASSES)} SFS classes {SFS_CLASSES.names}; the class "
                             f"table '{table.name}' has {table.names}; for your own data "
                             f"set data.source=folder and data.root (docs/DATA.md)")
        if split not in SPLIT_OFFSETS:
            raise ValueError(f"unknown split '{split}' for synthetic scenes "
                             f"({list(SPLIT_OFFSETS)})")
        self.count, self.size, self.seed, self.split = int(count), tuple(size), int(seed), split
        self.table = table
        self.image_size = (int(size[0]), int(size[1]))  # every item has this size
        per_item = int(size[0]) * int(size[1]) * 4
        self._cache_items = max(0, cache_bytes // max(per_item, 1))
        self._cache: dict[int, dict[str, Any]] = {}

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = int(i)
        if not 0 <= i < self.count:
            raise IndexError(f"synthetic scene {i} out of range 0..{self.count - 1}")
        item = self._cache.get(i)
        if item is None:
            scene = render_scene(self.seed, i, self.size, self.split)
            item = {"image": scene["image"], "label": scene["label"], "name": scene["name"]}
            if len(self._cache) < self._cache_items:
                self._cache[i] = item
        return dict(item)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = {}  # workers render their own
        return state

    def __repr__(self) -> str:
        return (f"SyntheticSource(split={self.split!r}, count={self.count}, size={self.size}, "
                f"seed={self.seed})")


STREAM_SPAN = 1 << 40  # scene indices of one training seed: seed · 2^40 + stream position


def stream_index(seed: int, position: int) -> int:
    """The training scene at ``position`` of training seed ``seed``'s stream (each seed sees its
    own scenes; the stream never repeats one)."""
    return int(seed) % (1 << 20) * STREAM_SPAN + int(position)


class SyntheticStream:
    """Unbounded training scenes: ``stream[k]`` is train scene ``k`` of ``seed``, made on demand.

    ``unbounded = True`` tells the loader to draw record ``stream_index(train seed, position)``
    instead of permuting epochs; ``len()`` is a nominal bound on the keys. Nothing is cached (a
    scene is seen once).
    """

    unbounded = True

    def __init__(self, size: tuple[int, int] = (96, 128), seed: int = 0,
                 table: ClassTable = SFS_CLASSES):
        SyntheticSource(1, size, seed=seed, split="train", table=table)  # same checks
        self.size, self.seed, self.split, self.table = tuple(size), int(seed), "train", table
        self.image_size = (int(size[0]), int(size[1]))

    def __len__(self) -> int:
        return (1 << 20) * STREAM_SPAN

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = int(i)
        if i < 0:
            raise IndexError(f"synthetic stream scene {i} is negative")
        scene = render_scene(self.seed, i, self.size, "train")
        return {"image": scene["image"], "label": scene["label"], "name": scene["name"]}

    def __repr__(self) -> str:
        return f"SyntheticStream(size={self.size}, seed={self.seed})"
