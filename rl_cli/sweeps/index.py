"""Hydra callbacks: keep a readable index.csv at the root of every multirun sweep, and sum the sweep up at its end."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig

from rl_cli.analysis.run_reader import FAILURE_FILE, REFUSED_FILE, STOP_FILE, sweep_rows, write_sweep_index
from rl_cli.sweeps.stop_sweep import SweepWatcher
from rl_cli.training import graceful_stop as signals


@dataclass
class SweepSummary:
    """What rl-train -m prints last: how many jobs finished and failed, and where the index is."""

    index: Path | None
    counts: Counter = field(default_factory=Counter)
    failures: list[dict[str, Any]] = field(default_factory=list)
    signum: int | None = None  # the signal that stopped the sweep

    @property
    def failed(self) -> int:
        return sum(self.counts[status] for status in FAILED_STATUSES)

    def text(self) -> str:
        total = sum(self.counts.values())
        parts = ", ".join(f"{n} {status}" for status, n in sorted(self.counts.items()))
        index = self.index.absolute() if self.index is not None else "none (no job directory was made)"
        if self.signum is not None:
            return (f"sweep stopped by {signal.Signals(self.signum).name}: {total} jobs: {parts}; index: {index}; "
                    "the same command with resume=auto continues each job where it stopped")
        lines = [f"sweep: {total} jobs: {parts}; index: {index}"]
        lines += [f"  job {row['job']} {row['status']}: {row['error']}"
                  + (f" (log: {row['log']})" if row["log"] else "") for row in self.failures]
        return "\n".join(lines)


FAILED_STATUSES = ("failed", "refused", "unreadable", "mixed")
# A job directory is this sweep's when one of these was written after the sweep began, as the file system's clock
# tells (START_MARK, written at the start, beside the jobs): a sweep into a used directory sums up its own jobs only.
JOB_FILES = (".hydra/config.yaml", FAILURE_FILE, REFUSED_FILE, STOP_FILE, "eval.csv", "train.csv")
START_MARK = ".rl_cli.sweep_start"

_last_summary: SweepSummary | None = None
_watcher: SweepWatcher | None = None  # the running sweep's (this process is its parent)
_started_ns: int | None = None  # when it began: START_MARK's mtime (else this machine's clock), in ns


def take_sweep_summary() -> SweepSummary | None:
    """The summary of the multirun that just ended in this process (once), or None after a single run."""
    global _last_summary
    summary, _last_summary = _last_summary, None
    return summary


def sweep_running() -> bool:
    return _watcher is not None


def close_sweep_watcher() -> None:
    global _watcher
    if _watcher is not None:
        _watcher.close()
        _watcher = None


def written_since(job_dir: Path, since_ns: int) -> bool:
    """Whether this job directory was written by a sweep that began at ``since_ns``."""
    for name in JOB_FILES:
        with contextlib.suppress(OSError):
            if (job_dir / name).stat().st_mtime_ns >= since_ns:
                return True
    return False


def mark_sweep_start(sweep_dir: Path) -> int:
    """START_MARK's mtime, written now: the start on the clock that stamps the jobs' files (a shared file system's
    server on a cluster). This machine's clock where the sweep directory cannot be written (its launcher says so)."""
    marker = sweep_dir / START_MARK
    try:
        sweep_dir.mkdir(parents=True, exist_ok=True)
        marker.write_text(f"{os.getpid()}\n")
        return marker.stat().st_mtime_ns
    except OSError:
        return time.time_ns()


def _summarise(sweep_dir: Path) -> SweepSummary:
    """This sweep's jobs by status (the index lists every job directory there, earlier sweeps' too)."""
    index = _refresh_index(sweep_dir)
    try:
        rows = sweep_rows(sweep_dir)
    except Exception:
        rows = []
    if _started_ns is not None:
        rows = [row for row in rows if written_since(sweep_dir / row["dir"], _started_ns)]
    failures = [row for row in rows if row["status"] in FAILED_STATUSES]
    return SweepSummary(index, Counter(row["status"] for row in rows), failures, signals.first_signal())


def stopped_sweep_summary() -> SweepSummary | None:
    """The summary of a sweep that a signal ended before Hydra's end-of-sweep callback ran (the basic launcher)."""
    if _watcher is None or signals.first_signal() is None:
        return None
    sweep_dir = _watcher.sweep_dir
    close_sweep_watcher()
    return _summarise(sweep_dir)


def failed_sweep_summary() -> SweepSummary | None:
    """The summary of a sweep whose sweeper raised after its jobs ran (Optuna's best trial when every trial
    failed), so the jobs' failures are still listed; None when no job directory was made."""
    if _watcher is None:
        return None
    sweep_dir = _watcher.sweep_dir
    close_sweep_watcher()
    summary = _summarise(sweep_dir)
    return summary if sum(summary.counts.values()) else None


def _refresh_index(sweep_dir: Any) -> Path | None:
    try:
        return write_sweep_index(Path(str(sweep_dir)))
    except Exception as exc:  # an index must never fail a job or a sweep
        print(f"warning: could not write the sweep index in {sweep_dir}: {exc}", file=sys.stderr)
        return None


class SweepIndex(Callback):
    """Rewrites <sweep dir>/index.csv after every job (so a sweep cut short still has one) and at the end."""

    def on_job_end(self, config: DictConfig, job_return: Any = None, **kwargs: Any) -> None:
        if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
            _refresh_index(HydraConfig.get().sweep.dir)

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        """This process is the sweep's parent: a signal from now on stops the whole sweep (rl_cli.sweeps.stop_sweep)."""
        global _watcher, _started_ns
        close_sweep_watcher()
        _started_ns = mark_sweep_start(Path(str(config.hydra.sweep.dir)))
        _watcher = SweepWatcher(Path(str(config.hydra.sweep.dir)))

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        global _last_summary
        close_sweep_watcher()
        _last_summary = _summarise(Path(str(config.hydra.sweep.dir)))
