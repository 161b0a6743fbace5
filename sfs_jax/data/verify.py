"""Every file of a split checked before a run compiles: image headers, masks and their label ids.

A bad file found by the loader stops training minutes in, after compilation; found here it stops
the run before anything is written. Per image/mask pair :func:`inspect_pair` reads

* the image's header (its size, EXIF rotation included) and its end: a PNG must end in its
  ``IEND`` chunk and a JPEG in its end-of-image marker, else the image is decoded in full and a
  truncated one is a problem (decoding every image would double the cost for nothing it finds);
* the whole mask, through the same decoder as training: its size must match the image's and
  every label id must be in the class table (or be mapped by ``data.id_map``).

Pairs are inspected on a thread pool (PIL, OpenCV and NumPy release the GIL while decoding).
:func:`preflight` runs it over every split a run reads and raises one ``DatasetError`` listing
the problems; ``python -m sfs_jax.data check`` (:mod:`sfs_jax.data.check`) uses the same per-pair
check and prints everything.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from sfs_jax.classes import IGNORE
from sfs_jax.data.pairing import Pair
from sfs_jax.data.sources import (
    DatasetError,
    MaskDecoder,
    read_image,
    read_mask,
    value_counts,
)

#: More pairs than this in one split: every header is read, the masks of an even sample only
#: (said on stderr, with the command that reads them all).
FULL_CHECK_LIMIT = 50_000
SAMPLE_ITEMS = 4  # items read per split of a source without files (synthetic scenes)
_LISTED = 20  # problems listed in one pre-flight error
_PNG_END = b"IEND\xaeB`\x82"
_ROTATED = (5, 6, 7, 8)  # EXIF orientations that swap width and height


@dataclass(frozen=True)
class PairResult:
    """What :func:`inspect_pair` found: ``problem`` ('' when fine), the image's ``(h, w)`` and
    the mask's per-value pixel counts (256 entries; ``None`` when the mask was not read)."""

    problem: str
    size: tuple[int, int] | None
    counts: np.ndarray | None


def _ends_cleanly(path: Path, fmt: str) -> bool:
    """True when a PNG ends in IEND or a JPEG in FFD9 (other formats: not known, False)."""
    if fmt not in ("PNG", "JPEG"):
        return False
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        f.seek(max(0, f.tell() - 64))
        tail = f.read().rstrip(b"\x00")
    return tail.endswith(_PNG_END) if fmt == "PNG" else tail.endswith(b"\xff\xd9")


def image_size(path: str | Path) -> tuple[int, int]:
    """``(h, w)`` of an image as training reads it, from its header; a file that cannot be
    decoded in full (unreadable header, truncated data) raises ``DatasetError``."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            w, h = im.size
            fmt = im.format or ""
            rotated = fmt == "JPEG" and im.getexif().get(0x0112) in _ROTATED
    except Exception as e:  # noqa: BLE001 - PIL raises many types for broken files
        raise DatasetError(f"cannot read image {path}: {e}", path) from e
    if not _ends_cleanly(path, fmt):
        try:  # an odd end (trailing bytes, another format): decode it to know
            with Image.open(path) as im:
                im.load()
        except Exception as e:  # noqa: BLE001
            raise DatasetError(f"cannot read image {path}: {e} (truncated or corrupt)",
                               path) from e
        if fmt not in ("PNG", "JPEG"):
            h, w = read_image(path).shape[:2]  # the loader's own decoder decides
            return h, w
    return (w, h) if rotated else (h, w)


def inspect_pair(pair: Pair, decode: MaskDecoder) -> PairResult:
    """The image's header and the whole mask of one pair (see the module doc)."""
    try:
        size = image_size(pair.image)
    except DatasetError as e:
        return PairResult(str(e), None, None)
    try:
        label = decode(read_mask(pair.mask, decode.mask_format), pair.mask)
    except DatasetError as e:
        return PairResult(str(e), size, None)
    if label.shape != size:
        return PairResult(f"size mismatch: image {pair.image} is {size[1]}x{size[0]} but mask "
                          f"{pair.mask} is {label.shape[1]}x{label.shape[0]} (width x height)",
                          size, None)
    return PairResult("", size, value_counts(label))


