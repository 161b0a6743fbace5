"""Keep a sweep's finished results where its machine is not: the small files, never checkpoints.

A sweep folder lives on scratch, and scratch goes when the machine goes (a cluster's job ends, a
cloud VM is replaced): every finished run's scores go with it. This copies what the summaries
and intervals read — ``sweep.json`` and each finished run's ``config.json``, ``run.json``,
``eval.json``, ``eval_<split>.json`` and ``metrics.jsonl`` — into a folder you keep (a results
folder under git, say), so that ``python -m sfs_jax.aggregate OUT`` and
``python -m sfs_jax.studies.stats OUT`` work on it exactly as on the sweep folder.

    python -m sfs_jax.studies.archive SWEEP_DIR OUT [--only TEXT]

It adds and never removes: a run already archived stays archived when its sweep folder is gone
or holds less, so OUT can collect the runs of a study that many machines trained in turn (a sweep
given ``--archive OUT`` does not retrain a run OUT holds, see :func:`archived_runs`). A run whose
archived evaluation or experiment differs from the new copy's is refused whole, before any of its
files is written (one line naming the file), since two results under one run name would make its
table lie. Several workers may archive into one folder at once: the copy holds a lock on
``OUT/sweep.json`` and writes every file through a temporary file and a rename.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

from sfs_jax import config as config_lib
from sfs_jax import files
from sfs_jax import run as run_lib
from sfs_jax.studies import claim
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


def archived_runs(out: str | Path) -> set[str]:
    """The run names ``out`` holds a finished result for (its ``eval.json``)."""
    out = Path(out)
    record = files.read_json(out / "sweep.json") or {}
    return {r["name"] for r in record.get("runs", []) if run_state(out / r["name"]) == "done"}


def _conflict(src: Path, dst: Path, old: str, text: str) -> str | None:
    """Why ``src`` (content ``text``) may not replace the archived ``dst`` (content ``old``);
    None: it may."""
    if dst.name.startswith("eval"):
        return f"{dst}: already archived with other results than {src}"
    if dst.name == "config.json":
        try:
            diff = run_lib.experiment_diff(json.loads(old),
                                           config_lib.from_json(text), allow_longer=False)
        except (KeyError, ValueError) as e:  # not this schema's config: compare as text only
            diff = [f"cannot compare: {e}"]
        if diff:
            return f"{dst}: archived for another experiment than {src} ({'; '.join(diff)})"
    return None


def _copy_run(workdir: Path, dst_dir: Path) -> bool:
    """Copy one finished run's result files, or none of them; True if any was new or changed."""
    pending, problems = [], []  # files new or changed here; archived files they would contradict
    for src in result_files(workdir):
        dst, text = dst_dir / src.name, src.read_text()
        old = dst.read_text() if dst.is_file() else None
        if old != text:
            pending.append((dst, text))
            if old is not None and (problem := _conflict(src, dst, old, text)):
                problems.append(problem)
    if problems:
        raise ArchiveError("; ".join(problems) + " — move the archived run away if the new one "
                           "should replace it")
    for dst, text in pending:
        files.write_text_atomic(dst, text)
    return bool(pending)


def _merged_record(old: dict[str, Any] | None, new: dict[str, Any], out: Path,
                   finished: Collection[str]) -> dict[str, Any]:
    """``sweep.json`` for the archive: each run's entry from the sweep that finished it (the new
    record for the runs in ``finished``, else the old record's, so that a run archived from
    another machine keeps its start, end and seconds), each state read from what the archive
    holds (done, or not archived)."""
    runs = {r["name"]: dict(r) for r in (old or {}).get("runs", [])}
    for entry in new.get("runs", []):
        if entry["name"] in finished or entry["name"] not in runs:
            runs[entry["name"]] = dict(entry)
    for name, entry in runs.items():
        entry["state"] = "done" if run_state(out / name) == "done" else "not archived"
    return {**(old or {}), **{k: v for k, v in new.items() if k != "runs"},
            "runs": list(runs.values())}


def archive(sweep_dir: str | Path, out: str | Path, only: str = "",
            names: Collection[str] | None = None) -> list[str]:
    """Copy every finished run of ``sweep_dir`` whose name contains ``only`` (and is one of
    ``names``, when given) into ``out``; return the names of the runs new or changed there."""
    sweep_dir, out = Path(sweep_dir), Path(out)
    if sweep_dir.resolve() == out.resolve():
        raise ArchiveError(f"{out}: the archive must be another folder than the sweep's")
    record = files.read_json(sweep_dir / "sweep.json")
    if record is None:
        raise FileNotFoundError(f"{sweep_dir / 'sweep.json'}: not a sweep folder")
    changed, finished = [], set()
    with claim.locked_file(out / "sweep.json"):
        for entry in record.get("runs", []):
            name = entry["name"]
            if only not in name or (names is not None and name not in names):
                continue
            if run_state(sweep_dir / name) == "done":
                finished.add(name)
                if _copy_run(sweep_dir / name, out / name):
                    changed.append(name)
        previous = files.read_json(out / "sweep.json")
        files.write_json_atomic(out / "sweep.json",
                                _merged_record(previous, record, out, finished))
    return changed


@files.one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.studies.archive",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("sweep_dir")
    p.add_argument("out", help="the folder to keep the results in")
    p.add_argument("--only", default="", help="archive only the runs whose name contains this")
    args = p.parse_args(argv)
    try:
        changed = archive(args.sweep_dir, args.out, args.only)
    except (ArchiveError, FileNotFoundError, json.JSONDecodeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    held = json.loads((Path(args.out) / "sweep.json").read_text())["runs"]
    done = sum(r["state"] == "done" for r in held)
    print(f"archived {len(changed)} new or changed run(s) into {args.out}; it holds {done} "
          f"finished of {len(held)}: " + (", ".join(changed) or "nothing new"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
