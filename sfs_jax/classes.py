"""Class tables: the label ids a dataset uses, their names, display colours and traversability.

A table is plain data (a frozen dataclass of frozen dataclasses) so it can be passed to a loader,
written next to a run's results and read back. Ids are contiguous ``0..C-1`` because they index
logits; ``IGNORE`` (255) marks pixels left out of the loss and the metrics.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sfs_jax.files import read_json_or_yaml

IGNORE = 255
"""Label value of pixels that take no part in the loss or the metrics."""

MAX_CLASSES = IGNORE  # ids 0..254 fit a uint8 label next to IGNORE


@dataclass(frozen=True)
class ClassInfo:
    id: int
    name: str
    color: tuple[int, int, int]  # RGB, used for colour masks and visualisation
    traversable: bool


@dataclass(frozen=True)
class ClassTable:
    """An ordered set of classes; ``classes[i].id == i``.

    ``ignore_color`` (optional) is the RGB colour that colour-coded masks use for ignored pixels.
    """

    name: str
    classes: tuple[ClassInfo, ...]
    ignore_color: tuple[int, int, int] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "classes", tuple(self.classes))
        _validate(self.classes, source=f"class table '{self.name}'")

    def __len__(self) -> int:
        return len(self.classes)

    def __getitem__(self, i: int) -> ClassInfo:
        return self.classes[i]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.classes]

    @property
    def colors(self) -> np.ndarray:
        """``C × 3`` uint8 RGB colours."""
        return np.array([c.color for c in self.classes], dtype=np.uint8).reshape(-1, 3)

    @property
    def traversable(self) -> np.ndarray:
        """``C`` bools: may a wheeled robot drive on this class."""
        return np.array([c.traversable for c in self.classes], dtype=bool)

    def index(self, name: str) -> int:
        """The id of the class called ``name`` (``KeyError`` naming it otherwise)."""
        for c in self.classes:
            if c.name == name:
                return c.id
        raise KeyError(f"class '{name}' not in class table '{self.name}' ({self.names})")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name,
            "classes": [
                {"id": c.id, "name": c.name, "color": list(c.color), "traversable": c.traversable}
                for c in self.classes
            ],
        }
        if self.ignore_color is not None:
            out["ignore_color"] = list(self.ignore_color)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | Sequence[Mapping[str, Any]],
                  name: str = "custom", source: str | None = None) -> ClassTable:
        """Build a table from ``to_dict`` output or from a bare list of class entries.

        ``source`` (a file name) is named in errors.
        """
        where = source or f"class table '{name}'"
        ignore_color = None
        if isinstance(data, Mapping):
            if "classes" not in data:
                raise ValueError(f"{where}: expected a list of classes or a mapping with 'classes'")
            name = str(data.get("name", name))
            entries = data["classes"]
            if data.get("ignore_color") is not None:
                ignore_color = _color(data["ignore_color"], where, "ignore_color")
        else:
            entries = data
        if not isinstance(entries, Sequence) or isinstance(entries, str) or not entries:
            raise ValueError(f"{where}: 'classes' must be a non-empty list")
        classes = [_entry(e, i, where) for i, e in enumerate(entries)]
        classes.sort(key=lambda c: c.id)
        _validate(classes, source=where)
        return cls(name, tuple(classes), ignore_color)


def _color(value: Any, where: str, what: str) -> tuple[int, int, int]:
    if (not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 3
            or not all(isinstance(v, (int, np.integer)) and 0 <= v <= 255 for v in value)):
        raise ValueError(f"{where}: {what} must be three integers in 0..255, got {value!r}")
    return (int(value[0]), int(value[1]), int(value[2]))


def _entry(entry: Any, position: int, where: str) -> ClassInfo:
    label = f"entry {position}"
    if not isinstance(entry, Mapping):
        raise ValueError(f"{where}: {label} must be a mapping with id, name, color, traversable")
    missing = [k for k in ("id", "name", "color", "traversable") if k not in entry]
    if missing:
        raise ValueError(f"{where}: {label} ({dict(entry)}) lacks {missing}")
    cid, name, trav = entry["id"], entry["name"], entry["traversable"]
    if not isinstance(cid, (int, np.integer)) or isinstance(cid, bool):
        raise ValueError(f"{where}: {label} has a non-integer id {cid!r}")
    if not isinstance(name, str) or not name:
        raise ValueError(f"{where}: {label} (id {cid}) has no name")
    if not isinstance(trav, bool):
        raise ValueError(f"{where}: {label} ('{name}') traversable must be true/false, "
                         f"got {trav!r}")
    color = _color(entry["color"], where, f"{label} ('{name}') color")
    return ClassInfo(int(cid), name, color, trav)


def _validate(classes: Sequence[ClassInfo], source: str) -> None:
    if not classes:
        raise ValueError(f"{source}: no classes")
    if len(classes) > MAX_CLASSES:
        raise ValueError(f"{source}: {len(classes)} classes; at most {MAX_CLASSES} fit "
                         f"uint8 labels next to IGNORE={IGNORE}")
    for expected, c in enumerate(classes):
        if c.id != expected:
            raise ValueError(f"{source}: ids must be contiguous 0..{len(classes) - 1}; "
                             f"entry '{c.name}' has id {c.id} where {expected} was expected")
    names = [c.name for c in classes]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"{source}: duplicate class names {dupes}")


def _table(name: str, rows: Sequence[tuple[str, tuple[int, int, int], bool]],
           ignore_color: tuple[int, int, int] | None = None) -> ClassTable:
    return ClassTable(name, tuple(ClassInfo(i, n, c, t) for i, (n, c, t) in enumerate(rows)),
                      ignore_color)


SFS_CLASSES = _table("sfs", [
    # Traversability as in the paper's delivery-robot example; grass counts as traversable
    # (a driving policy may still treat it with caution).
    ("Non-traversable", (0, 0, 0), False),
    ("Asphalt road", (128, 64, 128), False),
    ("Crosswalk", (255, 255, 255), True),
    ("Sidewalk", (244, 35, 232), True),
    ("Indoor floor", (70, 130, 180), True),
    ("Braille block", (255, 215, 0), True),
    ("Pedestrian priority road", (255, 128, 0), True),
    ("Grass", (107, 142, 35), True),
    ("Cement road", (160, 160, 160), True),
    ("Traversable curb", (0, 255, 0), True),
    ("Non-traversable curb", (255, 0, 0), False),
])

CAMVID_CLASSES = _table("camvid", [
    # The SegNet 11-class CamVid; mask value 11 (Unlabelled, black) is mapped to IGNORE.
    ("Sky", (128, 128, 128), False),
    ("Building", (128, 0, 0), False),
    ("Pole", (192, 192, 128), False),
    ("Road", (128, 64, 128), False),
    ("Pavement", (60, 40, 222), True),
    ("Tree", (128, 128, 0), False),
    ("SignSymbol", (192, 128, 128), False),
    ("Fence", (64, 64, 128), False),
    ("Car", (64, 0, 128), False),
    ("Pedestrian", (64, 64, 0), False),
    ("Bicyclist", (0, 128, 192), False),
], ignore_color=(0, 0, 0))

CAMVID_UNLABELLED = 11  # mask value of CamVid's 'Unlabelled' pixels

BUILTIN_TABLES = {"sfs": SFS_CLASSES, "camvid": CAMVID_CLASSES}


def load_class_table(path: str | Path) -> ClassTable:
    """Read a table from JSON or YAML: a list of ``{id, name, color, traversable}`` or a mapping
    ``{name, classes: [...], ignore_color}``. Errors name the file and the offending entry."""
    path = Path(path)
    data = read_json_or_yaml(path, "class table")
    return ClassTable.from_dict(data, name=path.stem, source=f"class table {path}")


def get_class_table(spec: str | Path | ClassTable) -> ClassTable:
    """``'sfs'`` | ``'camvid'`` | a path to a JSON/YAML table | a table (returned as is)."""
    if isinstance(spec, ClassTable):
        return spec
    key = str(spec)
    if key.lower() in BUILTIN_TABLES:
        return BUILTIN_TABLES[key.lower()]
    if Path(key).suffix.lower() in (".json", ".yaml", ".yml") or Path(key).is_file():
        return load_class_table(key)
    raise ValueError(f"unknown class table '{key}': use 'sfs', 'camvid' or a .json/.yaml file")
