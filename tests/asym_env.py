"""A small env with asymmetric action bounds and off-centre observations, for the export tests.

The bounds are neither symmetric nor around zero (one dimension is all negative), so a missing or wrong rescale to
the env's bounds shows; the observations sit far from zero with unequal scales, so the normaliser matters.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

LOW = np.array([-1.0, 0.5, -3.0], np.float32)
HIGH = np.array([2.0, 4.0, -1.25], np.float32)


class AsymmetricBoundsEnv(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
    action_space = gym.spaces.Box(LOW, HIGH, dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.normal(0.0, 1.0, 4)
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        return (np.array([5.0, -3.0, 0.0, 20.0]) + np.array([1.0, 0.2, 4.0, 7.0]) * self.state).astype(np.float32)

    def step(self, action):
        action = np.asarray(action, np.float64)
        target = np.array([0.3, 2.0, -2.0]) + 0.5 * np.tanh(self.state[:3])
        reward = -float(np.sum((action - target) ** 2)) - 0.1 * float(np.sum(self.state**2))
        self.state = 0.9 * self.state + 0.1 * np.concatenate([action, [action.sum()]]) + \
            self.np_random.normal(0.0, 0.05, 4)
        return self._obs(), reward, False, False, {}


gym.register("AsymmetricBounds-v0", entry_point=AsymmetricBoundsEnv, max_episode_steps=25)
