"""Checkpoints: the train state, the loader's position and the metrics, kept "last k + best".

One orbax ``CheckpointManager`` under ``directory``; every step directory holds three items:

- ``state``:  the ``TrainState`` pytree (``StandardSave``; restored onto the shardings of a target),
- ``loader``: the data loader's JSON state (``get_state()``): a resumed run sees the same batches,
- ``info``:   the metrics passed to ``save`` (JSON; NaN stored as ``null``).

Retention is orbax's preservation policy ``LatestN(keep) ∪ BestN(1)`` over ``best_metric`` (only
checkpoints saved with a finite value of it compete for "best"). Orbax writes each step into a
temporary directory and renames it when complete, and lists only complete step directories, so a
save interrupted by a crash is never picked up on restore (it is cleaned up on the next start).
Saving is synchronous by default: when ``save`` returns, the checkpoint is on disk.

Verified: ``checksums.json`` (size and SHA-256 of every file but the two orbax writes while it
commits) is written into the step's temporary folder before orbax renames it, so every listed step
holds it; ``restore`` checks them first. ``restore('last')`` / ``restore('best')`` skip a corrupt
or incomplete checkpoint (reported on stderr by step, with what is wrong) and take the next good
one. At start, a step without checksums (an older version's) is checked against orbax's layout
and its checksums are recorded; an incomplete step folder older than a complete one (an
interrupted deletion) is removed. A failed save (a full disk) removes its temporary folder and
raises one ``CheckpointError`` line; orbax's errors, late reports and warnings are held back.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import math
import re
import shutil
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as ocm
from orbax.checkpoint.path import atomicity

from sfs_jax import files

PyTree = Any
MANIFEST = "checksums.json"
# Written by orbax while it commits a step, after the manifest: not in it.
COMMIT_FILES = frozenset({"_CHECKPOINT_METADATA", "commit_success.txt"})


class _OrbaxWarningFilter(logging.Filter):
    """Keep orbax's warnings off the console: each one is about something this module handles
    and reports in its own words (a step saved without an evaluation, a step folder without
    metadata); its errors pass (a failing save holds them back, see ``_quiet_errors``)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR or "orbax" not in record.pathname


logging.getLogger("absl").addFilter(_OrbaxWarningFilter())


def _unraisable_hook(previous: Any) -> Any:
    """Drop the 'Event loop is closed' reports of a failed save's TensorStore writes that end
    after orbax closed the save's event loop (up to hundreds); the rest goes to ``previous``."""
    def hook(u: Any) -> None:
        if not (isinstance(u.exc_value, RuntimeError) and "loop is closed" in str(u.exc_value)):
            previous(u)
    hook.sfs_previous = previous
    return hook


if not hasattr(sys.unraisablehook, "sfs_previous"):
    sys.unraisablehook = _unraisable_hook(sys.unraisablehook)


