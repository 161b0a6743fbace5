"""Keep a sweep's finished results where its machine is not: the small files, never checkpoints.

A sweep folder lives on scratch, and scratch goes when the machine goes (a cluster's job ends, a
cloud VM is replaced): every finished run's scores go with it. This copies what the summaries
and intervals read — ``sweep.json`` and each finished run's ``config.json``, ``run.json``,
``eval.json``, ``eval_<split>.json`` and ``metrics.jsonl`` — into a folder you keep (a results
folder under git, say), so that ``python -m sfs_jax.aggregate OUT`` and
``python -m sfs_jax.studies.stats OUT`` work on it exactly as on the sweep folder.

    python -m sfs_jax.studies.archive SWEEP_DIR OUT [--only TEXT]

It adds and never removes: a run already archived stays archived when its sweep folder is gone
or holds less, so OUT can collect the runs of a study that many machines trained in turn. A run
archived before and finished again with other results is refused (one line naming the file),
since two different results under one run name would make its table lie.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sfs_jax import files
from sfs_jax.studies.record import RUN_RECORD, run_state

#: The per-run files worth keeping; checkpoints and TensorBoard logs are left where they are.
RESULT_FILES = ("config.json", RUN_RECORD, "eval.json", "metrics.jsonl")
RESULT_GLOBS = ("eval_*.json",)


class ArchiveError(ValueError):
    """An archived result that a new copy would contradict."""


def result_files(workdir: Path) -> list[Path]:
    """The files of ``workdir`` that :func:`archive` copies (those that exist)."""
    found = [workdir / name for name in RESULT_FILES if (workdir / name).is_file()]
    for pattern in RESULT_GLOBS:
        found += sorted(p for p in workdir.glob(pattern) if p.is_file())
    return found


def _copy_result(src: Path, dst: Path) -> bool:
    """Copy one file; True if it was new or changed. A different ``eval*.json`` is an error."""
    if dst.is_file():
        if dst.read_bytes() == src.read_bytes():
            return False
        if dst.name.startswith("eval"):
            raise ArchiveError(f"{dst}: already archived with other results than {src}; "
                               "move the archived run away if the new one should replace it")
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.copyfile(src, tmp)
    tmp.replace(dst)
    return True


def _merged_record(old: dict[str, Any] | None, new: dict[str, Any], out: Path) -> dict[str, Any]:
    """``sweep.json`` for the archive: the new record's runs, the old record's runs the new one
    lacks, each entry's state read from what the archive holds (done, or not archived)."""
    runs = {r["name"]: dict(r) for r in (old or {}).get("runs", [])}
    runs.update({r["name"]: dict(r) for r in new.get("runs", [])})
    for name, entry in runs.items():
        entry["state"] = "done" if run_state(out / name) == "done" else "not archived"
    return {**(old or {}), **{k: v for k, v in new.items() if k != "runs"},
            "runs": list(runs.values())}


def archive(sweep_dir: str | Path, out: str | Path, only: str = "") -> list[str]:
    """Copy every finished run of ``sweep_dir`` (whose name contains ``only``) into ``out``;
    return the names of the runs whose files were new or changed."""
    sweep_dir, out = Path(sweep_dir), Path(out)
    record = files.read_json(sweep_dir / "sweep.json")
    if record is None:
        raise FileNotFoundError(f"{sweep_dir / 'sweep.json'}: not a sweep folder")
    changed = []
    for entry in record.get("runs", []):
        name = entry["name"]
        workdir = sweep_dir / name
        if only not in name or run_state(workdir) != "done":
            continue
        copied = [_copy_result(src, out / name / src.name) for src in result_files(workdir)]
        if any(copied):
            changed.append(name)
    previous = files.read_json(out / "sweep.json")
    files.write_json_atomic(out / "sweep.json", _merged_record(previous, record, out))
    return changed


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.studies.archive",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("sweep_dir")
    p.add_argument("out", help="the folder to keep the results in")
    p.add_argument("--only", default="", help="archive only the runs whose name contains this")
    args = p.parse_args(argv)
    try:
        changed = archive(args.sweep_dir, args.out, args.only)
    except (ArchiveError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    held = json.loads((Path(args.out) / "sweep.json").read_text())["runs"]
    done = sum(r["state"] == "done" for r in held)
    print(f"archived {len(changed)} new or changed run(s) into {args.out}; it holds {done} "
          f"finished of {len(held)}: " + (", ".join(changed) or "nothing new"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
