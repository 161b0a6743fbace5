"""Random-access image/mask sources: folder datasets and CamVid.

A source is anything with ``__len__`` and ``__getitem__(i) -> {'image', 'label', 'name'}`` where
``image`` is uint8 ``H×W×3`` RGB and ``label`` uint8 ``H×W`` with values ``0..C-1`` or ``IGNORE``.
Pairing problems (:mod:`sfs_jax.data.pairing`: missing or unpaired files) are found when a
source is built and reported in one error listing every offender; problems of one item
(unreadable file, size mismatch, colours or ids outside the class table) are raised as
``DatasetError`` naming the file when that item is read.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image

from sfs_jax.classes import CAMVID_UNLABELLED, IGNORE, ClassTable
from sfs_jax.data.pairing import (  # noqa: F401 - pairing names, re-exported
    IMAGE_EXTS,
    Pair,
    camvid_pairs,
    check_root,
    folder_pairs,
    pairs_from_list,
    pairs_from_stems,
)

MASK_FORMATS = ("index", "color")
_MAX_LISTED = 20  # offenders listed in one error message


class DatasetError(ValueError):
    """Bad input data; the message names the file (also kept in ``.path``)."""

    def __init__(self, message: str, path: str | Path | None = None):
        super().__init__(message)
        self.path = None if path is None else str(path)


def _problem_error(what: str, problems: Sequence[str]) -> DatasetError:
    listed = "\n  ".join(problems[:_MAX_LISTED])
    more = f"\n  ... and {len(problems) - _MAX_LISTED} more" if len(problems) > _MAX_LISTED else ""
    return DatasetError(f"{what}: {len(problems)} problem(s):\n  {listed}{more}")


# ---------------------------------------------------------------------------------------------
# Reading and decoding


def read_image(path: str | Path) -> np.ndarray:
    """uint8 ``H×W×3`` RGB (grey and 16-bit images are converted)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"cannot read image {path}", path)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_mask(path: str | Path, mask_format: str) -> np.ndarray:
    """Raw mask values: ``H×W`` ids (palette PNGs give their indices) or ``H×W×3`` RGB colours."""
    try:
        with Image.open(path) as im:
            if mask_format == "color":
                return np.asarray(im.convert("RGB"))
            if im.mode == "LA":  # grey + alpha: the grey values are the ids
                return np.asarray(im.getchannel("L"))
            if im.mode in ("RGB", "RGBA"):
                rgb = np.asarray(im.convert("RGB"))
                if (rgb[..., 0] == rgb[..., 1]).all() and (rgb[..., 0] == rgb[..., 2]).all():
                    return np.ascontiguousarray(rgb[..., 0])
                raise DatasetError(f"mask {path} is a colour image but data.mask_format='index' "
                                   f"(use 'color' for colour-coded masks)", path)
            return np.asarray(im)
    except DatasetError:
        raise
    except Exception as e:  # noqa: BLE001 - PIL raises many types for broken files
        raise DatasetError(f"cannot read mask {path}: {e}", path) from e


def parse_id_map(spec: str | Mapping[Any, Any] | None, num_classes: int,
                 where: str = "data.id_map") -> dict[int, int] | None:
    """``{source_id: target_id}`` from a mapping, a JSON string or a path to a JSON file."""
    if spec is None or (isinstance(spec, str) and not spec.strip()):
        return None
    if isinstance(spec, str):
        text = spec
        if not spec.lstrip().startswith("{"):
            path = Path(spec)
            if not path.is_file():
                raise ValueError(f"{where}: neither a JSON object nor an existing file: {spec!r}")
            text, where = path.read_text(), f"{where} ({path})"
        try:
            spec = json.loads(text)
        except ValueError as e:
            raise ValueError(f"{where}: not valid JSON: {e}") from e
    if not isinstance(spec, Mapping):
        raise ValueError(f"{where}: expected an object {{source_id: target_id}}")
    out = {}
    for k, v in spec.items():
        try:
            src, dst = int(k), int(v)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: entry {k!r}: {v!r} is not integer -> integer") from e
        if not (0 <= src < 65536):
            raise ValueError(f"{where}: source id {src} outside 0..65535")
        if not (0 <= dst < num_classes or dst == IGNORE):
            raise ValueError(f"{where}: target id {dst} (from {src}) is outside the class table "
                             f"(0..{num_classes - 1}) and is not IGNORE={IGNORE}")
        out[src] = dst
    return out


