"""Sweeps: ``python -m sfs_jax.sweep experiments/NAME.py [--workdir DIR] [--set key=value …]``.

A sweep file defines ``get_sweep()`` returning plain data (a dict, or a dataclass with the same
fields; experiments/README.md documents the format)::

    {"name": "table1_dcrm",
     "base": "configs/sfs_paper.py",                  # or a ConfigDict
     "fixed": {"train.steps": 50_000},                # overrides shared by every run
     "grid": {"model.name": ["bisenet", "swiftnet"],  # a product (a list of them: several)
              "model.dcrm.enabled": [False, True]},
     "one_at_a_time": {"centre": {...}, "vary": {key: [values]}},
     "runs": [{...}, ...] or {"label": {...}, ...},   # explicit override dicts
     "seeds": [0, 1, 2, 3, 4],                        # crossed with every run; averaged later
     "group_by": ["model.name", "model.dcrm.enabled"],  # the keys that make a table row
     "display": {"model.dcrm.enabled": {False: "vanilla", True: "DCRM"}}}

Everything is expanded into a list of runs up front, each run's config is built and checked (an
unknown key stops the sweep before anything trains), then the runs execute one after the other.
Every run has its own workdir ``SWEEP_DIR/<varied overrides>/seed=<s>``; ``SWEEP_DIR/sweep.json``
records the runs and their states. A run whose workdir holds ``eval.json`` is done and skipped; any
other run is (re)started and ``train.run`` resumes it from its checkpoint, so a killed sweep picks
up where it stopped. A failing run is recorded (``error.json`` + ``sweep.json``) and the sweep goes
on; the exit status is non-zero if any run failed. The sweep ends with :mod:`sfs_jax.aggregate`.

Runs execute in this process by default: starting JAX and compiling costs seconds per process,
which dominates reduced-budget sweeps, and an exception comes back with its full traceback.
``--subprocess`` runs each in a fresh ``python -m sfs_jax.train`` instead, which isolates device
memory and hard crashes (segfault, OOM kill) from the sweep; prefer it for long accelerator sweeps.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import gc
import itertools
import json
import os
import re
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import ml_collections

from sfs_jax import config as config_lib
from sfs_jax import files
from sfs_jax.config import flatten

RunFn = Callable[[ml_collections.ConfigDict, Path], Any]

REPO_ROOT = Path(__file__).resolve().parents[1]
SWEEP_KEYS = ("name", "description", "base", "fixed", "grid", "one_at_a_time", "runs", "seeds",
              "seed_key", "group_by", "display")
# Keys a finished or resumed run may change without being a different experiment.
NEUTRAL_KEYS = ("data.root", "data.num_workers", "data.prefetch", "train.progress")
# Last key components too generic to name a run alone ("enabled" of what? "name" of what?).
GENERIC_COMPONENTS = frozenset({"enabled", "name"})
MAX_NAME = 120
_UNSAFE = re.compile(r"[^A-Za-z0-9._=,+\-]")


class SweepError(ValueError):
    """A sweep file or its expansion is invalid (the message names the file, run or key)."""


# ----------------------------------------------------------------------------- building grids


def product(grid: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """All combinations of ``{key: [values]}``, in row-major order of the keys as written."""
    for key, values in grid.items():
        if isinstance(values, str | bytes) or not isinstance(values, Sequence):
            raise SweepError(f"grid key '{key}' must map to a list of values, got {values!r}")
        if not values:
            raise SweepError(f"grid key '{key}' has no values")
    keys = list(grid)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*grid.values())]


def one_at_a_time(centre: Mapping[str, Any], vary: Mapping[str, Sequence[Any]]
                  ) -> list[dict[str, Any]]:
    """The centre, then each key of ``vary`` moved through its values with the others at the centre.

    A value equal to the centre's is not repeated, so ``lr ∈ {0.1, 0.01, 0.001}`` around 0.01 adds
    two runs. Every run sets every key of the centre, which keeps run names and groups uniform.
    """
    missing = [k for k in vary if k not in centre]
    if missing:
        raise SweepError(f"one_at_a_time: vary key(s) {missing} have no centre value")
    out = [dict(centre)]
    for key, values in vary.items():
        for value in values:
            run = {**centre, key: value}
            if run not in out:
                out.append(run)
    return out


def _unique(runs: Iterable[tuple[str | None, dict]]) -> list[tuple[str | None, dict]]:
    out: list[tuple[str | None, dict]] = []
    for label, overrides in runs:
        if not any(overrides == o and label == lab for lab, o in out):
            out.append((label, overrides))
    return out


# ----------------------------------------------------------------------------- the sweep itself


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A sweep file, normalised: the base, the run entries (label, overrides) and the seeds."""

    name: str
    base: str | ml_collections.ConfigDict
    fixed: dict[str, Any]
    entries: tuple[tuple[str | None, dict[str, Any]], ...]
    seeds: tuple[int, ...] | None
    seed_key: str = "seed"
    group_by: tuple[str, ...] | None = None
    display: dict[str, dict[Any, str]] = dataclasses.field(default_factory=dict)
    description: str = ""
    source: str = "<dict>"


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: its workdir name, the overrides that make it, its row of the table."""

    name: str  # relative workdir, e.g. "model.name=bisenet,dcrm.enabled=True/seed=0"
    group: str  # the name without the seed part
    label: str | None  # the entry's label, if the sweep file gave one
    varied: dict[str, Any]  # the entry's overrides (what distinguishes it)
    seed: int | None
    overrides: dict[str, Any]  # all applied to the base, in order: fixed, varied, seed, --set


def sweep_from_dict(spec: Any, source: str = "<dict>") -> Sweep:
    """Normalise the value of ``get_sweep()`` (a mapping or a dataclass) into a :class:`Sweep`."""
    if isinstance(spec, Sweep):
        return spec
    if dataclasses.is_dataclass(spec) and not isinstance(spec, type):
        spec = {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)}
    if not isinstance(spec, Mapping):
        raise SweepError(f"{source}: get_sweep() must return a dict or a dataclass, got {spec!r}")
    unknown = sorted(set(spec) - set(SWEEP_KEYS))
    if unknown:
        raise SweepError(f"{source}: unknown sweep key(s) {unknown} (known: {list(SWEEP_KEYS)})")
    if "base" not in spec:
        raise SweepError(f"{source}: the sweep has no 'base' (a configs/*.py path or a ConfigDict)")
    entries: list[tuple[str | None, dict]] = []
    runs = spec.get("runs") or []
    if isinstance(runs, Mapping):
        entries += [(str(label), dict(o)) for label, o in runs.items()]
    else:
        entries += [(None, dict(o)) for o in runs]
    grids = spec.get("grid") or []
    for grid in [grids] if isinstance(grids, Mapping) else grids:
        entries += [(None, o) for o in product(grid)]
    oat = spec.get("one_at_a_time")
    if oat:
        if set(oat) != {"centre", "vary"}:
            raise SweepError(f"{source}: one_at_a_time needs exactly 'centre' and 'vary'")
        entries += [(None, o) for o in one_at_a_time(oat["centre"], oat["vary"])]
    if not entries:
        entries = [(None, {})]
    seeds = spec.get("seeds")
    if seeds is not None:
        seeds = tuple(int(s) for s in seeds)
        if len(set(seeds)) != len(seeds):
            raise SweepError(f"{source}: repeated seeds in {list(seeds)}")
    group_by = spec.get("group_by")
    if isinstance(group_by, str):
        group_by = [group_by]
    display = {k: dict(v) for k, v in (spec.get("display") or {}).items()}
    name = spec.get("name") or (Path(source).stem if source != "<dict>" else "sweep")
    return Sweep(name=str(name), base=spec["base"], fixed=dict(spec.get("fixed") or {}),
                 entries=tuple(_unique(entries)), seeds=seeds,
                 seed_key=str(spec.get("seed_key", "seed")),
                 group_by=tuple(group_by) if group_by is not None else None, display=display,
                 description=str(spec.get("description", "")), source=source)


def load_sweep(path: str | Path) -> Sweep:
    """Import a sweep file and normalise its ``get_sweep()``."""
    try:
        value = config_lib.call_python_file(path, "get_sweep", "sweep")
    except ValueError as e:
        raise SweepError(str(e)) from e
    return sweep_from_dict(value, source=str(path))


def resolve_path(path: str | Path, source: str = "") -> Path:
    """A relative config path is looked up in the current folder, then in the repository root."""
    path = Path(path)
    candidates = [path] if path.is_absolute() else [Path.cwd() / path, REPO_ROOT / path]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    where = " or ".join(str(c) for c in candidates)
    prefix = f"{source}: " if source else ""
    raise FileNotFoundError(f"{prefix}base config {path} not found ({where})")


def base_config_of(sweep: Sweep, base: str | Path | None = None) -> ml_collections.ConfigDict:
    """The sweep's base config (or ``base`` in its place), checked against the schema."""
    base = sweep.base if base is None else base
    if isinstance(base, ml_collections.ConfigDict):
        config = ml_collections.ConfigDict(base.to_dict())
    else:
        config = config_lib.load_config_file(resolve_path(base, sweep.source))
    try:
        config_lib.check_keys(config)
    except KeyError as e:
        raise SweepError(f"{sweep.source}: base config: {e.args[0]}") from None
    return config