def inspect_pairs(pairs: Sequence[Pair], decode: MaskDecoder, *,
                  workers: int | None = None) -> list[PairResult]:
    """:func:`inspect_pair` of every pair, in order, on ``workers`` threads (default: one per
    CPU core)."""
    workers = max(1, workers or os.cpu_count() or 1)
    if workers == 1 or len(pairs) < 8:
        return [inspect_pair(p, decode) for p in pairs]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(lambda p: inspect_pair(p, decode), pairs,
                             chunksize=max(1, len(pairs) // (8 * workers))))


def spread(n: int, k: int) -> list[int]:
    """``k`` indices spread evenly over ``range(n)`` (all of them when ``k >= n``)."""
    if k >= n:
        return list(range(n))
    return sorted({round(i * (n - 1) / max(k - 1, 1)) for i in range(k)})


# ---------------------------------------------------------------------------------------------
# The pre-flight of a run


def split_pairs(data_config: Any, split: str) -> tuple[list[Pair], list[str], str, Any]:
    """``(pairs, problems, mask_format, id_map)`` of a folder or CamVid split."""
    from sfs_jax.data import class_table, holdout, split_name
    from sfs_jax.data.pairing import camvid_pairs, folder_pairs
    from sfs_jax.data.sources import camvid_id_map, parse_id_map

    kind, name, root = data_config.source, split_name(data_config, split), data_config.root
    if kind == "camvid":
        pairs, problems = camvid_pairs(root, name)
        return pairs, problems, "index", camvid_id_map()
    if kind == "folder":
        pairs, problems = folder_pairs(
            root, name, image_dir=data_config.image_dir, mask_dir=data_config.mask_dir,
            list_file=data_config.list_file, mask_suffix=data_config.mask_suffix,
            **holdout(data_config))
        id_map = parse_id_map(data_config.id_map, len(class_table(data_config)))
        return pairs, problems, data_config.mask_format, id_map
    raise ValueError(f"data.source must be synthetic|folder|camvid, got '{kind}'")


def _folder_problems(data_config: Any, split: str, limit: int) -> tuple[int, list[str]]:
    """``(pairs, problems)`` of a folder/CamVid split: pairing, every header, every mask."""
    from sfs_jax.data import class_table

    pairs, problems, fmt, id_map = split_pairs(data_config, split)
    if not pairs:
        return 0, problems or [f"split '{split}' has no images"]
    decode = MaskDecoder(class_table(data_config), fmt, id_map)
    total = len(pairs)
    masks = set(spread(len(pairs), limit)) if 0 < limit < len(pairs) else None
    if masks is not None:
        print(f"pre-flight: split '{split}' holds {len(pairs)} pairs, more than {limit}: every "
              f"image header is read but only {len(masks)} masks spread over it; "
              f"'python -m sfs_jax.data check --split {split}' (same config) reads them all",
              file=sys.stderr)
        headers = [p for i, p in enumerate(pairs) if i not in masks]
        problems += _header_problems(headers)
        pairs = [pairs[i] for i in sorted(masks)]
    problems += [r.problem for r in inspect_pairs(pairs, decode) if r.problem]
    return total, problems


def _header_problems(pairs: Sequence[Pair]) -> list[str]:
    def one(pair: Pair) -> str:
        try:
            image_size(pair.image)
            return ""
        except DatasetError as e:
            return str(e)

    with ThreadPoolExecutor(max(1, os.cpu_count() or 1)) as pool:
        return [p for p in pool.map(one, pairs) if p]


def _sampled_problems(data_config: Any, split: str) -> tuple[int | None, list[str]]:
    """A source without files (synthetic scenes): it exists, is non-empty, a few items read."""
    from sfs_jax.data import build_source, class_table

    try:
        source = build_source(data_config, split)
    except (DatasetError, FileNotFoundError, ValueError) as e:
        raise type(e)(f"split '{split}' (needed by this run) cannot be read: {e}") from None
    n = len(source)
    if n == 0:
        return 0, [f"split '{split}' has no images"]
    num_classes = len(class_table(data_config))
    problems = []
    for i in spread(n, SAMPLE_ITEMS):
        item = source[i]
        bad = [int(v) for v in np.unique(np.asarray(item["label"]))
               if v >= num_classes and v != IGNORE]
        if bad:
            problems.append(f"mask of {item.get('name', i)} holds label(s) {bad[:8]} outside "
                            f"the {num_classes} classes of data.classes")
    return (None if getattr(source, "unbounded", False) else n), problems


def preflight(data_config: Any, splits: Sequence[str], *,
              limit: int = FULL_CHECK_LIMIT) -> dict[str, int | None]:
    """Check every split a run reads (every file of folder and CamVid splits, up to ``limit``
    masks per split) and raise one ``DatasetError`` listing the problems of all of them.

    Returns the images per split (``None``: an unbounded stream). A configuration that cannot
    be used (a broken class table or id map) raises ``ValueError`` naming the key.
    """
    from sfs_jax.data import class_table

    class_table(data_config)  # a broken table is one error, not one per split
    sizes: dict[str, int | None] = {}
    problems: list[str] = []
    for split in dict.fromkeys(splits):
        if data_config.source in ("folder", "camvid"):
            sizes[split], found = _folder_problems(data_config, split, limit)
        else:
            sizes[split], found = _sampled_problems(data_config, split)
        problems += [f"split '{split}': {p}" for p in found]
    if problems:
        raise DatasetError(_message(problems, list(sizes)))
    return sizes


def _message(problems: Sequence[str], splits: Sequence[str]) -> str:
    listed = "\n  ".join(problems[:_LISTED])
    more = f"\n  ... and {len(problems) - _LISTED} more" if len(problems) > _LISTED else ""
    names = ",".join(splits)
    return (f"the data this run reads has {len(problems)} problem(s), found before training:"
            f"\n  {listed}{more}\n'python -m sfs_jax.data check --split {names}' with the same "
            f"config lists every problem")