class _OrbaxFutureFilter(logging.Filter):
    """Drop asyncio's 'never retrieved' logs of orbax's futures left by a failed save."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        tb = exc.__traceback__ if exc is not None else None
        while tb is not None and "orbax" not in tb.tb_frame.f_code.co_filename:
            tb = tb.tb_next
        return tb is None and "orbax-checkpoint-tmp" not in str(exc)


logging.getLogger("asyncio").addFilter(_OrbaxFutureFilter())


@contextlib.contextmanager
def _quiet_errors() -> Iterator[None]:
    """Hold back orbax's error log while a save runs: a failing write makes orbax and its worker
    threads log the same error hundreds of times; the ``CheckpointError`` raised says it once."""
    loggers = [logging.getLogger(n) for n in ("absl", "orbax", "")]
    targets = [*loggers, *(h for lg in loggers for h in lg.handlers)]

    def dropper(record: logging.LogRecord) -> bool:
        return record.levelno < logging.ERROR

    for t in targets:
        t.addFilter(dropper)
    try:
        yield
    finally:
        for t in targets:
            t.removeFilter(dropper)


def _join_writers(before: set[threading.Thread], timeout: float = 30.0) -> None:
    """Wait for the writer threads a failed save started (not idle pool workers) to end."""
    deadline = time.monotonic() + timeout
    for t in set(threading.enumerate()) - before - {threading.current_thread()}:
        if not t.name.startswith("ThreadPoolExecutor"):
            with contextlib.suppress(Exception):  # orbax's threads re-raise their error here
                t.join(max(0.0, deadline - time.monotonic()))


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _manifest_of(step_dir: Path) -> dict[str, dict[str, Any]]:
    return {p.relative_to(step_dir).as_posix(): {"size": p.stat().st_size,
                                                 "sha256": _file_digest(p)}
            for p in sorted(step_dir.rglob("*"))
            if p.is_file() and p.name != MANIFEST
            and p.relative_to(step_dir).as_posix() not in COMMIT_FILES}


def write_manifest(step_dir: Path, step: int) -> None:
    files.write_json_atomic(step_dir / MANIFEST, {"step": step, "files": _manifest_of(step_dir)})


class _ManifestBeforeCommit(atomicity.AtomicRenameTemporaryPath):
    """Orbax's atomic rename, with ``checksums.json`` written into the step's temporary folder
    first: a step that is listed (renamed) always holds its checksums, whatever kills the
    process when."""

    async def finalize(self, *args: Any, **kwargs: Any) -> None:
        final = Path(self.get_final())
        if final.name.isdigit() and jax.process_index() == 0:
            await asyncio.to_thread(write_manifest, Path(self.get()), int(final.name))
        await super().finalize(*args, **kwargs)


#: What every committed step folder holds, by orbax's layout (checked where a step has no
#: manifest: a step of an older version, or one half deleted).
REQUIRED = ("_CHECKPOINT_METADATA", "state/_METADATA", "state/manifest.ocdbt",
            "loader/metadata", "info/metadata")


def _incomplete(step_dir: Path) -> str | None:
    """What a step folder lacks of orbax's committed layout (or of its manifest's files)."""
    listed = list(REQUIRED)
    manifest = step_dir / MANIFEST
    if manifest.is_file():
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):  # verify() says so
            listed += list(json.loads(manifest.read_text())["files"])
    missing = [name for name in dict.fromkeys(listed) if not (step_dir / name).is_file()]
    if not missing:
        return None
    more = f" (+{len(missing) - 3} more)" if len(missing) > 3 else ""
    return ", ".join(missing[:3]) + more + " missing"


def verify_step_dir(step_dir: str | Path) -> str | None:
    """What is wrong with a committed checkpoint folder (``None``: matches its manifest):
    missing files, other sizes, other checksums; without a manifest, what it lacks of orbax's
    committed layout."""
    step_dir = Path(step_dir)
    path = step_dir / MANIFEST
    if not path.is_file():
        return _incomplete(step_dir)
    try:
        expected = json.loads(path.read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        return f"unreadable {MANIFEST}: {files.os_error_reason(e)}"
    problems = []
    for name, want in sorted(expected.items()):
        f = step_dir / name
        if not f.is_file():
            problems.append(f"{name} missing")
        elif f.stat().st_size != want["size"]:
            problems.append(f"{name} has {f.stat().st_size} bytes, not {want['size']}")
        elif _file_digest(f) != want["sha256"]:
            problems.append(f"{name} checksum differs")
    if not problems:
        return None
    more = f" (+{len(problems) - 3} more)" if len(problems) > 3 else ""
    return "; ".join(problems[:3]) + more


def warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr, flush=True)


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt or does not match the target state."""


