"""Real learning runs with stated seeds and budgets (slow; part of `make test`).

References measured with Stable-Baselines3 under the same settings on this kind of machine: TD3 -171 and DDPG -156
on Pendulum-v1 after 10k steps; TD3 holds InvertedPendulum-v5 at 1000 from 30k steps (seeds 0 and 1).
rl_cli's quick start (experiment=quickstart) reaches 1000 by 22.5k steps and holds it to 30k on seeds 0-4.
Each case is one command, e.g. for SAC: rl-train algo=sac env=pendulum seed=<s> total_steps=10000
learning_starts=1000 eval.every=10000 eval.episodes=10 'network.hidden_sizes=[64,64]' (the test runs seed 0).

They run in the pytest process (an xdist worker, beside the other tests) with torch's default thread count, which
since issue 20 changes no number (rl_cli/training/threads.py); the CPU kind does (AVX2 or AVX-512 kernels give
other last bits, tests/reference/README.md), so each run is a different draw on another kind of machine and the
thresholds keep a margin for that.

Where a cheaper setting learned as reliably, a case uses it (hand-checked on the AVX2 AMD EPYC, 10k steps, seeds
0-2; these runs are most of make test's CPU time): TD3 with batch 64 and 128-128 networks (-142 / -135 / -127; at
256-256 -112 / -136 / -137, and batch 64 took 3.8 CPU ms per update against 8.3-9.5 at 256), TD3 n_step=3 with them
(-149 / -135 / -122; at 256-256 -110 / -133 / -122), DDPG with batch 64 and 128-128 networks (-112 / -134 / -123;
at 256-256 -112 / -133 / -122) and SAC with 64-64 networks (-112 / -135 / -122; 4.1 against 12.6 ms). On seed 0, one
thread, interleaved beside two benchmark jobs, TD3 took 10.9 CPU s at 128-128 against 18.1-19.5 at 256-256 and DDPG
10.8-11.3 against 18.0-18.2 (2026-12-24, benchmarks/JOURNAL.md). TD7 keeps its
defaults because no cheaper setting held: with batch 64 it reached -367 at 5k on seed 0, with 64-wide layers it
held a -660 policy checkpoint from 4k to 10k steps on seed 2; at 5k steps 128-wide layers and embeddings gave -213 /
-139 / -322 and batch 128 -994 on seed 0 (2026-12-23). Nor did the others' alternatives: with 64-64
networks TD3 reached -113 / -135 / -641, DDPG -113 / -998 / -123 and TD3 n_step=3 -375 / -142 / -132; with batch 64
SAC fell to -397 on seed 0 (from -111 a step before). The quick start's cheaper preset is its own
(conf/experiment/quickstart.yaml).
"""

from __future__ import annotations

import fcntl

import pytest

from rl_cli.commands.train import train

from .conftest import algo_options, compose_cfg

pytestmark = pytest.mark.slow

PENDULUM = ["env=pendulum", "seed=0", "total_steps=10000", "learning_starts=1000", "eval.every=10000",
            "eval.episodes=10", "log.progress=false"]


# the longest run first: under pytest-xdist it then overlaps the rest of the suite (conftest orders slow first)
def test_quickstart_solves_inverted_pendulum(tmp_path):
    """make train's preset as it is (30k steps, the TD3 paper's learning rate and batch, updates from step 256):
    on an AMD EPYC (AVX2) seeds 0-4 first reached 1000 at 15k-22.5k steps and held it to 30k (seed 0 at 17.5k);
    the test runs seed 0 and asks for the solved return at the end, less a margin of one early fall in ten
    episodes for another CPU's rounding."""
    cfg = compose_cfg(["experiment=quickstart", "seed=0", "log.progress=false"])
    final = train(cfg, run_dir=tmp_path)
    rows = (tmp_path / "eval.csv").read_text().splitlines()[1:]
    returns = [float(row.split(",")[2]) for row in rows]
    assert int(rows[-1].split(",")[0]) == 30000
    assert final >= 900, f"TD3 on InvertedPendulum-v5 eval returns: {returns}"


@pytest.fixture(scope="session")
def one_step_td3(tmp_path_factory, worker_id) -> float:
    """One-step TD3's PENDULUM run, made once for the session and shared by the xdist workers (a file lock in the
    session's own temp root): test_pendulum_10k_steps checks it, the n-step test compares with it."""
    base = tmp_path_factory.getbasetemp()
    root = base if worker_id == "master" else base.parent  # the workers' common folder, new each session
    run = root / "td3_pendulum_10k"
    with open(root / "td3_pendulum_10k.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (root / "td3_pendulum_10k.final").exists():
            final = train(compose_cfg([*PENDULUM, "algo=td3", *SETTINGS["td3"]]), run_dir=run)
            (root / "td3_pendulum_10k.final").write_text(repr(final))
        return float((root / "td3_pendulum_10k.final").read_text())


# TD7 does about seven times TD3's work per update (65 against 9 ms on one thread of the AMD EPYC) and learns
# Pendulum sooner: its case runs 4k steps (3k updates). Evaluated every 500 steps to 5k, seeds 0, 1 and 2 held from
# 4k on what they ended with at 5k: -147, -238 and -149 (2026-12-23; 10k steps: -111 on seed 0). Its policy
# checkpoints evaluate the best assessed policy, so a lucky early episode can hold the checkpoint for a while (seed
# 0 kept one policy from 4k to 8k steps).
STEPS = {"td7": 4000}
# the cheaper settings of the module docstring
NARROW = ["network.hidden_sizes=[128,128]"]
SETTINGS = {"td3": ["algo.batch_size=64", *NARROW], "ddpg": ["algo.batch_size=64", *NARROW],
            "sac": ["network.hidden_sizes=[64,64]"]}


@pytest.mark.parametrize("algo", algo_options())
def test_pendulum_10k_steps(algo, tmp_path, request):
    steps = STEPS.get(algo, 10000)
    if algo == "td3":
        final = request.getfixturevalue("one_step_td3")
    else:
        budget = [o for o in PENDULUM if not o.startswith(("total_steps=", "eval.every="))]
        cfg = compose_cfg([*budget, f"total_steps={steps}", f"eval.every={steps}", f"algo={algo}",
                           *SETTINGS.get(algo, [])])
        final = train(cfg, run_dir=tmp_path)
    assert final >= -250, f"{algo} on Pendulum-v1 reached {final:.1f} after {steps} steps"


def test_td3_n_step_3_pendulum_10k_steps(one_step_td3, tmp_path):
    """3-step returns (algo.n_step=3) at TD3's case's settings, checked by hand for seeds 0, 1 and 2: -149, -135,
    -122 (one-step: -142, -135, -127). Compared with the one-step run of the same seed in the same session: an
    n-step path that fell back to one step would give that run's numbers exactly. (The window's sums and
    bootstraps are checked term by term in tests/test_nstep.py; at batch 256 n-step's -112 against one-step's
    -202 on seed 0 was one lucky seed, not a margin to test: seed 1 gave -133 against -135.)"""
    final = train(compose_cfg([*PENDULUM, "algo=td3", *SETTINGS["td3"], "algo.n_step=3"]), run_dir=tmp_path)
    assert final >= -180, f"TD3 with algo.n_step=3 on Pendulum-v1 reached {final:.1f} after 10k steps"
    assert final != one_step_td3, f"n-step {final!r} is one-step's {one_step_td3!r}: it fell back to one step"
