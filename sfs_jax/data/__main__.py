"""``python -m sfs_jax.data {check, preview, bench}``.

  check    scan every split (train, val, test; --split X for one), print counts, sizes, pixel
           shares and every problem, one line each (exit 1 on problems)
  preview  draw a few synthetic scenes next to their colour-coded labels
  bench    loader throughput (images/s) with the training augmentation per worker count

Config: ``--config configs/X.py`` (default: ``base_config()``) and ``--config.data.x=y`` overrides.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sfs_jax import cli, files


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.replace("x", ",").split(",") if v.strip())


def preview(out: str | Path, num: int = 6, size: Sequence[int] = (192, 256), seed: int = 0,
            split: str = "train", cols: int = 2) -> Path:
    """Save a grid of synthetic scenes, each beside its colour-coded label, with a legend."""
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Patch

    from sfs_jax import viz  # chooses the Agg backend
    from sfs_jax.classes import SFS_CLASSES
    from sfs_jax.data.synthetic import render_scene

    rows = int(np.ceil(num / cols))
    h, w = int(size[0]), int(size[1])
    fig, axes = plt.subplots(rows, 2 * cols, squeeze=False,
                             figsize=(2 * cols * 3.2, rows * (3.2 * h / w + 0.4) + 1.0))
    for ax in axes.ravel():
        ax.axis("off")
    for i in range(num):
        scene = render_scene(seed, i, (h, w), split)
        r, c = divmod(i, cols)
        colors = SFS_CLASSES.colors[np.minimum(scene["label"], len(SFS_CLASSES) - 1)]
        axes[r, 2 * c].imshow(scene["image"])
        axes[r, 2 * c].set_title(f"{scene['name']} ({scene['layout']})", fontsize=8)
        axes[r, 2 * c + 1].imshow(colors)
        axes[r, 2 * c + 1].set_title("labels", fontsize=8)
    handles = [Patch(facecolor=np.array(c.color) / 255, edgecolor="0.5", label=f"{c.id} {c.name}")
               for c in SFS_CLASSES.classes]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.9 / (rows * (3.2 * h / w + 0.4) + 1.0), 1, 1))
    return viz.save_figure(fig, out, dpi=110, layout=False)


# The config keys ``check`` reads, listed by ``check --help`` with the values in effect.
CHECK_KEYS = ("data.source", "data.root", "data.classes", "data.image_dir", "data.mask_dir",
              "data.mask_suffix", "data.list_file", "data.val_list", "data.mask_format",
              "data.id_map", "data.train_split", "data.val_split", "data.test_split",
              "eval.split")


def schema_comments() -> dict[str, str]:
    """``{'data.root': 'folder datasets and CamVid', …}``: the inline comments of
    ``config.base_config()``, the one place the keys are described."""
    import inspect
    import re

    from sfs_jax import config as config_lib

    out = {}
    for line in inspect.getsource(config_lib.base_config).splitlines():
        m = re.match(r"\s*c\.([\w.]+) = .*?\s+#\s*(.+)$", line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def config_flags_help(config: Any, keys: Sequence[str] = CHECK_KEYS) -> str:
    """The ``--config.KEY=VALUE`` flags of ``keys``: value in effect and what the key means."""
    comments = schema_comments()
    lines = ["config flags (anywhere on the line; shown with the values in effect; any key of",
             "sfs_jax/config.py works):",
             f"  {'--config FILE':<36s} a config file (default: the schema's defaults)"]
    for key in keys:
        group, name = key.split(".")
        value = config[group][name]
        flag = f"--config.{key}={value!r}" if isinstance(value, str) else \
            f"--config.{key}={value}"
        note = comments.get(key, "")
        lines.append(f"  {flag:<36s} {note}".rstrip())
    return "\n".join(lines)


def check(config: Any, split: str, limit: int = 0) -> int:
    """``check``: every split (or the listed ones); any error is one line, never a traceback."""
    from sfs_jax.data.check import check_splits

    splits = (["train", "val", "test"] if split == "all"
              else [s.strip() for s in split.split(",") if s.strip()])
    required = {"train", "val", str(config.eval.split)}  # what training reads
    try:
        text, problems = check_splits(config.data, splits, required, limit=limit)
    except (ValueError, KeyError, FileNotFoundError) as e:  # a bad class table, id map, source
        print(f"error: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    print(text)
    return 1 if problems else 0


@files.one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        config, _, rest = cli.parse_config_args(argv)
    except ValueError as e:  # cli.ConfigArgError: one line naming the file or key
        print(f"error: {e}", file=sys.stderr)
        return 2
    parser = argparse.ArgumentParser(prog="python -m sfs_jax.data", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in ("check", "bench", "preview"):
        p = sub.add_parser(name, formatter_class=argparse.RawDescriptionHelpFormatter,
                           epilog=config_flags_help(config) if name == "check" else None)
        if name == "check":
            p.add_argument("--split", default="all",
                           help="train | val | test | a list 'train,val' | all (default)")
            p.add_argument("--limit", type=int, default=0,
                           help="scan only the first N items of each split (default 0: all)")
        elif name == "bench":
            p.add_argument("--workers", default="0,1,2", help="comma-separated worker counts")
            p.add_argument("--steps", type=int, default=10)
            p.add_argument("--warmup", type=int, default=2)
            p.add_argument("--no-plain", action="store_true", help="skip the plain-loop row")
        else:
            p.add_argument("--out", default="docs/synthetic_scenes.png")
            p.add_argument("--num", type=int, default=6)
            p.add_argument("--size", default="192,256", help="h,w")
            p.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(rest)
    if args.command == "check":
        return check(config, args.split, args.limit)
    if args.command == "preview":
        path = preview(args.out, args.num, _ints(args.size), args.seed)
        print(f"wrote {path}")
        return 0
    from sfs_jax.benchmarks.data_loader import run

    rows = run(config.data, _ints(args.workers), args.steps, args.warmup,
               plain=not args.no_plain)
    for row in rows:
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