def _json_value(x: Any) -> Any:
    """Metrics → strict JSON: arrays/scalars to Python numbers, NaN/inf to ``None``."""
    if isinstance(x, Mapping):
        return {str(k): _json_value(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_value(v) for v in x]
    if isinstance(x, (jax.Array, np.ndarray, np.generic)):
        x = np.asarray(x)
        x = x.item() if x.ndim == 0 else x.tolist()
        return _json_value(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _reason(e: BaseException) -> str:
    """One line for a failure deep in orbax / TensorStore: the OS error's path and words if there
    is one (a full disk, a read-only folder), else the first line of the message."""
    os_error = files.find_os_error(e)
    if os_error is not None:
        return files.error_line(os_error) if os_error.filename else files.os_error_reason(os_error)
    # TensorStore's wording: '... Failed writing: "FILE": Failed to write N bytes to file 7:
    # File too large [os_error_code='27']'
    system = re.search(r'Failed writing: "([^"]+)".*: ([^:\[]+?) \[os_error_code', str(e))
    if system:
        return f"{system.group(1)}: {system.group(2).strip()}"
    return files.os_error_reason(e)


def _abstract(target: PyTree) -> PyTree:
    """Shape/dtype/sharding of every leaf of ``target`` (concrete arrays or ShapeDtypeStructs)."""
    default = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def leaf(x):
        if isinstance(x, jax.ShapeDtypeStruct):
            sharding = x.sharding if x.sharding is not None else default
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
        if isinstance(x, jax.Array):
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)
        if isinstance(x, (np.ndarray, np.generic, int, float)):
            x = np.asarray(x)
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=default)
        return x

    return jax.tree_util.tree_map(leaf, target)


