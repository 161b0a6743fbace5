"""A sweep's state on disk: each run's state from its workdir, and ``sweep.json``."""

from __future__ import annotations

import datetime
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import ml_collections

from sfs_jax import files
from sfs_jax import run as run_lib
from sfs_jax.studies.spec import RunSpec, Sweep, SweepError


def now() -> str:
    return datetime.datetime.now().isoformat(timespec="seconds")


def config_diff(workdir: Path, config: ml_collections.ConfigDict) -> list[str]:
    """Where ``workdir/config.json`` and ``config`` are different experiments (the run layer's
    rule, shared with resume); a finished run may not be extended (its eval.json is for its own
    budget), an unfinished one may."""
    try:
        old = run_lib.read_config_json(workdir)
    except ValueError as e:
        raise SweepError(str(e)) from None
    finished = (workdir / "eval.json").is_file()
    return [] if old is None else run_lib.experiment_diff(old, config, allow_longer=not finished)


def run_state(workdir: Path) -> str:
    """``done`` (eval.json), ``failed`` (error.json), ``partial`` (started) or ``pending``."""
    if (workdir / "eval.json").is_file():
        return "done"
    if (workdir / "error.json").is_file():
        return "failed"
    return "partial" if workdir.exists() else "pending"


class SweepRecord:
    """``sweep.json``: the sweep's description and one entry per run, rewritten atomically."""

    def __init__(self, path: Path, sweep: Sweep, runs: Sequence[RunSpec], base: str,
                 set_overrides: Mapping[str, Any]):
        self.path = path
        old = {}
        if path.is_file():
            try:
                old = {r["name"]: r for r in json.loads(path.read_text()).get("runs", [])}
            except (ValueError, KeyError, TypeError):
                old = {}
        self.data = {
            "name": sweep.name, "description": sweep.description, "sweep_file": sweep.source,
            "base": base, "fixed": sweep.fixed, "set": dict(set_overrides),
            "seed_key": sweep.seed_key, "seeds": list(sweep.seeds or []),
            "group_by": list(sweep.group_by) if sweep.group_by is not None else None,
            "display": {k: [[v, t] for v, t in d.items()] for k, d in sweep.display.items()},
            "runs": [],
        }
        for run in runs:
            entry = {"name": run.name, "group": run.group, "label": run.label,
                     "varied": run.varied, "seed": run.seed, "overrides": run.overrides,
                     "state": run_state(path.parent / run.name)}
            prev = old.get(run.name, {})
            for key in ("started", "finished", "seconds", "error"):
                if key in prev and entry["state"] != "pending":
                    entry[key] = prev[key]
            if entry["state"] == "done":
                entry.pop("error", None)
            self.data["runs"].append(entry)
        self._by_name = {r["name"]: r for r in self.data["runs"]}

    def update(self, name: str, **fields: Any) -> None:
        entry = self._by_name[name]
        for key, value in fields.items():
            if value is None:
                entry.pop(key, None)
            else:
                entry[key] = value
        self.save()

    def save(self) -> None:
        files.write_json_atomic(self.path, self.data)
