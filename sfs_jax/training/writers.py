"""TensorBoard events of a training (``WORKDIR/tb``), kept consistent over resumes."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sfs_jax import files


def tensorboard(workdir: Path, start: int) -> Any:
    """A TensorBoard writer; on a restart over earlier events, ``purge_step`` makes TensorBoard
    drop their steps after ``start`` (the resumed run logs them again)."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:  # pragma: no cover - tensorboardX is a dependency
        return None
    tb = workdir / "tb"
    earlier = tb.is_dir() and any(tb.glob("events.out.tfevents.*"))
    # tensorboardX names the file by the second and the host only: a restart within the same
    # second would overwrite the earlier file. A nanosecond suffix keeps every file, in order.
    return SummaryWriter(str(tb), purge_step=start + 1 if earlier else None,
                         filename_suffix=f".{time.time_ns()}")


def scalars(writer: Any, row: dict, step: int) -> None:
    if writer is None:
        return
    for key, value in row.items():
        if key != "step" and value is not None and np.isfinite(value):  # NaN: in metrics.jsonl
            writer.add_scalar(key, value, step)
    writer.flush()


def close(writers: Sequence[Any], workdirs: Sequence[Path], quiet: bool) -> None:
    """Close every writer; ``quiet`` drops a failure (another error is being reported)."""
    for w, workdir in zip(writers, workdirs, strict=False):
        if w is None:
            continue
        try:
            w.close()
        except OSError as e:
            if not quiet:
                raise files.WriteError(workdir / "tb", e) from e
