"""A signal stops a whole sweep: the parent stops dispatching, asks every running job to checkpoint, and kills
what is left after a grace period; a job that runs in its own process leaves the terminal's process group (so
the parent is the one that decides) and stops when the parent dies.

The signal handlers only set a flag (rl_cli.training.graceful_stop); the work happens here, in a watcher thread of
the parent and a watcher thread of each job. Jobs are found by the lock each holds on its run directory
(rl_cli.rundir.directory), which names its pid; only the parent's own descendants are signalled. No torch here.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import sys
import threading
import time
from pathlib import Path

from rl_cli.rundir.directory import LOCK_NAME
from rl_cli.training import graceful_stop as signals

STOP_MARKER = ".rl_cli.stop"  # in the sweep dir: "the sweep was stopped by signal N"; a job that sees it never starts
SWEEP_PID_VAR = "RL_CLI_SWEEP_PID"  # the sweep's parent, for its jobs (inherited through every local launcher)
GRACE_VAR = "RL_CLI_STOP_GRACE_S"
GRACE_S = 120.0  # how long a job may take to write its stop checkpoint before the parent kills it
_POLL_S = 0.1


def _stat(pid: int) -> list[str] | None:
    """/proc/<pid>/stat's fields after the command name (field 3 on), or None when the process is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text.rsplit(")", 1)[1].split()


def _parent_of(pid: int) -> int | None:
    fields = _stat(pid)
    return int(fields[1]) if fields else None


def _start_time(pid: int) -> str | None:
    fields = _stat(pid)
    return fields[19] if fields and fields[0] != "Z" else None  # a zombie has ended


def is_descendant(pid: int, ancestor: int) -> bool:
    seen = 0
    while pid > 1 and seen < 64:
        parent = _parent_of(pid)
        if parent is None:
            return False
        if parent == ancestor:
            return True
        pid, seen = parent, seen + 1
    return False


def grace_s() -> float:
    try:
        return max(0.0, float(os.environ.get(GRACE_VAR, GRACE_S)))
    except ValueError:
        return GRACE_S


def running_jobs(sweep_dir: Path, parent: int) -> dict[int, Path]:
    """{pid: job dir} of the jobs that hold their run directory's lock now and descend from ``parent``."""
    found = {}
    for lock in Path(sweep_dir).glob(f"*/{LOCK_NAME}"):
        try:
            fd = os.open(lock, os.O_RDONLY)
        except OSError:
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
                continue  # nobody holds it: that job has ended
            except BlockingIOError:
                pass
            text = os.pread(fd, 32, 0).decode(errors="replace").strip()
        finally:
            os.close(fd)  # also drops a lock taken above
        if text.isdigit() and int(text) != parent and is_descendant(int(text), parent):
            found[int(text)] = lock.parent
    return found


def marker_signal(sweep_dir: Path) -> int | None:
    try:
        text = (Path(sweep_dir) / STOP_MARKER).read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else signal.SIGTERM


class SweepWatcher:
    """The parent's side: once a signal arrived, mark the sweep stopped, forward SIGTERM to each running job (once
    each, jobs that start late included) and SIGKILL the ones still running after the grace period."""

    def __init__(self, sweep_dir: Path):
        self.sweep_dir = Path(sweep_dir)
        self.pid = os.getpid()
        self.closed = threading.Event()
        self.killed: list[Path] = []
        with contextlib.suppress(OSError):  # a sweep dir that cannot be made is the launcher's one-line error
            (self.sweep_dir / STOP_MARKER).unlink(missing_ok=True)  # an earlier run of this sweep was stopped
        os.environ[SWEEP_PID_VAR] = str(self.pid)
        self.thread = threading.Thread(target=self._watch, name="rl_cli-sweep-stop", daemon=True)
        self.thread.start()

    def _watch(self) -> None:
        while signals.first_signal() is None:
            if self.closed.wait(_POLL_S):
                return
        signum = signals.first_signal()
        with contextlib.suppress(OSError):
            self.sweep_dir.mkdir(parents=True, exist_ok=True)
            (self.sweep_dir / STOP_MARKER).write_text(f"{signum}\n")
        asked: dict[int, float] = {}
        while not self.closed.is_set():
            now = time.monotonic()
            for pid, job in running_jobs(self.sweep_dir, self.pid).items():
                if pid not in asked:
                    asked[pid] = now
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGTERM)
                elif now - asked[pid] > grace_s():
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
                    print(f"warning: job {job.name} (pid {pid}) wrote no stop checkpoint within {grace_s():.0f} s "
                          f"({GRACE_VAR}): killed; its previous checkpoint stays valid", file=sys.stderr, flush=True)
                    self.killed.append(job)
                    asked[pid] = float("inf")
            self.closed.wait(0.2)

    def close(self) -> None:
        self.closed.set()
        self.thread.join(timeout=5)


class JobGuard:
    """The job's side. In a process of its own (joblib, submitit): take SIGTERM/SIGINT as flags from the first
    moment, leave the terminal's process group, and stop (checkpoint and exit) when the sweep's parent dies."""

    def __init__(self, sweep_dir: Path):
        self.sweep_dir = Path(sweep_dir)
        parent = os.environ.get(SWEEP_PID_VAR, "")
        self.parent = int(parent) if parent.isdigit() else None
        self.in_parent = self.parent is None or self.parent == os.getpid()
        # a job on another machine (SLURM, Ray) has no parent here to watch
        self.local = not self.in_parent and is_descendant(os.getpid(), self.parent)
        self.orphaned = False
        self.stop: signals.GracefulStop | None = None
        self.done = threading.Event()

    def __enter__(self) -> JobGuard:
        if self.in_parent:
            return self  # rl-train's own handlers are in place
        signals.reset()
        self.stop = signals.GracefulStop().install()
        if self.local:
            with contextlib.suppress(OSError):
                os.setsid()  # a Ctrl-C to the terminal's group reaches the parent only, which forwards it
            started = _start_time(self.parent)
            threading.Thread(target=self._watch_parent, args=(started,), daemon=True).start()
        return self

    def _watch_parent(self, started: str | None) -> None:
        while not self.done.wait(0.5):
            if _start_time(self.parent) != started:  # gone (or its pid reused)
                self.orphaned = True
                os.kill(os.getpid(), signal.SIGTERM)
                return

    def __exit__(self, *exc: object) -> None:
        self.done.set()
        if self.stop is not None:
            self.stop.uninstall()

    def stopped_before_start(self) -> int | None:
        """The signal that stopped the sweep before this job began, if any."""
        return signals.first_signal() or marker_signal(self.sweep_dir)
