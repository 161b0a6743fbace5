"""One process per workdir: an OS lock (``fcntl.flock``) on ``WORKDIR/.lock``.

``with workdir_lock.hold(workdir):`` holds the lock for a block (training, an evaluation writing
into the workdir); a second process is refused at once with :class:`WorkdirLocked`, whose message
names the holder (PID, host, since when) as written into the lock file. ``try_acquire(workdir)``
is the non-blocking form for callers that claim runs (a sweep worker): a :class:`Lock` or ``None``.

The kernel drops a flock when its holder dies (kill -9 included), so a lock left by a killed
process never blocks; the holder text left in the file is only information. Within one process
the lock is re-entrant (a sweep claiming a run and the training of that run in the same process),
counted per resolved path. On NFS, Linux maps flock onto POSIX byte-range locks, which the
server arbitrates between machines.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import os
import socket
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path

from sfs_jax import files

LOCK_NAME = ".lock"

_held: dict[Path, Lock] = {}  # this process's locks by resolved lock-file path
_guard = threading.Lock()


class WorkdirLocked(RuntimeError):
    """Another process holds the workdir."""

    def __init__(self, workdir: Path, holder: str) -> None:
        super().__init__(f"{workdir} is in use by another process ({holder or 'holder unknown'}); "
                         f"wait for it to finish or use another --workdir")
        self.workdir, self.holder = workdir, holder


class Lock:
    """A held workdir lock; ``release()`` (or process death) frees it."""

    def __init__(self, workdir: Path, fd: int, path: Path | None = None) -> None:
        self.workdir, self._fd, self._count = workdir, fd, 1
        self.path = path or workdir / LOCK_NAME

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        with _guard:
            if self._fd is None:
                return
            self._count -= 1
            if self._count > 0:
                return
            fd, self._fd = self._fd, None
            _held.pop(self.path, None)
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        os.close(fd)  # closing the descriptor drops the flock

    def __enter__(self) -> Lock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _holder_text() -> str:
    since = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    return f"pid {os.getpid()} on {socket.gethostname()} since {since}"


def read_holder(workdir: str | Path, name: str = LOCK_NAME) -> str:
    """The holder text in ``WORKDIR/.lock`` ('' when none is there)."""
    try:
        return (Path(workdir) / name).read_text().strip()
    except OSError:
        return ""


def held_here(workdir: str | Path, name: str = LOCK_NAME) -> bool:
    """Whether this process holds the lock ``name`` of ``workdir``."""
    return (Path(workdir).resolve() / name) in _held


def try_acquire(workdir: str | Path, name: str = LOCK_NAME) -> Lock | None:
    """The workdir's lock, or ``None`` when another process holds it. Creates the workdir (and
    the lock file) if needed; an unwritable workdir raises ``files.WriteError``. ``name`` picks
    another lock file of the same workdir (a sweep's claim on a run, ``.claim``)."""
    workdir = Path(workdir).resolve()
    path = workdir / name
    with _guard:
        mine = _held.get(path)
        if mine is not None:
            mine._count += 1
            return mine
        if workdir.exists() and not workdir.is_dir():
            raise files.WriteError(workdir, "a file is in the way (a folder is needed)")
        try:
            workdir.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise files.WriteError(path, e) from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        except BaseException:
            os.close(fd)
            raise
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (_holder_text() + "\n").encode(), 0)
        except BaseException:
            os.close(fd)
            raise
        lock = _held[path] = Lock(workdir, fd, path)
        return lock


def acquire(workdir: str | Path) -> Lock:
    """The workdir's lock; :class:`WorkdirLocked` naming the holder when another process has it."""
    lock = try_acquire(workdir)
    if lock is None:
        raise WorkdirLocked(Path(workdir), read_holder(workdir))
    return lock


@contextlib.contextmanager
def hold(workdirs: str | Path | Sequence[str | Path]) -> Iterator[list[Lock]]:
    """Hold the locks of one or several workdirs for a block (all or none: a refused one releases
    those already taken)."""
    if isinstance(workdirs, (str, Path)):
        workdirs = [workdirs]
    with contextlib.ExitStack() as stack:
        locks = []
        for w in workdirs:
            lock = acquire(w)
            stack.callback(lock.release)
            locks.append(lock)
        yield locks