class MaskDecoder:
    """Turns raw mask values into validated uint8 labels (plain data, picklable)."""

    def __init__(self, table: ClassTable, mask_format: str = "index",
                 id_map: Mapping[int, int] | None = None):
        if mask_format not in MASK_FORMATS:
            raise ValueError(f"data.mask_format must be one of {MASK_FORMATS}, got {mask_format!r}")
        self.num_classes = len(table)
        self.mask_format = mask_format
        self.id_map = None if id_map is None else dict(id_map)
        if self.id_map is not None and mask_format == "color":
            raise ValueError("data.id_map applies to index masks; colour masks are decoded "
                             "through the class table's colours (data.mask_format='color')")
        self.lut = None
        if self.id_map is not None:
            size = max(256, max(self.id_map, default=0) + 1)
            self.lut = np.full(size, IGNORE, np.uint8)
            for src, dst in self.id_map.items():
                self.lut[src] = dst
        if mask_format == "color":
            colors = [tuple(int(v) for v in c) for c in table.colors]
            dupes = sorted({c for c in colors if colors.count(c) > 1})
            if dupes:
                raise ValueError(f"class table '{table.name}' uses colours {dupes} for more than "
                                 f"one class; colour masks would be ambiguous")
            self.codes = _rgb_code(table.colors.reshape(-1, 1, 3)).ravel()
            self.ignore_code = (None if table.ignore_color is None
                                else int(_rgb_code(np.array([[table.ignore_color]]))[0, 0]))

    def __call__(self, raw: np.ndarray, path: str | Path) -> np.ndarray:
        if self.mask_format == "color":
            return self._from_colors(raw, path)
        if raw.ndim != 2:
            raise DatasetError(f"mask {path} has shape {raw.shape}; index masks are H×W", path)
        ids = raw
        if self.lut is not None:
            if ids.dtype == np.uint8:
                return self.lut[ids]
            inside = (ids >= 0) & (ids < len(self.lut))  # ids beyond the map are unmapped
            label = np.full(ids.shape, IGNORE, np.uint8)
            label[inside] = self.lut[ids[inside]]
            return label
        return self._checked(ids, path)

    def _checked(self, ids: np.ndarray, path: str | Path) -> np.ndarray:
        if ids.dtype != np.uint8:
            if ids.size and (ids.min() < 0 or ids.max() > 255):
                bad = np.unique(ids[(ids < 0) | (ids > 255)])
                raise DatasetError(_bad_ids_message(path, bad, self.num_classes), path)
            ids = ids.astype(np.uint8)
        counts = value_counts(ids)
        counts[: self.num_classes] = 0
        counts[IGNORE] = 0
        if counts.any():
            raise DatasetError(_bad_ids_message(path, np.flatnonzero(counts), self.num_classes),
                               path)
        return ids

    def _from_colors(self, raw: np.ndarray, path: str | Path) -> np.ndarray:
        if raw.ndim != 3 or raw.shape[-1] != 3:
            raise DatasetError(f"mask {path} has shape {raw.shape}; colour masks are H×W×3", path)
        code = _rgb_code(raw)
        label = np.full(code.shape, IGNORE, np.uint8)
        known = np.zeros(code.shape, bool)
        for cid, c in enumerate(self.codes):
            hit = code == c
            label[hit] = cid
            known |= hit
        if self.ignore_code is not None:
            known |= code == self.ignore_code
        if not known.all():
            bad = np.unique(code[~known])
            shown = ", ".join(str(_code_rgb(c)) for c in bad[:8])
            more = f" and {len(bad) - 8} more" if len(bad) > 8 else ""
            raise DatasetError(f"mask {path}: colour(s) {shown}{more} (RGB) not in the class "
                               f"table", path)
        return label


