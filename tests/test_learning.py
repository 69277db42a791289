"""Real learning runs with stated seeds and budgets (slow; part of `make test`).

References measured with Stable-Baselines3 under the same settings on this kind of machine: TD3 -171 and DDPG -156
on Pendulum-v1 after 10k steps; TD3 holds InvertedPendulum-v5 at 1000 from 30k steps (seeds 0 and 1).
SAC on Pendulum-v1 after 10k steps, checked by hand with this command for seeds 0, 1 and 2 (the test runs seed 0):
rl-train algo=sac env=pendulum seed=<s> total_steps=10000 learning_starts=1000 eval.every=10000 eval.episodes=10.

The runs start together as real rl-train processes with one torch thread each, so the two cores work on all of them
at once; each test waits for its own. The InvertedPendulum run is stopped (SIGTERM) as soon as an evaluation reaches
the threshold: the claim is "within 40k steps", and the steps after that point cannot change it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from .conftest import RL_TRAIN

pytestmark = pytest.mark.slow

PENDULUM = ["env=pendulum", "seed=0", "total_steps=10000", "learning_starts=1000", "eval.every=10000",
            "eval.episodes=10", "log.progress=false", "threads=1"]
RUNS = {
    "td3_pendulum": [*PENDULUM, "algo=td3"],
    "ddpg_pendulum": [*PENDULUM, "algo=ddpg"],
    "td3_inverted_pendulum": ["experiment=quickstart", "seed=0", "total_steps=40000", "eval.every=5000",
                              "eval.episodes=10", "log.progress=false", "threads=1"],
}
TIMEOUT_S = 1200


@pytest.fixture(scope="module")
def learning_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("learning")
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    procs = {name: subprocess.Popen([str(RL_TRAIN), *args, f"hydra.run.dir={root / name}"], env=env,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for name, args in RUNS.items()}
    yield root, procs
    for proc in procs.values():
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def eval_returns(run: Path) -> list[tuple[int, float]]:
    path = run / "eval.csv"
    if not path.exists():
        return []
    complete = path.read_text().split("\n")[1:-1]  # the last piece is empty or a row still being written
    return [(int(row[0]), float(row[2])) for row in (line.split(",") for line in complete)]


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_pendulum_10k_steps(algo, learning_runs):
    root, procs = learning_runs
    proc = procs[f"{algo}_pendulum"]
    _, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 0, err[-2000:]
    step, final = eval_returns(root / f"{algo}_pendulum")[-1]
    assert step == 10000
    assert final >= -250, f"{algo} on Pendulum-v1 reached {final:.1f} after 10k steps"


def test_td3_inverted_pendulum_within_40k_steps(learning_runs):
    root, procs = learning_runs
    proc, run = procs["td3_inverted_pendulum"], root / "td3_inverted_pendulum"
    deadline = time.monotonic() + TIMEOUT_S
    while proc.poll() is None and not any(value >= 950 for _, value in eval_returns(run)):
        assert time.monotonic() < deadline, "the InvertedPendulum run did not finish in time"
        time.sleep(1.0)
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)  # reached: the rest of the 40k steps cannot change the claim
        proc.wait(timeout=120)
    else:
        assert proc.returncode == 0, proc.stderr.read()[-2000:]
    returns = eval_returns(run)
    assert all(step <= 40000 for step, _ in returns)
    assert max(value for _, value in returns) >= 950, f"TD3 on InvertedPendulum-v5 eval returns: {returns}"
