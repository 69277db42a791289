"""update_schedule=episode: the updates an episode earns are made at its end (the TD3 paper's and TD7's code)."""

from __future__ import annotations

import csv

import pytest

from rl_cli.commands.train import train
from rl_cli.config.schema import validate
from rl_cli.errors import ConfigError
from rl_cli.rundir.checkpoint import load

from .conftest import compose_cfg

# Pendulum's episodes are 200 steps: the first ends at step 200, 100 steps after learning_starts
RUN = ["env=pendulum", "total_steps=500", "learning_starts=100", "algo.batch_size=64", "eval.every=500",
       "eval.episodes=1", "log.every=50", "checkpoint.every=500", "log.progress=false", "threads=1"]


def updates_by_step(run_dir) -> dict[int, int]:
    with open(run_dir / "train.csv", newline="") as handle:
        return {int(row["step"]): int(row["updates"]) for row in csv.DictReader(handle)}


def test_episode_schedule_makes_each_episodes_updates_at_its_end(tmp_path):
    train(compose_cfg([*RUN, "update_schedule=episode"]), run_dir=tmp_path / "episode")
    train(compose_cfg(RUN), run_dir=tmp_path / "step")
    episode, step = updates_by_step(tmp_path / "episode"), updates_by_step(tmp_path / "step")
    # per step: one update per step after learning_starts
    assert step == {s: max(0, s - 100) for s in range(50, 501, 50)}
    # per episode: nothing until the episode's end, then the same count at once; the steps of the unfinished third
    # episode (401-500) are still owed when the run stops
    assert episode == {50: 0, 100: 0, 150: 0, 200: 100, 250: 100, 300: 100, 350: 100, 400: 300, 450: 300, 500: 300}
    owed = load(tmp_path / "episode" / "checkpoints" / "last.pt")["loop"]["update_credit"]
    assert owed == 100.0


def test_episode_schedule_with_several_envs_is_refused():
    with pytest.raises(ConfigError, match=r"^env.num_envs=2 is not allowed: must be 1 with update_schedule=episode"):
        validate(compose_cfg(["update_schedule=episode", "env.num_envs=2"]))
