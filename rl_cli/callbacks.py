"""Hydra callbacks: keep a readable index.csv at the root of every multirun sweep, and sum the sweep up at its end."""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig

from rl_cli.runs import sweep_rows, write_sweep_index


@dataclass
class SweepSummary:
    """What rl-train -m prints last: how many jobs finished and failed, and where the index is."""

    index: Path | None
    counts: Counter = field(default_factory=Counter)
    failures: list[dict[str, Any]] = field(default_factory=list)

    @property
    def failed(self) -> int:
        return self.counts["failed"] + self.counts["unreadable"] + self.counts["mixed"]

    def text(self) -> str:
        total = sum(self.counts.values())
        parts = ", ".join(f"{n} {status}" for status, n in sorted(self.counts.items()))
        index = self.index.absolute() if self.index is not None else "none (no job directory was made)"
        lines = [f"sweep: {total} jobs: {parts}; index: {index}"]
        lines += [f"  job {row['job']} {row['status']}: {row['error']}"
                  + (f" (log: {row['log']})" if row["log"] else "") for row in self.failures]
        return "\n".join(lines)


_last_summary: SweepSummary | None = None


def take_sweep_summary() -> SweepSummary | None:
    """The summary of the multirun that just ended in this process (once), or None after a single run."""
    global _last_summary
    summary, _last_summary = _last_summary, None
    return summary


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

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        global _last_summary
        sweep_dir = Path(str(config.hydra.sweep.dir))
        index = _refresh_index(sweep_dir)
        try:
            rows = sweep_rows(sweep_dir)
        except Exception:
            rows = []
        failures = [row for row in rows if row["status"] in ("failed", "unreadable", "mixed")]
        _last_summary = SweepSummary(index, Counter(row["status"] for row in rows), failures)
