"""benchmarks/mujoco/reward_terms.py, a v5 episode's return by its terms and v4's reward on it: the arithmetic by
hand, and on a real Hopper-v5 run's checkpoint the episodes rl-eval scores."""

from __future__ import annotations

import importlib.util
import sys

import pytest

from rl_cli.commands.train import train

from .conftest import REPO, compose_cfg

SPEC = importlib.util.spec_from_file_location("reward_terms", REPO / "benchmarks" / "mujoco" / "reward_terms.py")
reward_terms = sys.modules.setdefault("reward_terms", importlib.util.module_from_spec(SPEC))
SPEC.loader.exec_module(reward_terms)


def test_v4_pays_no_contact_cost_and_the_healthy_reward_of_the_terminating_step():
    terms = {"reward_forward": 10.0, "reward_ctrl": -2.0, "reward_contact": -0.5, "reward_survive": 7.0}
    assert reward_terms.v4_return(14.5, terms, 5.0, terminated=True) == 14.5 + 0.5 + 5.0
    assert reward_terms.v4_return(14.5, terms, 5.0, terminated=False) == 14.5 + 0.5
    assert reward_terms.v4_return(3.0, {"reward_forward": 3.0}, 0.0, terminated=False) == 3.0  # HalfCheetah


@pytest.mark.parametrize(("task", "start"), [("Hopper-v5", 1.25), ("Ant-v5", 0.75)])
def test_torso_height_reads_the_root_bodys_height_of_planar_and_free_bodies(task, start):
    """After reset both stand at their model's start height (within the reset noise): a planar walker's height is
    qpos[1] (qpos[2] is its angle), a free body's qpos[2] (qpos[1] is its y)."""
    import gymnasium as gym

    env = gym.make(task)
    env.reset(seed=0)
    assert reward_terms.torso_height(env.unwrapped) == pytest.approx(start, abs=0.11)
    env.close()


def test_on_a_hopper_checkpoint_the_terms_add_up_to_rl_evals_returns(tmp_path):
    train(compose_cfg(["env=hopper", "algo=td3", "total_steps=300", "learning_starts=200", "algo.batch_size=64",
                       "eval.every=300", "eval.episodes=2", "checkpoint.every=300", "log.progress=false",
                       "threads=1"]), run_dir=tmp_path)
    _, results = reward_terms.measure(tmp_path / "checkpoints" / "last.pt", episodes=2)
    last_eval = (tmp_path / "eval.csv").read_text().splitlines()[-1].split(",")
    assert [r.seed for r in results] == [10000, 10001]
    assert sum(r.episode_return for r in results) / 2 == pytest.approx(float(last_eval[2]), rel=1e-9)
    for r in results:
        assert set(r.terms) == {"reward_forward", "reward_ctrl", "reward_survive"}
        assert sum(r.terms.values()) == pytest.approx(r.episode_return, abs=1e-6)
        assert r.terms["reward_survive"] == (r.length - 1 if r.terminated else r.length)  # v5: not on the last step
        assert r.v4 == pytest.approx(r.episode_return + (1.0 if r.terminated else 0.0))
        assert r.healthy_range == (0.7, float("inf")) and (r.end_height is None) == (not r.terminated)
    assert any(r.terminated for r in results)  # an untrained hopper falls within its 1000 steps
