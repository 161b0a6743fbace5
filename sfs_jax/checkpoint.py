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
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as ocm

PyTree = Any


class _NoMetricsWarningFilter(logging.Filter):
    """Drop orbax's per-save warning for checkpoints saved without an evaluation: in this trainer
    most checkpoints are (only evaluated ones compete for 'best'), so it would only be noise."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Requested `tracked_metric`")


logging.getLogger("absl").addFilter(_NoMetricsWarningFilter())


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
        key = lambda metrics: float(metrics[best_metric])
        policy = ocm.AnyPreservationPolicy([
            ocm.LatestN(n=keep),
            ocm.BestN(get_metric_fn=key, reverse=best_mode == "min", n=1,
                      keep_checkpoints_without_metrics=False),
        ])
        options = ocp.CheckpointManagerOptions(
            preservation_policy=policy, best_fn=key, best_mode=best_mode,
            enable_async_checkpointing=async_save, cleanup_tmp_directories=True, create=True)
        try:
            self._manager = ocp.CheckpointManager(self.directory, options=options,
                                                  item_names=("state", "loader", "info"))
        except Exception as e:  # unreadable directory, a file in the way, ...
            raise CheckpointError(f"cannot open checkpoint directory {self.directory}: {e}") from e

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
        try:
            self._manager.save(int(step), args=args, metrics=tracked, force=True)
        except Exception as e:
            raise CheckpointError(f"cannot save checkpoint {self.step_path(step)}: {e}") from e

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
        found = self._resolve(step)
        args = ocp.args.Composite(
            state=ocp.args.StandardRestore(_abstract(target_state)),
            loader=ocp.args.JsonRestore(),
            info=ocp.args.JsonRestore(),
        )
        try:
            out = self._manager.restore(found, args=args)
        except Exception as e:
            raise CheckpointError(
                f"cannot restore checkpoint {self.step_path(found)}: {type(e).__name__}: {e}"
            ) from e
        return out["state"], dict(out["loader"] or {}), dict(out["info"] or {})

    # -- lifecycle -----------------------------------------------------------------------------
    def wait(self) -> None:
        """Block until any asynchronous save is on disk (a failed one raises here)."""
        try:
            self._manager.wait_until_finished()
        except Exception as e:
            raise CheckpointError(f"a checkpoint save in {self.directory} failed: {e}") from e

    def close(self) -> None:
        self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
