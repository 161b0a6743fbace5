"""Claims: how several sweep workers share one sweep folder without training a run twice.

Workers (processes on one machine, or on several machines over a shared filesystem) walk the
same list of runs; a worker trains a run only while it holds that run's claim: the workdir lock
of :mod:`sfs_jax.workdir_lock` (``fcntl.flock``) on ``RUN_WORKDIR/.claim``, a sibling of the
``.lock`` the training itself holds, so a ``--subprocess`` child can still take that one. The
kernel drops the lock when its holder exits or is killed, so a dead worker never blocks a run: the
next worker to reach it claims it and the trainer resumes it from its checkpoint. Every claim is
appended to ``RUN_WORKDIR/claims.jsonl`` (pid, host, time) when its holder starts training it,
which tells afterwards who trained what.

On a cluster filesystem flock must be coherent across nodes (Lustre with ``flock`` mounts, NFS v4,
GPFS); a scheduler's job array with ``--index`` gives each run to one task and needs no claims.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import os
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sfs_jax import files, workdir_lock

CLAIM_FILE = ".claim"
CLAIMS_LOG = "claims.jsonl"


def _info() -> dict[str, Any]:
    return {"pid": os.getpid(), "host": socket.gethostname(),
            "since": datetime.datetime.now().isoformat(timespec="seconds")}


class Claim:
    """A held claim on one run's workdir; :meth:`release` (or process exit) gives it back."""

    def __init__(self, workdir: Path, lock: workdir_lock.Lock) -> None:
        self.workdir, self._lock, self.info = workdir, lock, _info()

    def log(self) -> None:
        """Append this claim to ``claims.jsonl``: call it when the holder starts the work."""
        files.append_jsonl(self.workdir / CLAIMS_LOG, self.info)

    def release(self) -> None:
        self._lock.release()

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def try_claim(workdir: str | Path) -> Claim | None:
    """Claim ``workdir`` without waiting: the :class:`Claim`, or ``None`` while another live
    process holds it."""
    lock = workdir_lock.try_acquire(workdir, name=CLAIM_FILE)
    return None if lock is None else Claim(Path(workdir), lock)


def holder(workdir: str | Path) -> str | None:
    """Who holds ``workdir``'s claim (``'pid … on HOST since …'``); ``None`` when nobody does."""
    path = Path(workdir) / CLAIM_FILE
    if not path.is_file():
        return None
    if workdir_lock.held_here(workdir, CLAIM_FILE):
        return workdir_lock.read_holder(workdir, CLAIM_FILE)
    lock = workdir_lock.try_acquire(workdir, name=CLAIM_FILE)
    if lock is not None:
        lock.release()
        return None
    return workdir_lock.read_holder(workdir, CLAIM_FILE) or "holder unknown"


def held_elsewhere(workdir: str | Path) -> bool:
    """Whether another process (not this one) holds ``workdir``'s claim."""
    return (not workdir_lock.held_here(workdir, CLAIM_FILE)) and holder(workdir) is not None


@contextlib.contextmanager
def locked_file(path: str | Path) -> Iterator[None]:
    """Hold an exclusive (waiting) lock on ``path`` + ``.lock`` for a short read-modify-write."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.with_name(path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
