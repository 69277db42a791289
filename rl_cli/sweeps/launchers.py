"""How many torch threads one job of a multirun may use, read from the Hydra launcher that started it.

Parallel jobs that each take every core oversubscribe the machine and all run slower; so a job with ``threads=null``
takes its share: cores // n_jobs under joblib, the CPUs it asked for under submitit or Ray.
"""

from __future__ import annotations

import os
from typing import Any


def _joblib_workers(n_jobs: int | None, cores: int) -> int:
    """joblib's meaning of n_jobs: -1 all cores, -2 all but one, and so on; None is one worker."""
    if n_jobs is None:
        return 1
    if n_jobs < 0:
        return max(1, cores + 1 + n_jobs)
    return max(1, n_jobs)


def threads_for_job(launcher: Any, cores: int | None = None) -> tuple[int | None, str]:
    """(threads, why) for a job started by ``launcher`` (the ``hydra.launcher`` node); (None, '') to keep torch's."""
    if launcher is None:
        return None, ""
    cores = cores or os.cpu_count() or 1
    target = str(launcher.get("_target_", ""))
    if target.endswith("JoblibLauncher"):
        workers = min(_joblib_workers(launcher.get("n_jobs"), cores), cores)
        return max(1, cores // workers), f"{cores} cores / {workers} parallel joblib jobs"
    if "hydra_submitit_launcher" in target and launcher.get("cpus_per_task"):
        return int(launcher.get("cpus_per_task")), "the job's cpus_per_task"
    if target.endswith("RayLauncher"):
        num_cpus = launcher.get("ray", {}).get("remote", {}).get("num_cpus")
        if num_cpus:
            return max(1, int(num_cpus)), "the Ray task's num_cpus"
    return None, ""
