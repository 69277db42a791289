"""Exploration noise in the normalised action space [-1, 1], one row per vectorised env.

Each process owns its numpy Generator, so the noise sequence follows from the seed alone. ``sigma`` may decay
linearly from ``sigma`` to ``sigma_final`` over ``decay_steps`` env steps.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class LinearSchedule:
    """sigma(step): from ``start`` to ``end`` linearly over ``steps``, then constant; constant when end is None."""

    def __init__(self, start: float, end: float | None = None, steps: int | None = None):
        self.start, self.end, self.steps = start, end, steps

    def __call__(self, step: int) -> float:
        if self.end is None or not self.steps:
            return self.start
        frac = min(1.0, max(0, step) / self.steps)
        return self.start + (self.end - self.start) * frac


class ExplorationNoise:
    """Base: ``sample(step)`` -> [num_envs, act_dim] float32, ``reset(mask)`` at episode ends."""

    def __init__(self, num_envs: int, act_dim: int, seed: int, sigma: float,
                 sigma_final: float | None = None, decay_steps: int | None = None):
        self.num_envs, self.act_dim = num_envs, act_dim
        self.schedule = LinearSchedule(sigma, sigma_final, decay_steps)
        self.rng = np.random.default_rng(seed)

    def sigma(self, step: int) -> float:
        return self.schedule(step)

    def sample(self, step: int) -> np.ndarray:
        raise NotImplementedError

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Forget per-episode state for the envs where mask is True (all when None)."""

    def state_dict(self) -> dict[str, Any]:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]


class GaussianNoise(ExplorationNoise):
    """Independent N(0, sigma^2) per step and action dimension."""

    def sample(self, step: int) -> np.ndarray:
        eps = self.rng.standard_normal((self.num_envs, self.act_dim))
        return (self.sigma(step) * eps).astype(np.float32)


class OrnsteinUhlenbeckNoise(ExplorationNoise):
    """Temporally correlated noise: x <- x + theta * (0 - x) * dt + sigma * sqrt(dt) * N(0, 1), per env."""

    def __init__(self, num_envs: int, act_dim: int, seed: int, sigma: float = 0.2, theta: float = 0.15,
                 dt: float = 1.0, sigma_final: float | None = None, decay_steps: int | None = None):
        super().__init__(num_envs, act_dim, seed, sigma, sigma_final, decay_steps)
        self.theta, self.dt = theta, dt
        self.state = np.zeros((num_envs, act_dim))

    def sample(self, step: int) -> np.ndarray:
        eps = self.rng.standard_normal((self.num_envs, self.act_dim))
        self.state = self.state - self.theta * self.state * self.dt + self.sigma(step) * np.sqrt(self.dt) * eps
        return self.state.astype(np.float32)

    def reset(self, mask: np.ndarray | None = None) -> None:
        if mask is None:
            self.state[:] = 0.0
        else:
            self.state[np.asarray(mask, dtype=bool)] = 0.0

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "state": torch.as_tensor(self.state.copy())}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.state = np.asarray(state["state"], dtype=np.float64).copy()


class NoNoise(ExplorationNoise):
    """Zero noise: the policy acts deterministically during collection too."""

    def __init__(self, num_envs: int, act_dim: int, seed: int, sigma: float = 0.0):
        super().__init__(num_envs, act_dim, seed, 0.0)

    def sample(self, step: int) -> np.ndarray:
        return np.zeros((self.num_envs, self.act_dim), dtype=np.float32)


# noise.kind -> its class (rl_cli/config/schema.py holds the same names' schemas)
NOISES: dict[str, type[ExplorationNoise]] = {"gaussian": GaussianNoise, "ou": OrnsteinUhlenbeckNoise, "none": NoNoise}
