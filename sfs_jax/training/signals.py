"""Stopping a training cleanly: SIGINT, SIGTERM, SIGUSR1 and the ``train.max_minutes`` budget.

A cluster ends a job with exactly these signals (Slurm: ``--signal=USR1@120`` before the time
limit, SIGTERM at it), and a user with Ctrl-C. The first one only records a request; the loop
checks it at the next step boundary, saves a checkpoint there and stops, so at most one step of
work is lost. A second Ctrl-C exits at once: it is seen by a watcher thread through
``signal.set_wakeup_fd``, so it works even while the main thread is inside a long XLA call
(compilation, a slow step), where Python signal handlers wait.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1)

clock = time.monotonic  # what the time budget is measured with (a test may replace it)

#: Exit status of a training stopped by its time budget (``train.max_minutes``): not finished,
#: not failed; the same command resumes it. A signal's stop exits with 128 + the signal number.
EXIT_STOPPED = 3


class TrainingStopped(Exception):
    """The run stopped early at a step boundary, with a checkpoint of that step: a signal
    (``signum``) or the time budget (``signum`` is None). The same command resumes it."""

    def __init__(self, step: int, signum: int | None, message: str) -> None:
        super().__init__(message)
        self.step, self.signum = step, signum

    @property
    def exit_code(self) -> int:
        return EXIT_STOPPED if self.signum is None else exit_code(self.signum)


def exit_code(signum: int) -> int:
    """The shell's status for a process ended by ``signum``: 128 + signum."""
    return 128 + int(signum)


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


class StopRequests:
    """Context manager: while it is active, the signals above request a stop instead of killing
    the process; :meth:`reason` says at a step boundary whether (and why) to stop.

    Outside the main thread (where handlers cannot be installed) only the time budget applies.
    """

    def __init__(self, max_minutes: float = 0.0, on_signal: Callable[[str], None] | None = None
                 ) -> None:
        if max_minutes < 0:
            raise ValueError(f"config key 'train.max_minutes' must be >= 0, got {max_minutes}")
        self.max_seconds = 60.0 * float(max_minutes)
        self.signum: int | None = None
        self.start = clock()
        self._on_signal = on_signal or (lambda text: print(text, file=sys.stderr, flush=True))
        self._previous: dict[int, Any] = {}
        self._wakeup: tuple[int, int] | None = None
        self._old_wakeup_fd = -1

    # -- installing ----------------------------------------------------------------------------
    def __enter__(self) -> StopRequests:
        self.start = clock()
        if threading.current_thread() is not threading.main_thread():
            return self
        for s in SIGNALS:
            self._previous[s] = signal.signal(s, self._handle)
        self._watch_second_interrupt()
        return self

    def __exit__(self, *exc: object) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()
        if self._wakeup is not None:
            signal.set_wakeup_fd(self._old_wakeup_fd)
            os.close(self._wakeup[1])  # ends the watcher's read
            self._wakeup = None

    def _watch_second_interrupt(self) -> None:
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        try:
            self._old_wakeup_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
        except ValueError:  # pragma: no cover - not the main thread after all
            os.close(read_fd)
            os.close(write_fd)
            return
        self._wakeup = (read_fd, write_fd)
        threading.Thread(target=self._watch, args=(read_fd,), daemon=True,
                         name="sfs-stop-watch").start()

    def _watch(self, read_fd: int) -> None:
        interrupts = 0
        try:
            while data := os.read(read_fd, 64):
                interrupts += sum(1 for b in data if b == signal.SIGINT)
                if interrupts >= 2:
                    print("interrupted again: exiting now, without a checkpoint of this step "
                          "(the newest saved one is kept)", file=sys.stderr, flush=True)
                    os._exit(exit_code(signal.SIGINT))
        finally:
            os.close(read_fd)

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is not None:
            return  # a second Ctrl-C is the watcher's; others change nothing
        self.signum = signum
        if signum == signal.SIGINT:  # someone at a terminal: say that it was heard
            self._on_signal("Ctrl-C: stopping with a checkpoint after this step "
                            "(Ctrl-C again to exit at once)")

    # -- asking --------------------------------------------------------------------------------
    def elapsed(self) -> float:
        return clock() - self.start

    def reason(self, next_step_seconds: float = 0.0) -> str | None:
        """Why to stop now (a signal's name, or the time budget), ``None`` to go on. With a
        budget, stop when the next step (``next_step_seconds``) would end past it."""
        if self.signum is not None:
            return signal_name(self.signum)
        if self.max_seconds and self.elapsed() + next_step_seconds >= self.max_seconds:
            return "train.max_minutes"
        return None