class Checkpointer:
    """``Checkpointer(directory, keep=k, best_metric='miou')``: save / restore train checkpoints.

    ``best_mode`` is 'max' (mIoU) or 'min' (e.g. a loss). ``async_save=True`` lets saves overlap
    training; then call ``wait()`` (or ``close()``) before relying on the files.
    """

    def __init__(self, directory: str | Path, keep: int = 2, best_metric: str = "miou",
                 best_mode: str = "max", async_save: bool = False) -> None:
        if keep < 1:
            raise ValueError(f"keep (train.keep) must be >= 1, got {keep}")
        if best_mode not in ("max", "min"):
            raise ValueError(f"best_mode must be 'max' or 'min', got {best_mode!r}")
        self.directory = Path(directory).resolve()
        if self.directory.exists() and not self.directory.is_dir():
            raise CheckpointError(f"checkpoint directory {self.directory} is not a directory")
        self.best_metric = best_metric
        self._async, self._pending = async_save, []
        self.restored_step: int | None = None
        key = lambda metrics: float(metrics[best_metric])
        policy = ocm.AnyPreservationPolicy([
            ocm.LatestN(n=keep),
            ocm.BestN(get_metric_fn=key, reverse=best_mode == "min", n=1,
                      keep_checkpoints_without_metrics=False),
        ])
        options = ocp.CheckpointManagerOptions(
            preservation_policy=policy, best_fn=key, best_mode=best_mode,
            enable_async_checkpointing=async_save, cleanup_tmp_directories=True, create=True,
            temporary_path_class=_ManifestBeforeCommit)
        try:
            self._manager = ocp.CheckpointManager(self.directory, options=options,
                                                  item_names=("state", "loader", "info"))
        except Exception as e:  # unreadable directory, a file in the way, ...
            raise CheckpointError(f"cannot open checkpoint directory {self.directory}: "
                                  f"{_reason(e)}") from None
        if self.directory.is_dir():
            self._tidy()
            self._manager.reload()

    # -- queries -------------------------------------------------------------------------------
    def latest_step(self) -> int | None:
        """The newest complete checkpoint's step, or None."""
        return self._manager.latest_step()

    def best_step(self) -> int | None:
        """The step with the best ``best_metric`` among the kept checkpoints, or None."""
        return self._manager.best_step()  # None when no kept checkpoint has metrics

    def all_steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def step_path(self, step: int) -> Path:
        return self.directory / str(step)

    # -- save / restore ------------------------------------------------------------------------
    def save(self, step: int, state: PyTree, *, loader_state: Mapping[str, Any] | None = None,
             metrics: Mapping[str, Any] | None = None) -> None:
        """Write checkpoint ``step``; an existing step is an error, never silently overwritten.

        ``metrics`` (e.g. ``{'miou': 0.61, 'loss': 0.3}``) is stored as JSON; if it holds a finite
        ``best_metric`` the checkpoint competes for "best".
        """
        info = _json_value(dict(metrics or {}))
        value = info.get(self.best_metric)
        tracked = {self.best_metric: value} if isinstance(value, (int, float)) else None
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            loader=ocp.args.JsonSave(_json_value(dict(loader_state or {}))),
            info=ocp.args.JsonSave(info),
        )
        if self._pending:
            self.wait()  # orbax waits for the previous save anyway; record its manifest first
        threads = set(threading.enumerate())
        try:
            with _quiet_errors():
                self._manager.save(int(step), args=args, metrics=tracked, force=True)
                if self._async:
                    self._pending.append(int(step))
                else:
                    self._manager.wait_until_finished()
        except Exception as e:
            with _quiet_errors():  # the save's other writes end first, unheard
                _join_writers(threads)
            self._remove_tmp(int(step))
            raise CheckpointError(f"cannot save checkpoint {self.step_path(step)}: "
                                  f"{_reason(e)}") from None

    def _write_manifest(self, step: int) -> None:
        """Checksums of a committed step that has none (an older version wrote it)."""
        step_dir = self.step_path(step)
        if jax.process_index() == 0 and step_dir.is_dir():  # one writer on a shared folder
            try:
                write_manifest(step_dir, step)
            except OSError as e:
                raise CheckpointError(f"cannot write {step_dir / MANIFEST}: "
                                      f"{files.error_line(e)}") from None

    def _tidy(self) -> None:
        """At start: remove step folders that an interrupted deletion left incomplete (older
        than a complete step), and record the checksums of complete steps that have none."""
        steps = sorted((int(p.name) for p in self.directory.iterdir()
                        if p.is_dir() and p.name.isdigit()), reverse=True)
        complete_seen = False
        for step in steps:
            step_dir = self.step_path(step)
            missing = _incomplete(step_dir)
            if missing is None:
                complete_seen = True
                if not (step_dir / MANIFEST).is_file():
                    self._write_manifest(step)
                    warn(f"checkpoint step {step} in {self.directory} had no {MANIFEST}; its "
                         "orbax metadata shows it complete, checksums recorded now")
            elif complete_seen and jax.process_index() == 0:
                shutil.rmtree(step_dir, ignore_errors=True)
                warn(f"removed {step_dir}: an incomplete checkpoint folder ({missing}) left by "
                     "an interrupted deletion")

    def _remove_tmp(self, step: int) -> None:
        """A failed save's temporary folder (``STEP.orbax-checkpoint-tmp*``), and nothing else."""
        for tmp in self.directory.glob(f"{step}.orbax-checkpoint-tmp*"):
            shutil.rmtree(tmp, ignore_errors=True)

    # -- verification --------------------------------------------------------------------------
    def verify(self, step: int) -> str | None:
        """What is wrong with checkpoint ``step`` (``None`` when it matches its manifest)."""
        return verify_step_dir(self.step_path(step))

    def _candidates(self, step: int | str) -> list[int]:
        """The steps ``restore(step)`` tries, best first."""
        if step == "last":
            return sorted(self._manager.all_steps(), reverse=True)
        if step == "best":
            try:
                _, ranked = self._manager._sort_checkpoints_by_metrics(self._manager._checkpoints)
                return [c.step for c in reversed(ranked)]
            except AttributeError:  # pragma: no cover - another orbax version
                best = self.best_step()
                return [] if best is None else [best]
        return [self._resolve(step)]

    def good_step(self, step: int | str) -> int:
        """The step ``restore(step)`` would load: for 'last' / 'best' the first candidate that
        passes :meth:`verify` (each one skipped is reported on stderr); for a number, that step,
        or ``CheckpointError`` when it is corrupt."""
        if step not in ("last", "best"):
            found = self._resolve(step)
            problem = self.verify(found)
            if problem:
                raise CheckpointError(f"checkpoint {self.step_path(found)} is corrupt: {problem}")
            return found
        skipped = []
        for candidate in self._candidates(step):
            problem = self.verify(candidate)
            if problem is None:
                for bad, why in skipped:
                    warn(f"checkpoint step {bad} in {self.directory} is corrupt ({why}); "
                          f"using step {candidate}")
                return candidate
            skipped.append((candidate, problem))
        if skipped:
            raise CheckpointError(
                f"no good checkpoint in {self.directory}: "
                + "; ".join(f"step {s}: {why}" for s, why in skipped))
        return self._resolve(step)  # none at all: the plain 'no checkpoint' message

    def set_aside(self, step: int) -> Path:
        """Move checkpoint ``step`` out of the way (to ``checkpoints_set_aside/STEP``) so a
        resumed run can write that step again; returns where it went."""
        dest = self.directory.parent / f"{self.directory.name}_set_aside" / str(step)
        n = 1
        while dest.exists():
            dest = dest.with_name(f"{step}.{n}")
            n += 1
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(self.step_path(step)), str(dest))
        self._manager.reload()
        return dest

    def _resolve(self, step: int | str) -> int:
        if step == "last":
            found = self.latest_step()
        elif step == "best":
            found = self.best_step()
            if found is None:
                raise CheckpointError(
                    f"no checkpoint with a '{self.best_metric}' value in {self.directory}")
        elif isinstance(step, (int, np.integer)):
            found = int(step)
            if found not in self._manager.all_steps():
                raise CheckpointError(f"checkpoint {self.step_path(found)} does not exist")
        else:
            raise ValueError(f"step must be an int, 'last' or 'best', got {step!r}")
        if found is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        return found

    def restore(self, step: int | str, target_state: PyTree
                ) -> tuple[PyTree, dict[str, Any], dict[str, Any]]:
        """``(state, loader_state, metrics)`` of checkpoint ``step`` (an int, 'last' or 'best').

        ``target_state`` fixes the tree structure, dtypes and shardings of the result (concrete
        arrays or ``jax.ShapeDtypeStruct``s, e.g. from ``jax.eval_shape``), so a checkpoint written
        on 8 devices restores onto 1 and vice versa. A missing or corrupt checkpoint, or one whose
        tree does not match the target, raises ``CheckpointError`` naming its path.
        """
        found = self.good_step(step)
        args = ocp.args.Composite(
            state=ocp.args.StandardRestore(_abstract(target_state)),
            loader=ocp.args.JsonRestore(),
            info=ocp.args.JsonRestore(),
        )
        try:
            out = self._manager.restore(found, args=args)
        except Exception as e:
            raise CheckpointError(
                f"cannot restore checkpoint {self.step_path(found)}: {type(e).__name__}: "
                f"{_reason(e)}") from e
        self.restored_step = found
        return out["state"], dict(out["loader"] or {}), dict(out["info"] or {})

    # -- lifecycle -----------------------------------------------------------------------------
    def wait(self) -> None:
        """Block until any asynchronous save is on disk (a failed one raises here)."""
        try:
            with _quiet_errors():
                self._manager.wait_until_finished()
        except Exception as e:
            for step in self._pending:
                self._remove_tmp(step)
            self._pending.clear()
            raise CheckpointError(f"a checkpoint save in {self.directory} failed: "
                                  f"{_reason(e)}") from None
        self._pending.clear()

    def close(self) -> None:
        self.wait()
        self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
