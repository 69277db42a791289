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
