"""The OpenMP wait policy rl_cli chooses before torch loads (rl_cli/threads.py), and that the user's choice wins."""

from __future__ import annotations

import os
import subprocess
import sys

from rl_cli.threads import DEFAULTS, SWITCH, WAIT_VARS, apply_thread_defaults, thread_defaults

# What an idle OpenMP worker does for half a second after a parallel matrix product, seen as the process's CPU
# time: a spinning worker burns about a core, a sleeping one nothing. Imports rl_cli first, as every entry point does.
IDLE_CPU_PROBE = """
import os, time
import rl_cli
import torch
torch.set_num_threads(2)
x = torch.randn(512, 512)
for _ in range(20):
    x @ x
cpu0, wall0 = time.process_time(), time.perf_counter()
time.sleep(0.5)
print(os.environ.get("OMP_WAIT_POLICY"), (time.process_time() - cpu0) / (time.perf_counter() - wall0))
"""


def _probe(extra: dict[str, str]) -> tuple[str, float]:
    env = {k: v for k, v in os.environ.items() if k not in (*WAIT_VARS, SWITCH)}
    out = subprocess.run([sys.executable, "-c", IDLE_CPU_PROBE], env={**env, **extra}, capture_output=True,
                         text=True, timeout=120, check=True)
    policy, busy = out.stdout.split()
    return policy, float(busy)


def test_defaults_apply_only_where_the_user_chose_nothing():
    assert thread_defaults({}) == {"OMP_WAIT_POLICY": "PASSIVE"}
    assert thread_defaults({"OMP_NUM_THREADS": "4"}) == DEFAULTS  # a thread count is not a wait policy
    for name in WAIT_VARS:
        assert thread_defaults({name: "1"}) == {}, name
    assert thread_defaults({SWITCH: "0"}) == {}
    assert thread_defaults({SWITCH: "1"}) == DEFAULTS


def test_apply_keeps_the_users_value():
    environ = {"OMP_WAIT_POLICY": "ACTIVE"}
    assert apply_thread_defaults(environ) == {}
    assert environ == {"OMP_WAIT_POLICY": "ACTIVE"}
    environ = {}
    apply_thread_defaults(environ)
    assert environ == {"OMP_WAIT_POLICY": "PASSIVE"}


def test_importing_rl_cli_makes_idle_torch_threads_sleep():
    """The policy reaches libgomp (set before torch loads): after a parallel product the process idles at ~0 CPU."""
    policy, busy = _probe({})
    assert policy == "PASSIVE"
    assert busy < 0.1, f"idle process used {busy:.0%} of a core"


def test_the_users_policy_wins_over_the_default():
    """OMP_WAIT_POLICY=ACTIVE from the user: the worker spins through the sleep (a whole core on a quiet machine,
    about half of one beside other work)."""
    policy, busy = _probe({"OMP_WAIT_POLICY": "ACTIVE"})
    assert policy == "ACTIVE"
    assert busy > 0.2, f"a spinning worker should keep a core busy, saw {busy:.0%}"


def test_the_switch_leaves_torchs_behaviour():
    policy, _ = _probe({SWITCH: "0"})
    assert policy == "None"