# ----------------------------------------------------------------------------- naming


def abbreviations(keys: Sequence[str]) -> dict[str, str]:
    """Each dotted key → its shortest unambiguous suffix (usually the last component).

    ``train.lr`` → ``lr``; ``model.dcrm.enabled`` → ``dcrm.enabled`` and ``model.name`` →
    ``model.name`` (a bare 'enabled' or 'name' says nothing); two keys ending alike keep as many
    components as it takes to tell them apart.
    """
    keys = list(dict.fromkeys(keys))
    out = {}
    for key in keys:
        parts = key.split(".")
        for n in range(1, len(parts) + 1):
            suffix = ".".join(parts[-n:])
            if n == 1 and parts[-1] in GENERIC_COMPONENTS and len(parts) > 1:
                continue
            clash = any(other != key and (other == suffix or other.endswith("." + suffix))
                        for other in keys)
            if not clash:
                out[key] = suffix
                break
        else:
            out[key] = key
    return out


def format_value(value: Any) -> str:
    """A readable, deterministic text for an override value (floats at full precision)."""
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "x".join(format_value(v) for v in value)
    if isinstance(value, Mapping):
        return "+".join(f"{k}-{format_value(v)}" for k, v in value.items())
    return str(value)


def safe_name(text: str) -> str:
    """Keep ``[A-Za-z0-9._=,+-]``; anything else (slashes, spaces, quotes) becomes ``_``."""
    text = _UNSAFE.sub("_", text)
    if text.startswith("."):
        text = "_" + text[1:]
    return text or "_"


