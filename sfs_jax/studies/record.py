"""A sweep's state on disk: each run's state from its workdir, and ``sweep.json``."""

from __future__ import annotations

import datetime
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import ml_collections

import sfs_jax
from sfs_jax import files
from sfs_jax import run as run_lib
from sfs_jax.studies import claim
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
    """``done`` (eval.json), ``failed`` (error.json), ``running`` (another worker holds its claim),
    ``partial`` (started) or ``pending``."""
    if (workdir / "eval.json").is_file():
        return "done"
    if (workdir / "error.json").is_file():
        return "failed"
    if claim.held_elsewhere(workdir):
        return "running"
    return "partial" if workdir.exists() else "pending"


def code_version(root: Path | None = None) -> dict[str, Any]:
    """The code a run trains on: the package version and, where the package is a git checkout,
    its commit and whether tracked files differ from it (``modified``). Rows of a seed pair are
    compared only on the same code, and a partner trained later must know which commit to check
    out; an installed package (no checkout, or no ``git``) records its version alone."""
    root = Path(sfs_jax.__file__).resolve().parents[1] if root is None else Path(root)
    version: dict[str, Any] = {"version": sfs_jax.__version__}

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                              timeout=30, check=True).stdout.strip()

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != root.resolve():
            return version  # the package sits inside some other repository
        version["commit"] = git("rev-parse", "HEAD")
        version["modified"] = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        pass
    return version


def with_code(previous: Sequence[Mapping[str, Any]] | None,
              current: Mapping[str, Any]) -> list[dict[str, Any]]:
    """A run's ``code`` record: every distinct code version it trained on, in order of the
    starts (a run resumed on other code lists both, so a mixed run is visible as one)."""
    codes = [dict(c) for c in previous or []]
    if not codes or codes[-1] != dict(current):
        codes.append(dict(current))
    return codes


RUN_RECORD = "run.json"
RECORD_KEYS = ("state", "started", "finished", "seconds", "error", "code")


class SweepRecord:
    """``sweep.json``: the sweep's description and one entry per run.

    Each run's own record (state, times, error) lives in ``RUN_WORKDIR/run.json``, written only by
    the worker holding the run's claim; ``sweep.json`` is the merged view, rebuilt from every
    run's files under a lock and replaced atomically, so several workers sharing a sweep folder
    never drop each other's updates."""

    def __init__(self, path: Path, sweep: Sweep, runs: Sequence[RunSpec], base: str,
                 set_overrides: Mapping[str, Any]):
        self.path = path
        self.data = {
            "name": sweep.name, "description": sweep.description, "sweep_file": sweep.source,
            "base": base, "fixed": sweep.fixed, "set": dict(set_overrides),
            "seed_key": sweep.seed_key, "seeds": list(sweep.seeds or []),
            "group_by": list(sweep.group_by) if sweep.group_by is not None else None,
            "display": {k: [[v, t] for v, t in d.items()] for k, d in sweep.display.items()},
            "runs": [{"name": run.name, "group": run.group, "label": run.label,
                      "varied": run.varied, "seed": run.seed, "overrides": run.overrides}
                     for run in runs],
        }
        self._by_name = {r["name"]: r for r in self.data["runs"]}
        self._mine: dict[str, dict[str, Any]] = {}

    def state(self, name: str) -> str:
        return self._by_name[name].get("state", "pending")

    def _own(self, name: str) -> dict[str, Any]:
        """This worker's record of run ``name``, read from its run.json the first time."""
        if name not in self._mine:
            self._mine[name] = dict(files.read_json(self.path.parent / name / RUN_RECORD) or {})
        return self._mine[name]

    def start(self, name: str) -> None:
        """Record run ``name`` as running from now, with the code it starts on (the checkout as it
        is now) added to the versions it trained on."""
        self.update(name, state="running", started=now(), error=None, finished=None,
                    code=with_code(self._own(name).get("code"), code_version()))

    def update(self, name: str, **fields: Any) -> None:
        """Change this worker's record of run ``name`` (``None`` removes a field), then save."""
        mine = self._own(name)
        for key, value in fields.items():
            if value is None:
                mine.pop(key, None)
            else:
                mine[key] = value
        files.write_json_atomic(self.path.parent / name / RUN_RECORD, mine)
        self.save()

    def save(self) -> None:
        with claim.locked_file(self.path):
            for entry in self.data["runs"]:
                self._refresh(entry)
            files.write_json_atomic(self.path, self.data)

    def _refresh(self, entry: dict[str, Any]) -> None:
        run_dir = self.path.parent / entry["name"]
        own = files.read_json(run_dir / RUN_RECORD) if (run_dir / RUN_RECORD).is_file() else {}
        state = run_state(run_dir)
        for key in RECORD_KEYS:
            entry.pop(key, None)
        if state != "pending":
            entry.update({k: own[k] for k in RECORD_KEYS if k in (own or {})})
        # The files are the truth for finished, failed and claimed runs; the record keeps
        # 'interrupted' and this worker's 'running' of a partial run.
        if state in ("done", "failed", "running", "pending") or "state" not in entry:
            entry["state"] = state
        if state == "done":
            entry.pop("error", None)
