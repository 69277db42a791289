"""How torch's CPU threads wait for work, chosen before torch loads, so that runs sharing a machine do not collapse.

torch's OpenMP runtime (libgomp) lets an idle thread spin for a while before it sleeps. A lone run gains a little
from that; two runs on the same cores spin while each other's threads hold the cores, and both collapse (measured
on a 2-core machine, TD3 on Hopper: 5-33 steps/s each against ~170 alone). With OMP_WAIT_POLICY=PASSIVE an idle
thread sleeps at once: a pair runs at ~97 steps/s each. benchmarks/contention.py measures it; RESULTS.md has the
figures, including what a lone run pays.

libgomp reads the variable once, when torch loads it, so rl_cli sets it on import (rl_cli/__init__.py), before any
of its modules imports torch; child processes (sweep jobs) inherit it. The thread count is not changed: it decides
the order of floating-point sums, and so the numbers a run produces.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, MutableMapping

# a user who sets any of these has chosen how threads wait; rl_cli leaves the choice alone
WAIT_VARS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")
# RL_CLI_THREAD_DEFAULTS=0 turns the defaults off (torch's own behaviour; benchmarks/contention.py's "before")
SWITCH = "RL_CLI_THREAD_DEFAULTS"
DEFAULTS = {"OMP_WAIT_POLICY": "PASSIVE"}


def thread_defaults(environ: Mapping[str, str]) -> dict[str, str]:
    """The variables rl_cli adds to ``environ``: none where the user chose a wait policy or turned them off."""
    if environ.get(SWITCH, "1") == "0" or any(name in environ for name in WAIT_VARS):
        return {}
    return dict(DEFAULTS)


def apply_thread_defaults(environ: MutableMapping[str, str] = os.environ) -> dict[str, str]:
    """Set the defaults in ``environ`` (the process environment); returns what was set."""
    chosen = thread_defaults(environ)
    environ.update(chosen)
    return chosen