def value_counts(label: np.ndarray) -> np.ndarray:
    """Pixels per value 0..255 of a uint8 map (int64 [256]); OpenCV's histogram is about twice
    as fast as ``np.bincount`` and exact while no bin can pass float32's 2**24."""
    label = np.ascontiguousarray(label, np.uint8)
    if label.ndim == 2 and 0 < label.size < 2 ** 24:
        return cv2.calcHist([label], [0], None, [256], [0, 256]).ravel().astype(np.int64)
    return np.bincount(label.ravel(), minlength=256)


def _bad_ids_message(path: str | Path, bad: np.ndarray, num_classes: int) -> str:
    shown = ", ".join(str(int(v)) for v in bad[:16])
    return (f"mask {path}: label value(s) {shown} outside the class table (0..{num_classes - 1}) "
            f"and not IGNORE={IGNORE}")


def _rgb_code(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(np.int32)
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]


def _code_rgb(code: int) -> tuple[int, int, int]:
    code = int(code)
    return (code >> 16) & 255, (code >> 8) & 255, code & 255


# ---------------------------------------------------------------------------------------------
# Sources


class FolderSource:
    """Image/mask pairs on disk, decoded through a class table."""

    def __init__(self, pairs: Sequence[Pair], table: ClassTable, *, mask_format: str = "index",
                 id_map: Mapping[int, int] | None = None, name: str = "folder"):
        if not pairs:
            raise DatasetError(f"{name}: no image/mask pairs")
        self.pairs = list(pairs)
        self.table = table
        self.name = name
        self.decode = MaskDecoder(table, mask_format, id_map)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, i: int) -> dict[str, Any]:
        pair = self.pairs[int(i)]
        image = read_image(pair.image)
        label = self.decode(read_mask(pair.mask, self.decode.mask_format), pair.mask)
        if image.shape[:2] != label.shape:
            raise DatasetError(f"size mismatch: image {pair.image} is {image.shape[1]}x"
                               f"{image.shape[0]} but mask {pair.mask} is {label.shape[1]}x"
                               f"{label.shape[0]} (width x height)", pair.image)
        return {"image": image, "label": label, "name": pair.name}

    def __repr__(self) -> str:
        first = self.pairs[0].image
        return (f"FolderSource(name={self.name!r}, size={len(self)}, table={self.table.name!r}, "
                f"mask_format={self.decode.mask_format!r}, first={str(first)!r})")


def folder_source(root: str | Path, split: str, table: ClassTable, *, image_dir: str = "images",
                  mask_dir: str = "masks", list_file: str = "", mask_format: str = "index",
                  id_map: Mapping[int, int] | None = None, mask_suffix: str = "",
                  val_list: str = "", splits: Sequence[str] = ("train", "val", "test")
                  ) -> FolderSource:
    """A folder dataset's split (see :func:`~sfs_jax.data.pairing.folder_pairs`); raises one
    ``DatasetError`` listing every pairing problem."""
    pairs, problems = folder_pairs(root, split, image_dir=image_dir, mask_dir=mask_dir,
                                   list_file=list_file, mask_suffix=mask_suffix,
                                   val_list=val_list, splits=splits)
    if problems:
        raise _problem_error(f"folder dataset {root} split '{split}'", problems)
    return FolderSource(pairs, table, mask_format=mask_format, id_map=id_map,
                        name=f"{Path(root).name}/{split}")


def camvid_id_map() -> dict[int, int]:
    """CamVid's 0..10 stay, 11 (Unlabelled) becomes IGNORE."""
    return {**{i: i for i in range(CAMVID_UNLABELLED)}, CAMVID_UNLABELLED: IGNORE}


def camvid_source(root: str | Path, split: str, table: ClassTable) -> FolderSource:
    """CamVid (SegNet 11-class copy) from its ``<split>.txt`` lists."""
    if len(table) != CAMVID_UNLABELLED:
        raise ValueError(f"data.classes: CamVid needs an 11-class table, got '{table.name}' "
                         f"with {len(table)}")
    pairs, problems = camvid_pairs(root, split)
    if problems:
        raise _problem_error(f"CamVid {root} split '{split}'", problems)
    return FolderSource(pairs, table, id_map=camvid_id_map(), name=f"camvid/{split}")
