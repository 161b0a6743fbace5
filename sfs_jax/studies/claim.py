"""Claims: how several sweep workers share one sweep folder without training a run twice.

Workers (processes on one machine, or on several machines over a shared filesystem) walk the
same list of runs; a worker trains a run only while it holds that run's claim, an OS file lock
(``fcntl.flock``) on ``RUN_WORKDIR/.claim``. The kernel drops the lock when its holder exits or
is killed, so a dead worker never blocks a run: the next worker to reach it claims it and the
trainer resumes it from its checkpoint. Every claim is appended to ``RUN_WORKDIR/claims.jsonl``
(pid, host, time) when its holder starts training it, which tells afterwards who trained what.

On a cluster filesystem flock must be coherent across nodes (Lustre with ``flock`` mounts, NFS v4,
GPFS); a scheduler's job array with ``--index`` gives each run to one task and needs no claims.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sfs_jax import files

CLAIM_FILE = ".claim"
CLAIMS_LOG = "claims.jsonl"


def _holder() -> dict[str, Any]:
    return {"pid": os.getpid(), "host": socket.gethostname(),
            "since": datetime.datetime.now().isoformat(timespec="seconds")}


class Claim:
    """A held claim on one run's workdir; :meth:`release` (or process exit) gives it back."""

    def __init__(self, workdir: Path, fd: int, info: dict[str, Any] | None = None) -> None:
        self.workdir, self._fd, self.info = workdir, fd, info or {}

    def log(self) -> None:
        """Append this claim to ``claims.jsonl``: call it when the holder starts the work."""
        files.append_jsonl(self.workdir / CLAIMS_LOG, self.info)

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _lock(path: Path) -> int | None:
    """An fd holding the exclusive lock on ``path``, or ``None`` while another process holds it."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def try_claim(workdir: str | Path) -> Claim | None:
    """Claim ``workdir`` without waiting: the :class:`Claim`, or ``None`` while another live
    process holds it."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    fd = _lock(workdir / CLAIM_FILE)
    if fd is None:
        return None
    info = _holder()
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
    return Claim(workdir, fd, info)


def holder(workdir: str | Path) -> dict[str, Any] | None:
    """Who holds ``workdir``'s claim now (pid, host, since), ``None`` when nobody does."""
    path = Path(workdir) / CLAIM_FILE
    if not path.is_file():
        return None
    fd = _lock(path)
    if fd is not None:
        Claim(Path(workdir), fd).release()
        return None
    try:
        return json.loads(path.read_text() or "{}")
    except ValueError:
        return {}


def held_elsewhere(workdir: str | Path) -> bool:
    """Whether another process (not this one) holds ``workdir``'s claim."""
    info = holder(workdir)
    return info is not None and (info.get("pid"), info.get("host")) != (
        os.getpid(), socket.gethostname())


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
