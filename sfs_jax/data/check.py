"""Scan a dataset split and report everything wrong with it, each problem naming its file.

Unlike a source, which stops at the first bad item, the scan collects every problem: missing or
unpaired files, unreadable images or masks, image/mask size mismatches, colours or ids outside
the class table. It also counts images, image sizes and the pixel share of every class.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sfs_jax.classes import IGNORE, ClassTable
from sfs_jax.data.sources import DatasetError, MaskDecoder, check_root
from sfs_jax.data.verify import inspect_pairs, split_pairs


@dataclass
class Report:
    source: str
    split: str
    table: ClassTable
    num_items: int = 0
    sizes: Counter = field(default_factory=Counter)  # (h, w) -> count
    pixels: np.ndarray | None = None  # per class id, IGNORE last
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def format(self) -> str:
        lines = [f"dataset: {self.source}, split '{self.split}', class table "
                 f"'{self.table.name}' ({len(self.table)} classes)",
                 f"items: {self.num_items} readable"]
        if self.sizes:
            sizes = ", ".join(f"{w}x{h}: {n}" for (h, w), n in self.sizes.most_common())
            lines.append(f"image sizes (w x h): {sizes}")
        if self.pixels is not None and self.pixels.sum():
            total = self.pixels.sum()
            lines.append("pixel share per class:")
            names = [*self.table.names, f"(ignore {IGNORE})"]
            for name, count in zip(names, self.pixels, strict=True):
                lines.append(f"  {name:<28s} {100 * count / total:7.3f} %")
        if self.problems:
            lines.append(f"PROBLEMS ({len(self.problems)}):")
            lines += [f"  {p}" for p in self.problems]
        else:
            lines.append("no problems found")
        return "\n".join(lines)


def split_missing(data_config: Any, split: str) -> str:
    """Why a folder/CamVid split is absent as a whole (no split folder or list file), else ''."""
    from sfs_jax.data import holdout, split_name

    root, name = Path(str(data_config.root)), split_name(data_config, split)
    if data_config.source not in ("folder", "camvid") or not str(data_config.root).strip() \
            or not root.is_dir():
        return ""
    if data_config.source == "camvid":
        path = root / f"{name}.txt"
    elif holdout(data_config)["val_list"] and split in ("train", "val"):
        path = root / data_config.image_dir  # both come from one folder, see folder_pairs
    elif data_config.list_file:
        path = Path(data_config.list_file.replace("{split}", name))
        path = root / path if not path.is_absolute() and (root / path).is_file() else path
    else:
        path = root / data_config.image_dir / name
    if path.exists():
        return ""
    held = sorted(p.name for p in root.iterdir() if p.is_dir())[:8]
    return f"no {path}; {root} holds the folders {held or 'none'}"


def scan(data_config: Any, split: str, limit: int = 0) -> Report:
    """Read every item of ``split`` (the first ``limit`` when > 0) and collect the problems.

    Folder and CamVid splits go through :func:`sfs_jax.data.verify.inspect_pairs` (every image's
    header and end, every mask in full, on a thread pool): the pre-flight's own check.
    """
    from sfs_jax.data import build_source, class_table

    kind = data_config.source
    table = class_table(data_config)
    report = Report(kind, split, table, pixels=np.zeros(len(table) + 1, np.int64))
    if kind in ("folder", "camvid"):
        try:
            pairs, problems, fmt, id_map = split_pairs(data_config, split)
        except ValueError as e:
            report.problems.append(str(e))
            return report
        report.problems += problems
        decode = MaskDecoder(table, fmt, id_map)
        for r in inspect_pairs(pairs[:limit] if limit > 0 else pairs, decode):
            _add(report, r.problem, r.size, r.counts)
        return report
    source = build_source(data_config, split)  # sources that read no files (synthetic scenes)
    # An unbounded source (the synthetic stream) is sampled: its first 64 items unless told.
    total = len(source) if not getattr(source, "unbounded", False) else (limit or 64)
    for i in range(total if limit <= 0 else min(limit, total)):
        try:
            item = source[i]
        except DatasetError as e:
            _add(report, str(e), None, None)
            continue
        _add(report, "", item["image"].shape[:2], np.bincount(item["label"].ravel(),
                                                                minlength=256))
    return report


def _add(report: Report, problem: str, size: Any, counts: np.ndarray | None) -> None:
    """One item's findings into ``report``."""
    if problem:
        report.problems.append(problem)
        return
    report.num_items += 1
    report.sizes[tuple(size)] += 1
    n = len(report.table)
    report.pixels[:n] += counts[:n]
    report.pixels[-1] += counts[IGNORE]


def check_splits(data_config: Any, splits: Sequence[str], required: Sequence[str],
                 limit: int = 0) -> tuple[str, int]:
    """Scan every split; an absent split outside ``required`` is one note, not a problem.

    Returns the text to print and the number of problems.
    """
    if data_config.source in ("folder", "camvid"):
        root_problems = check_root(data_config.root)
        if root_problems:  # one line, not one per split
            return f"PROBLEMS (1):\n  {root_problems[0]}", 1
    blocks, total, checked = [], 0, []
    for split in splits:
        missing = split_missing(data_config, split)
        if missing and split not in required:
            blocks.append(f"split '{split}': not present ({missing}); skipped, it is needed only "
                          f"as eval.split or with 'evaluate --split {split}'")
            continue
        if missing:
            blocks.append(f"split '{split}': PROBLEM: not present ({missing}), but training "
                          f"reads it (train, validation on val, the final eval.split): add "
                          f"it, or point data.{split}_split / eval.split at a split you have")
            total += 1
            checked.append(split)
            continue
        report = scan(data_config, split, limit=limit)
        blocks.append(report.format())
        total += len(report.problems)
        checked.append(split)
    names = ", ".join(checked)
    blocks.append(f"{total} problem(s) in splits {names}" if total
                  else f"no problems found in splits {names}")
    return "\n\n".join(blocks), total
