"""An env with an unbounded action space, to check that rl-train refuses it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class UnboundedActionEnv(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, False, False, {}


gym.register("UnboundedAction-v0", entry_point=UnboundedActionEnv, max_episode_steps=10)


class EndlessEnv(UnboundedActionEnv):
    """Bounded actions but no time limit and no termination: an episode that never ends."""

    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


gym.register("Endless-v0", entry_point=EndlessEnv)


class NanRewardEnv(EndlessEnv):
    """A reward that is not a number: learning diverges, and an evaluation's return is NaN."""

    def step(self, action):
        return np.zeros(2, np.float32), float("nan"), False, False, {}


gym.register("NanReward-v0", entry_point=NanRewardEnv, max_episode_steps=20)
