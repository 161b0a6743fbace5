"""``python -m sfs_jax.models --summary``: parameters and FLOPs with and without DCRM.

Prints a table, then one JSON line (``{"height", "width", "num_classes", "models": [...]}``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from sfs_jax.models import MODELS
from sfs_jax.models.summary import format_table, summarize


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sfs_jax.models", description=__doc__)
    parser.add_argument("--summary", action="store_true", help="print the size/cost summary")
    parser.add_argument("--models", default="bisenet,swiftnet",
                        help=f"comma-separated registry names (known: {', '.join(sorted(MODELS))})")
    parser.add_argument("--height", type=int, default=640)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--num-classes", type=int, default=11)
    parser.add_argument("--placement", choices=("output", "head"), default="output",
                        help="where DCRM sits in the refined model (default: output, the paper)")
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    args = parser.parse_args(argv)
    if not args.summary:
        parser.print_help()
        return 2
    names = [n.strip() for n in args.models.split(",") if n.strip()]
    unknown = [n for n in names if n not in MODELS]
    if unknown:
        parser.error(f"unknown model(s) {unknown} (known: {', '.join(sorted(MODELS))})")
    rows = []
    for name in names:
        rows.append(summarize(name, args.num_classes, args.height, args.width,
                              dcrm={"enabled": True, "placement": args.placement},
                              dtype=args.dtype))
        print(f"[{name}] done", file=sys.stderr, flush=True)
    print(f"{args.height}x{args.width}, {args.num_classes} classes, batch 1, eval mode, "
          f"{args.dtype}, DCRM at '{args.placement}'")
    print(format_table(rows))
    print(json.dumps({"height": args.height, "width": args.width,
                      "num_classes": args.num_classes, "dtype": args.dtype, "models": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