def _short(text: str) -> str:
    """Names longer than ``MAX_NAME`` keep their start and gain a digest, to stay unique."""
    if len(text) <= MAX_NAME:
        return text
    import hashlib

    digest = hashlib.sha1(text.encode()).hexdigest()[:10]
    return f"{text[: MAX_NAME - 11]}~{digest}"


def expand(sweep: Sweep, set_overrides: Mapping[str, Any] | None = None) -> list[RunSpec]:
    """Cross the entries with the seeds and name every run (names are unique, or SweepError)."""
    set_overrides = dict(set_overrides or {})
    varied_keys = list(dict.fromkeys(k for _, o in sweep.entries for k in o))
    clash = [k for k in set_overrides
             if k in varied_keys or (k == sweep.seed_key and sweep.seeds is not None)]
    if clash:
        raise SweepError(f"--set {clash} would override what the sweep varies; "
                         "edit the sweep file instead")
    abbrev = abbreviations([*varied_keys, sweep.seed_key])
    runs: list[RunSpec] = []
    for label, varied in sweep.entries:
        if label is not None:
            group = safe_name(label)
        elif varied:
            group = safe_name(",".join(f"{abbrev[k]}={format_value(varied[k])}"
                                       for k in varied_keys if k in varied))
        else:
            group = "base"
        group = _short(group)
        for seed in sweep.seeds if sweep.seeds is not None else (None,):
            overrides = {**sweep.fixed, **varied}
            name = group
            if seed is not None:
                overrides[sweep.seed_key] = seed
                name = f"{group}/{safe_name(abbrev[sweep.seed_key])}={seed}"
            overrides.update(set_overrides)
            runs.append(RunSpec(name=name, group=group, label=label, varied=dict(varied),
                                seed=seed, overrides=overrides))
    seen: dict[str, RunSpec] = {}
    for run in runs:
        if run.name in seen:
            raise SweepError(f"{sweep.source}: runs {seen[run.name].varied} and {run.varied} "
                             f"would share the workdir '{run.name}'; give them labels")
        seen[run.name] = run
    return runs


