"""Graceful stop on SIGTERM / SIGINT (and a preemption signal another library handles, e.g. submitit's USR2).

The first signal only sets a flag; the loop then writes a checkpoint, flushes its logs and stops. A second Ctrl-C
stops at once. rl-train installs one for its whole process (start-up included: a Ctrl-C while torch loads stops
before anything is written) and the loop one more. A handler that was installed before ours (submitit's requeue)
is called after the checkpoint, so the two chain instead of replacing each other.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Callable, Iterator
from types import FrameType
from typing import Any

# The first SIGTERM or SIGINT this process received, whoever's handler caught it: a sweep's parent stops
# dispatching on it, and a job that starts after it never begins.
_first: int | None = None


def first_signal() -> int | None:
    return _first


# A SIGTERM or SIGINT that came while the command's modules were still importing (rl_cli/commands/launch.py)
_early: int | None = None


def catch_early() -> None:
    """Until the command installs its own handling, a SIGTERM or SIGINT is only noted (no traceback from inside an
    import); ``early_signal`` says which came."""
    def note(signum: int, frame: FrameType | None) -> None:
        global _early
        if _early is None:
            _early = signum

    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, note)


def early_signal() -> int | None:
    return _early


def reset() -> None:
    """Forget an earlier signal (a new rl-train in the same process, as the tests run it)."""
    global _first
    _first = None


class StopRequested(Exception):
    """Raised by the loop after its checkpoint (or before anything was written: checkpoint None), so the entry
    point can exit with 128 + signal number."""

    def __init__(self, signum: int, step: int | None, checkpoint: str | None):
        name = signal.Signals(signum).name
        super().__init__(f"stopped by {name} at step {step}; checkpoint: {checkpoint}" if checkpoint is not None
                         else f"stopped by {name} during start-up, before anything was written")
        self.signum, self.step, self.checkpoint = signum, step, checkpoint


class SweepStopped(BaseException):
    """A job of a sweep run in rl-train's own process stopped on a signal: no other job starts (a BaseException
    so that Hydra's launcher, which records a job's Exception and goes on, lets it through)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class InterruptedAfterWrite(KeyboardInterrupt):
    """A second Ctrl-C that came while a checkpoint was being written, raised once the write was complete."""


class GracefulStop:
    WATCHED = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR2)

    def __init__(self) -> None:
        self.signum: int | None = None
        self.previous: dict[int, Any] = {}
        self.writing = False  # inside a checkpoint write: a second Ctrl-C waits for it to end
        self.interrupt_pending = False

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        global _first
        if self.signum == signal.SIGINT and signum == signal.SIGINT:
            if self.writing:
                self.interrupt_pending = True  # raised when the write is complete
                return
            raise KeyboardInterrupt  # second Ctrl-C: stop now
        if self.signum is None:  # the first one decides (a sweep's parent forwards a SIGTERM after a Ctrl-C)
            self.signum = signum
        if _first is None and signum != signal.SIGUSR2:
            _first = signum

    @contextlib.contextmanager
    def writes(self) -> Iterator[None]:
        """A checkpoint write that a second Ctrl-C does not cut: the interrupt comes right after it."""
        self.writing = True
        try:
            yield
        finally:
            self.writing = False
        if self.interrupt_pending:
            raise InterruptedAfterWrite

    def install(self) -> GracefulStop:
        if _first is None and _early is not None:  # it came while the command was importing
            self._handle(_early, None)
        if _first is not None and self.signum is None:
            self.signum = _first  # a signal during start-up stops at the first safe point
        for signum in self.WATCHED:
            previous = signal.getsignal(signum)
            if signum == signal.SIGUSR2 and not callable(previous):
                continue  # only take part in preemption when someone (submitit) handles it
            self.previous[signum] = previous
            signal.signal(signum, self._handle)
        return self

    def uninstall(self) -> None:
        for signum, previous in self.previous.items():
            signal.signal(signum, previous)
        self.previous.clear()

    def chained_handler(self) -> Callable[[int, FrameType | None], Any] | None:
        """The handler that was there before ours for the received signal, if it is a Python callable."""
        previous = self.previous.get(self.signum) if self.signum is not None else None
        while isinstance(getattr(previous, "__self__", None), GracefulStop):  # an outer one of ours: look past it
            previous = previous.__self__.previous.get(self.signum)
        if callable(previous) and previous not in (signal.default_int_handler,):
            return previous
        return None
