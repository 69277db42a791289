"""Thread counts (rl_cli/training/threads.py): numbers that do not depend on them, and a default count that follows
the load.

The invariance cases are real runs on Pendulum with 256-256 networks (large enough for MKL to split the matrix
products between threads): eval.csv's bytes and train.csv's losses must be the same at 1, 2 and 3 threads, with
every switch, across a resume at another count, and when the count changes in the middle of a run.
"""

from __future__ import annotations

import csv
import itertools
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from rl_cli.training.threads import (
    DEFAULTS,
    SWITCH,
    ThreadGovernor,
    apply_thread_defaults,
    counts_invariant,
    on_one_thread,
    thread_defaults,
    threads_for_load,
    user_fixed_count,
)

from .conftest import RL_TRAIN, algo_options, compose_cfg, train_cli

# updates start at step 500: 300 updates per env are as telling as 500 (the first differing bit carries on to the
# end), TD7's (made at the episode ends 600 and 800) include a target copy, at 250, and the actor still acts for 300
# steps; from step 300 the TD7 invariance case cost 92 CPU s and the SAC one 59
SHORT = ["env=pendulum", "total_steps=800", "learning_starts=500", "eval.every=400", "eval.episodes=2",
         "log.every=100", "checkpoint.every=400", "log.progress=false"]
# each algorithm with its switches together (every switch is on in some case): the plain algorithms' paths are
# parts of these, so they have no case of their own (they cost 95 s of make test for no path the others miss)
SWITCHES = {
    "td3-layernorm-clip-norm-scale": ["algo=td3", "network.layer_norm=true", "algo.grad_clip_norm=0.5",
                                      "algo.obs_norm=true", "algo.reward_scale=0.1"],
    "sac-layernorm-clip-utd2-envs2": ["algo=sac", "network.layer_norm=true", "algo.grad_clip_norm=0.5",
                                      "algo.utd=2", "env.num_envs=2", "algo.obs_norm=true"],
    "ddpg-envs3-norm-scale": ["algo=ddpg", "env.num_envs=3", "algo.obs_norm=true", "algo.reward_scale=3.0"],
}
# make test-fast runs the cheapest case that catches the several-envs finding on AVX2 (acting without
# threads.on_one_thread fails it at 3 threads there: checked 2026-12-17; 27 s against the SAC case's 85); make test all
FAST = {"ddpg-envs3-norm-scale"}
# every other registered algorithm with its defaults (make test)
SWITCHES.update({f"{a}-defaults": [f"algo={a}"] for a in algo_options()
                 if not any(f"algo={a}" in switches for switches in SWITCHES.values())})


def losses(path: Path) -> list[dict[str, str]]:
    """train.csv rows without the columns that may differ between equal runs (thread count and timings)."""
    with open(path, newline="") as handle:
        return [{k: v for k, v in row.items() if k not in ("threads", "sps", "time_s")}
                for row in csv.DictReader(handle)]


def run(run_dir: Path, *args: str) -> Path:
    result = train_cli(*SHORT, *args, f"hydra.run.dir={run_dir}")
    assert result.returncode == 0, result.stderr[-2000:]
    return run_dir


def thread_column(run_dir: Path) -> list[int]:
    with open(run_dir / "train.csv", newline="") as handle:
        return [int(row["threads"]) for row in csv.DictReader(handle)]


# ---------------------------------------------------------------- what is set on import, and who decides


def test_defaults_apply_only_where_the_user_chose_nothing():
    assert thread_defaults({}) == {"MKL_CBWR": "AUTO,STRICT"} == DEFAULTS
    assert thread_defaults({"MKL_CBWR": "COMPATIBLE"}) == {}
    assert thread_defaults({"OMP_NUM_THREADS": "4", "OMP_WAIT_POLICY": "ACTIVE"}) == DEFAULTS
    assert thread_defaults({SWITCH: "0"}) == {}
    environ = {"OMP_WAIT_POLICY": "PASSIVE"}
    apply_thread_defaults(environ)
    assert environ == {"OMP_WAIT_POLICY": "PASSIVE", "MKL_CBWR": "AUTO,STRICT"}  # a wait policy is never touched


def test_importing_rl_cli_sets_strict_mkl_before_torch_loads():
    env = {k: v for k, v in os.environ.items() if k not in ("MKL_CBWR", SWITCH)}
    probe = "import os, rl_cli, torch; print(os.environ['MKL_CBWR'], torch.backends.mkl.is_available())"
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["AUTO,STRICT", "True"]


def test_only_strict_fp32_runs_may_change_their_thread_count():
    assert counts_invariant("fp32", {"MKL_CBWR": "AUTO,STRICT"})
    assert not counts_invariant("bf16", {"MKL_CBWR": "AUTO,STRICT"})
    assert not counts_invariant("fp32", {"MKL_CBWR": "AUTO"})
    assert not counts_invariant("fp32", {})
    assert user_fixed_count({"OMP_NUM_THREADS": "3"}) == "OMP_NUM_THREADS"
    assert user_fixed_count({"MKL_NUM_THREADS": "1"}) == "MKL_NUM_THREADS"
    assert user_fixed_count({}) is None