def build_configs(sweep: Sweep, runs: Sequence[RunSpec], base: str | Path | None = None
                  ) -> dict[str, ml_collections.ConfigDict]:
    """Every run's config, built before anything trains: a bad key fails the whole sweep here."""
    config = base_config_of(sweep, base)
    out = {}
    for run in runs:
        try:
            out[run.name] = config_lib.apply_overrides(config, run.overrides)
        except KeyError as e:
            raise SweepError(f"{sweep.source}: run '{run.name}': {e.args[0]}") from None
    return out


# ----------------------------------------------------------------------------- state on disk


def _now() -> str:
    return datetime.datetime.now().isoformat(timespec="seconds")


def _flat(config: ml_collections.ConfigDict) -> dict[str, Any]:
    return flatten(json.loads(config_lib.to_json(config)))


def _config_diff(workdir: Path, config: ml_collections.ConfigDict) -> list[str]:
    """Keys (outside ``NEUTRAL_KEYS``) where ``workdir/config.json`` disagrees with ``config``."""
    path = workdir / "config.json"
    if not path.is_file():
        return []
    try:
        old = flatten(json.loads(path.read_text()))
    except ValueError as e:
        raise SweepError(f"{path} is not valid JSON: {e}") from None
    new = _flat(config)
    return [f"{k}: {old[k]!r} → {new[k]!r}" for k in new
            if k in old and old[k] != new[k] and k not in NEUTRAL_KEYS]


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


# ----------------------------------------------------------------------------- running


def _default_run_fn() -> RunFn:
    from sfs_jax import train  # imported lazily: jax, data and models load only when training

    return train.run


def _write_config_file(workdir: Path, config: ml_collections.ConfigDict) -> Path:
    """A config file holding the run's resolved config, for ``python -m sfs_jax.train``."""
    text = (
        '"""Written by sfs_jax.sweep: the resolved config of this run."""\n\n'
        "from sfs_jax.config import from_json\n\n"
        f"CONFIG = {config_lib.to_json(config)!r}\n\n\n"
        "def get_config():\n    return from_json(CONFIG)\n"
    )
    return files.write_text_atomic(workdir / "sweep_config.py", text)


