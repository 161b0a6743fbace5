"""Scan a dataset split and report everything wrong with it, each problem naming its file.

Unlike a source, which stops at the first bad item, the scan collects every problem: missing or
unpaired files, unreadable images or masks, image/mask size mismatches, colours or ids outside
the class table. It also counts images, image sizes and the pixel share of every class.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sfs_jax.classes import IGNORE, ClassTable
from sfs_jax.data.sources import DatasetError, FolderSource, camvid_pairs, folder_pairs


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


def scan(data_config: Any, split: str, limit: int = 0) -> Report:
    """Read every item of ``split`` (the first ``limit`` when > 0) and collect the problems."""
    from sfs_jax.data import build_source, class_table, split_name
    from sfs_jax.data.sources import camvid_id_map, parse_id_map

    kind = data_config.source
    table = class_table(data_config)
    report = Report(kind, split, table, pixels=np.zeros(len(table) + 1, np.int64))
    if kind == "synthetic":
        source = build_source(data_config, split)
    else:
        name, root = split_name(data_config, split), data_config.root
        try:
            if kind == "camvid":
                pairs, problems = camvid_pairs(root, name)
                id_map, fmt = camvid_id_map(), "index"
            elif kind == "folder":
                pairs, problems = folder_pairs(
                    root, name, image_dir=data_config.image_dir,
                    mask_dir=data_config.mask_dir,
                    list_file=data_config.list_file)
                fmt = data_config.mask_format
                id_map = parse_id_map(data_config.id_map, len(table))
            else:
                raise ValueError(f"data.source must be synthetic|folder|camvid, got '{kind}'")
        except ValueError as e:
            report.problems.append(str(e))
            return report
        report.problems += problems
        if not pairs:
            return report
        source = FolderSource(pairs, table, mask_format=fmt, id_map=id_map,
                              name=f"{kind}/{name}")
    n = len(source) if limit <= 0 else min(limit, len(source))
    for i in range(n):
        try:
            item = source[i]
        except DatasetError as e:
            report.problems.append(str(e))
            continue
        report.num_items += 1
        report.sizes[item["image"].shape[:2]] += 1
        counts = np.bincount(item["label"].ravel(), minlength=256)
        report.pixels[: len(table)] += counts[: len(table)]
        report.pixels[-1] += counts[IGNORE]
    return report