def test_the_users_choice_fixes_the_count(monkeypatch):
    from rl_cli.training.build import thread_count_fixed_by

    cpu = torch.device("cpu")
    assert thread_count_fixed_by(compose_cfg(["threads=2"]), cpu) == "threads="
    assert thread_count_fixed_by(compose_cfg(["precision=bf16"]), cpu) is not None
    assert thread_count_fixed_by(compose_cfg([]), torch.device("cuda")) == "device=cuda"
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    assert thread_count_fixed_by(compose_cfg([]), cpu) is None
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert thread_count_fixed_by(compose_cfg([]), cpu) == "OMP_NUM_THREADS"


# ---------------------------------------------------------------- the governor's rule


@pytest.mark.parametrize(("others", "cores", "most", "expected"), [
    (0.0, 2, 2, 2), (0.2, 2, 2, 2), (0.3, 2, 2, 1), (1.0, 2, 2, 1), (2.5, 2, 2, 1),
    (0.0, 4, 2, 2), (1.0, 4, 4, 3), (1.9, 4, 4, 2), (0.0, 2, 1, 1),
])
def test_threads_for_load_leaves_the_cores_other_processes_use(others, cores, most, expected):
    assert threads_for_load(others, cores, most) == expected


class ScriptedLoad:
    """(wall, machine CPU, own CPU) samples one second apart in which other processes use the scripted cores."""

    def __init__(self, others: list[float]):
        self.others = iter(others)
        self.wall = self.machine = 0.0

    def __call__(self) -> tuple[float, float, float]:
        sample = (self.wall, self.machine, 0.0)
        self.wall += 1.0
        self.machine += next(self.others, 0.0)
        return sample


def test_the_governor_steps_down_at_once_and_up_after_two_looks():
    counts: list[int] = []
    load = ScriptedLoad([0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0])
    governor = ThreadGovernor(2, cores=2, sample=load, set_threads=counts.append, clock=lambda: load.wall)
    seen = [governor.poll() for _ in range(9)]
    # looks see others at: 0 | 1 -> down | 1 | 0 (one look) | 0 -> up | 0 | 1 -> down | 0 | 1
    assert seen == [2, 1, 1, 1, 2, 2, 1, 1, 1]
    assert counts == [2, 1, 2, 1]


def test_a_fixed_governor_never_moves():
    counts: list[int] = []
    governor = ThreadGovernor(3, fixed=True, set_threads=counts.append)
    assert [governor.poll() for _ in range(5)] == [3] * 5 and counts == [3]


def test_the_governor_looks_only_when_a_look_is_due():
    looks = []

    def sample() -> tuple[float, float, float]:
        looks.append(1)
        return (0.0, 0.0, 0.0)

    governor = ThreadGovernor(2, cores=2, sample=sample, set_threads=lambda n: None, clock=lambda: 0.5)
    for _ in range(1000):
        governor.poll()
    assert len(looks) == 1  # the first sample only: half a second has not passed


def test_acting_runs_on_one_thread_and_the_count_comes_back():
    torch.set_num_threads(2)
    with on_one_thread():
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2
    with pytest.raises(RuntimeError), on_one_thread():
        raise RuntimeError("an error inside")
    assert torch.get_num_threads() == 2


# ---------------------------------------------------------------- numbers at any thread count (real runs)


@pytest.mark.parametrize("name", [pytest.param(n, marks=() if n in FAST else pytest.mark.slow) for n in SWITCHES])
def test_same_numbers_at_one_two_and_three_threads(name, tmp_path):
    runs = [run(tmp_path / f"t{t}", *SWITCHES[name], f"threads={t}") for t in (1, 2, 3)]
    reference = (runs[0] / "eval.csv").read_bytes()
    assert len(reference.splitlines()) == 3  # header, steps 400 and 800
    for other in runs[1:]:
        assert (other / "eval.csv").read_bytes() == reference, other.name
        assert losses(other / "train.csv") == losses(runs[0] / "train.csv"), other.name
    assert thread_column(runs[2])[0] == 3


# make test only (13 s of make test-fast): test-fast still runs at 1, 2 and 3 threads (the DDPG case above) and
# resumes exactly (test_resume's SIGKILL case)
@pytest.mark.slow
def test_a_resume_at_another_thread_count_continues_the_same_run(tmp_path):
    updating = ["algo=sac", "learning_starts=300"]  # updates before the checkpoint at step 400
    whole = run(tmp_path / "whole", *updating, "threads=1")
    first = tmp_path / "whole" / "checkpoints"
    step_400 = next(p for p in first.glob("step_*400.pt"))
    resumed = run(tmp_path / "resumed", *updating, "threads=3", f"resume={step_400}")
    assert (resumed / "eval.csv").read_bytes() == (whole / "eval.csv").read_bytes()
    assert losses(resumed / "train.csv") == losses(whole / "train.csv")