def run_in_subprocess(config: ml_collections.ConfigDict, workdir: Path) -> None:
    """Train in a fresh ``python -m sfs_jax.train`` process, its output appended to train.log."""
    path = _write_config_file(workdir, config)
    cmd = [sys.executable, "-m", "sfs_jax.train", "--config", str(path), "--workdir", str(workdir)]
    log_path = workdir / "train.log"
    with open(log_path, "a") as log:
        log.write(f"\n$ {' '.join(cmd)}  # {_now()}\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            rc = proc.wait()
        except BaseException:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
            raise
    if rc != 0:
        tail = "".join(log_path.read_text().splitlines(keepends=True)[-40:])
        raise RuntimeError(f"python -m sfs_jax.train exited with status {rc}; "
                           f"end of {log_path}:\n{tail}")


@dataclasses.dataclass
class SweepResult:
    sweep_dir: Path
    runs: list[RunSpec]
    states: dict[str, str]  # name → done | failed | skipped-by-filter ...
    ran: list[str]
    failed: list[str]
    eval_failed: list[str] = dataclasses.field(default_factory=list)  # "name: split"

    @property
    def ok(self) -> bool:
        return not (self.failed or self.eval_failed)


def run_sweep(sweep: Sweep, sweep_dir: str | Path, *,
              set_overrides: Mapping[str, Any] | Iterable[str] = (),
              only: str | None = None, run_fn: RunFn | None = None, use_subprocess: bool = False,
              base: str | Path | None = None, dry_run: bool = False, progress: bool = True,
              aggregate: bool = True, check_values: bool | None = None,
              eval_splits: Sequence[str] = ()) -> SweepResult:
    """Validate every run, then train the unfinished ones in order (see the module docstring).

    ``run_fn(config, workdir)`` trains one run (default :func:`sfs_jax.train.run`); it must leave
    ``eval.json`` in ``workdir``. ``KeyboardInterrupt`` / ``SystemExit`` stop the sweep (the run is
    left resumable); any other exception marks that run failed and the sweep continues.
    ``check_values`` runs :func:`preflight` on every config first (default: when training for real,
    i.e. without an injected ``run_fn``). Each of ``eval_splits`` (e.g. ``["test"]``) evaluates
    every finished run's best-on-validation checkpoint on that split into ``eval_<split>.json``
    (once: a run that has the file is not re-evaluated), summarised into ``summary_<split>.*``.
    """
    sweep_dir = Path(sweep_dir)
    if not isinstance(set_overrides, Mapping):
        set_overrides = _parse_set(set_overrides)
    runs = expand(sweep, set_overrides)
    try:
        config_lib.apply_overrides(config_lib.base_config(), set_overrides)
    except KeyError as e:
        raise SweepError(f"--set: {e.args[0]}") from None
    configs = build_configs(sweep, runs, base)
    if check_values if check_values is not None else run_fn is None:
        for run in runs:
            try:
                preflight(configs[run.name])
            except ValueError as e:
                raise SweepError(f"{sweep.source}: run '{run.name}': {e}") from None
    selected = [r for r in runs if only is None or only in r.name]
    if only is not None and not selected:
        raise SweepError(f"--only '{only}' matches none of the {len(runs)} runs")
    mismatched = [f"{r.name} ({'; '.join(d)})" for r in selected
                  if (d := _config_diff(sweep_dir / r.name, configs[r.name]))]
    if mismatched:
        raise SweepError(f"{sweep_dir} holds runs made with a different config: "
                         f"{', '.join(mismatched)}; use another --workdir")
    base_text = str(base if base is not None else
                    sweep.base if not isinstance(sweep.base, ml_collections.ConfigDict)
                    else "<ConfigDict>")
    states = {r.name: run_state(sweep_dir / r.name) for r in runs}
    if dry_run:
        return SweepResult(sweep_dir, runs, states, ran=[], failed=[])

    record = SweepRecord(sweep_dir / "sweep.json", sweep, runs, base_text, set_overrides)
    record.save()
    if run_fn is None:
        run_fn = run_in_subprocess if use_subprocess else _default_run_fn()
    todo = [r for r in selected if states[r.name] != "done"]
    ran, failed = [], []
    from tqdm import tqdm

    bar = tqdm(total=len(selected), initial=len(selected) - len(todo), desc=sweep.name,
               unit="run", disable=not progress, dynamic_ncols=True, position=0)
    try:
        for run in todo:
            workdir = sweep_dir / run.name
            bar.set_postfix_str(run.name)
            workdir.mkdir(parents=True, exist_ok=True)
            (workdir / "error.json").unlink(missing_ok=True)
            start = time.time()
            record.update(run.name, state="running", started=_now(), error=None, finished=None)
            try:
                run_fn(configs[run.name], workdir)
                if not (workdir / "eval.json").is_file():
                    raise RuntimeError(f"the run returned without writing {workdir / 'eval.json'}")
            except (KeyboardInterrupt, SystemExit):
                record.update(run.name, state="interrupted", seconds=round(time.time() - start, 1))
                raise
            except Exception as e:  # noqa: BLE001 - a failed run must not stop the sweep
                tb = traceback.format_exc()
                files.write_json_atomic(workdir / "error.json", {
                    "run": run.name, "error": f"{type(e).__name__}: {e}", "traceback": tb,
                    "time": _now()})
                record.update(run.name, state="failed", error=tb, finished=_now(),
                              seconds=round(time.time() - start, 1))
                failed.append(run.name)
                bar.write(f"run {run.name} failed: {type(e).__name__}: {e}")
            else:
                record.update(run.name, state="done", finished=_now(),
                              seconds=round(time.time() - start, 1))
                ran.append(run.name)
            finally:
                _release_memory()
            states[run.name] = record._by_name[run.name]["state"]
            bar.update(1)
    finally:
        bar.close()
    eval_failed = []
    for split in eval_splits:
        eval_failed += [f"{name}: {split}" for name in evaluate_runs(
            sweep_dir, [r for r in selected if states[r.name] == "done"], split,
            progress=progress)]
    if aggregate:
        from sfs_jax import aggregate as aggregate_lib

        for split in (None, *eval_splits):
            try:
                aggregate_lib.aggregate(sweep_dir, split=split)
            except Exception as e:  # noqa: BLE001 - the runs are safe; only the summary is missing
                print(f"warning: aggregation of {sweep_dir} ({split or 'eval.json'}) failed: "
                      f"{type(e).__name__}: {e}", file=sys.stderr)
    return SweepResult(sweep_dir, runs, states, ran=ran, failed=failed, eval_failed=eval_failed)


def evaluate_runs(sweep_dir: Path, runs: Sequence[RunSpec], split: str, *,
                  progress: bool = True) -> list[str]:
    """``eval_<split>.json`` (best checkpoint by validation mIoU) for every run lacking it; returns
    the names of the runs whose evaluation failed (each reported, none stops the others)."""
    from tqdm import tqdm

    from sfs_jax import evaluate

    failed = []
    todo = [r for r in runs if not (sweep_dir / r.name / f"eval_{split}.json").is_file()]
    for run in tqdm(todo, desc=f"evaluate {split}", unit="run", disable=not progress or not todo,
                    dynamic_ncols=True):
        workdir = sweep_dir / run.name
        try:
            evaluate.evaluate_workdir(workdir, split=split, checkpoint="best",
                                      out=workdir / f"eval_{split}.json", progress=False)
        except Exception as e:  # noqa: BLE001 - one failed evaluation must not stop the others
            print(f"evaluation of {run.name} on '{split}' failed: {type(e).__name__}: {e}",
                  file=sys.stderr)
            failed.append(run.name)
        finally:
            _release_memory()
    return failed


def preflight(config: ml_collections.ConfigDict) -> None:
    """Cheap checks of values a run would otherwise reject only after the runs before it trained:
    the network is registered, the DCRM settings parse, the schedule is valid (warm-up < steps)."""
    from sfs_jax import models, optim

    if config.model.name not in models.MODELS:
        raise ValueError(f"config key 'model.name': unknown model '{config.model.name}' "
                         f"(known: {', '.join(models.model_names())})")
    models.parse_dcrm(config.model.dcrm)
    optim.lr_schedule(config.train)


def _release_memory() -> None:
    """Drop what a finished in-process run left behind (its executables, unreachable buffers)."""
    if "jax" in sys.modules:
        sys.modules["jax"].clear_caches()
    gc.collect()


def _parse_set(items: Iterable[str]) -> dict[str, Any]:
    out = {}
    for item in items:
        if "=" not in item:
            raise SweepError(f"--set '{item}' is not of the form key=value")
        key, value = item.split("=", 1)
        out[key.strip()] = config_lib.parse_value(value)
    return out


# ----------------------------------------------------------------------------- command line


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.sweep", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep_file", help="experiments/NAME.py defining get_sweep()")
    p.add_argument("--workdir", help="sweep folder (default: workdirs/sweeps/<sweep name>)")
    p.add_argument("--set", dest="set", action="append", default=[], metavar="KEY=VALUE",
                   help="override applied to every run (repeatable), e.g. train.steps=200")
    p.add_argument("--base", help="use this config file as the base instead of the sweep's")
    p.add_argument("--only", help="run only the runs whose name contains this text")
    p.add_argument("--dry-run", action="store_true", help="validate and list the runs, train none")
    p.add_argument("--aggregate-only", action="store_true", help="only rewrite the summaries")
    p.add_argument("--subprocess", action="store_true",
                   help="train each run in a fresh `python -m sfs_jax.train` process")
    p.add_argument("--no-progress", action="store_true", help="no progress bar over the runs")
    p.add_argument("--eval-split", dest="eval_splits", action="append", default=[],
                   metavar="SPLIT", help="also evaluate every finished run's best checkpoint on "
                   "SPLIT (e.g. test) into eval_SPLIT.json and summary_SPLIT.* (repeatable)")
    return p.parse_args(list(argv))


