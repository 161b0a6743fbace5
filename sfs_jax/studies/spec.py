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
on; the exit status is 1 if any run failed, 3 if runs stopped at ``--time-limit`` (the next call
resumes them), 0 when every run is done. The sweep ends with
:mod:`sfs_jax.studies.aggregate`.

Runs execute in this process by default: starting JAX and compiling costs seconds per process,
which dominates reduced-budget sweeps, and an exception comes back with its full traceback.
``--subprocess`` runs each in a fresh ``python -m sfs_jax.train`` instead, which isolates device
memory and hard crashes (segfault, OOM kill) from the sweep; prefer it for long accelerator sweeps.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import ml_collections

from sfs_jax import config as config_lib
from sfs_jax.studies.naming import abbreviations, format_value, safe_name, short_name

REPO_ROOT = Path(__file__).resolve().parents[2]
SWEEP_KEYS = ("name", "description", "base", "fixed", "grid", "one_at_a_time", "runs", "seeds",
              "seed_key", "group_by", "display")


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


def _entries(spec: Mapping[str, Any], source: str) -> list[tuple[str | None, dict]]:
    """The (label, overrides) entries of ``runs``, every ``grid`` and ``one_at_a_time``."""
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
    return entries or [(None, {})]


def _seeds(seeds: Any, source: str) -> tuple[int, ...] | None:
    if seeds is None:
        return None
    seeds = tuple(int(s) for s in seeds)
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"{source}: repeated seeds in {list(seeds)}")
    return seeds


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
    entries = _entries(spec, source)
    seeds = _seeds(spec.get("seeds"), source)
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
        group = short_name(group)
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


def parse_set(items: Iterable[str]) -> dict[str, Any]:
    """``--set key=value`` items as a dict (values parsed like ``--config.key=value``)."""
    try:
        return config_lib.parse_overrides(items)
    except ValueError as e:
        raise SweepError(f"--set: {e}") from None