# make test only (15 CPU s of make test-fast's 365): test-fast keeps the fixed 1, 2 and 3 thread runs above
@pytest.mark.slow
def test_a_run_whose_thread_count_changes_midway_gives_the_same_numbers(tmp_path):
    """A governor scripted to move between 1, 2 and 3 threads on every look (as a changing load would make it)."""
    from rl_cli.training.build import build
    from rl_cli.training.loop import train_loop

    switches = ["algo=td3", "network.layer_norm=true", "algo.grad_clip_norm=0.5"]
    fixed = run(tmp_path / "fixed", *switches, "threads=2")
    cfg = compose_cfg([*SHORT, *switches])
    moving = tmp_path / "moving"
    moving.mkdir()
    components, settings = build(cfg, moving)
    counts: list[int] = []
    # others 2 -> 1 thread, then 0 twice -> 3, then 1 -> 2 (on a 3-core machine), over and over
    load = ScriptedLoad(list(itertools.chain.from_iterable(itertools.repeat([2.0, 0.0, 0.0, 1.0], 400))))

    def set_threads(n: int) -> None:
        counts.append(n)
        torch.set_num_threads(n)

    steps = itertools.count()
    components.threads = ThreadGovernor(3, cores=3, sample=load, set_threads=set_threads, interval_s=1.0,
                                        clock=lambda: next(steps) / 4)  # a look every fourth env step
    try:
        train_loop(components, settings)
    finally:
        components.close()
    assert {1, 2, 3} <= set(counts[1:]) and len(counts) > 50
    assert (moving / "eval.csv").read_bytes() == (fixed / "eval.csv").read_bytes()
    assert losses(moving / "train.csv") == losses(fixed / "train.csv")


@pytest.mark.slow
def test_the_default_steps_down_while_other_processes_load_the_cores(tmp_path):
    """rl-train with no thread setting beside two busy processes: it gives way to one thread, and its numbers
    are those of a fixed one-thread run."""
    cores = os.cpu_count() or 1
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(cores)]
    try:
        time.sleep(0.5)
        env = {k: v for k, v in os.environ.items()
               if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "HYDRA_FULL_ERROR", "MKL_CBWR", SWITCH)}
        out = subprocess.run([str(RL_TRAIN), *SHORT, "algo=td3", f"hydra.run.dir={tmp_path / 'shared'}"],
                             env=env, capture_output=True, text=True, timeout=600)
    finally:
        for burner in burners:
            burner.kill()
    assert out.returncode == 0, out.stderr[-2000:]
    assert "following the machine's load" in out.stdout
    if cores > 1:
        assert 1 in thread_column(tmp_path / "shared"), thread_column(tmp_path / "shared")
    alone = run(tmp_path / "one", "algo=td3", "threads=1")
    assert (tmp_path / "shared" / "eval.csv").read_bytes() == (alone / "eval.csv").read_bytes()


def test_thread_counts_past_what_they_can_mean_are_refused():
    """More than twice the cores only waits; past THREADS_MAX MKL's strict mode gave other numbers (issue 43)."""
    from rl_cli.config.schema import THREADS_MAX, ConfigError, cores_available, most_threads, validate

    assert most_threads() == min(THREADS_MAX, max(4, 2 * cores_available()))
    validate(compose_cfg([f"threads={most_threads()}"]))
    with pytest.raises(ConfigError, match=rf"^threads={most_threads() + 1} is not allowed: must be an integer in "
                                          rf"\[1, {most_threads()}\]"):
        validate(compose_cfg([f"threads={most_threads() + 1}"]))


@pytest.mark.parametrize("activation", ["elu", "tanh", "gelu", "silu", "leaky_relu"])
def test_every_activation_gives_the_same_gradients_at_one_and_three_threads(activation):
    """A critic batch of [2, 256, 256] is more than torch's elementwise grain: split between 3 threads, a chunk's
    unaligned tail took the scalar path of exp/erf and gave other last bits (ELU's gradients differed) until the
    activations ran in pieces (rl_cli/algorithms/networks.py in_pieces)."""
    from rl_cli.algorithms.networks import Actor, CriticEnsemble

    before = torch.get_num_threads()
    grads = []
    try:
        for threads in (1, 3):
            torch.set_num_threads(threads)
            torch.manual_seed(0)
            critic, actor = CriticEnsemble(3, 1, [256, 256], 2, activation), Actor(3, 1, [512, 256], activation)
            obs = torch.randn(256, 3)
            (critic(obs, actor(obs)) ** 2).mean().backward()
            grads.append([p.grad for p in (*critic.parameters(), *actor.parameters())])
    finally:
        torch.set_num_threads(before)
    for one, three in zip(*grads, strict=True):
        assert torch.equal(one, three)