def use_compilation_cache(sweep_dir: Path) -> str:
    """Turn on JAX's persistent compilation cache (``JAX_COMPILATION_CACHE_DIR`` if set, else
    ``SWEEP_DIR/.jax_cache``): the seeds of a row compile to the same programs, so every run after
    the first of its shape loads them instead of compiling. Subprocess runs inherit it."""
    import jax

    cache = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(sweep_dir / ".jax_cache"))
    jax.config.update("jax_compilation_cache_dir", cache)
    return cache


def main(argv: Sequence[str] | None = None, run_fn: RunFn | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        sweep = load_sweep(args.sweep_file)
        sweep_dir = (Path(args.workdir) if args.workdir
                     else Path("workdirs") / "sweeps" / safe_name(sweep.name))
        if not (args.dry_run or args.aggregate_only):
            use_compilation_cache(sweep_dir)
        if args.aggregate_only:
            from sfs_jax import aggregate as aggregate_lib

            for split in (None, *args.eval_splits):
                aggregate_lib.aggregate(sweep_dir, split=split)
                print(f"wrote {sweep_dir / (f'summary_{split}.md' if split else 'summary.md')}")
            return 0
        result = run_sweep(sweep, sweep_dir, set_overrides=args.set, only=args.only,
                           run_fn=run_fn, use_subprocess=args.subprocess, base=args.base,
                           dry_run=args.dry_run, progress=not args.no_progress,
                           eval_splits=args.eval_splits)
    except (SweepError, FileNotFoundError, KeyError, ValueError) as e:
        print(f"error: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    if args.dry_run:
        selected = [r for r in result.runs if args.only is None or args.only in r.name]
        for run in selected:
            print(f"{result.states[run.name]:8s} {run.name}  {json.dumps(run.overrides)}")
        print(f"{len(selected)} runs ({sum(result.states[r.name] == 'done' for r in selected)} "
              f"done) in {sweep_dir}; all {len(result.runs)} configs are valid")
        return 0
    done = sum(s == "done" for s in result.states.values())
    print(f"{sweep.name}: {done}/{len(result.runs)} runs done, {len(result.failed)} failed "
          f"this time; summary in {sweep_dir / 'summary.md'}")
    for name in result.failed:
        print(f"  failed: {name} (see {sweep_dir / name / 'error.json'})", file=sys.stderr)
    for item in result.eval_failed:
        print(f"  evaluation failed: {item}", file=sys.stderr)
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main())
