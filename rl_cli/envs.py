"""Environment construction: gymnasium.make + action rescaling to [-1, 1], vectorised with same-step autoreset.

Same-step autoreset makes gymnasium put the true final observation of an ended episode in ``info["final_obs"]``
while the returned observation is already the first one of the next episode.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from rl_cli.schema import ConfigError


def make_env(env_id: str, kwargs: Mapping[str, Any] | None = None, max_episode_steps: int | None = None,
             render_mode: str | None = None) -> gym.Env:
    """One env whose actions are in [-1, 1]^act_dim; the wrapper rescales them to the env's own bounds."""
    extra: dict[str, Any] = dict(kwargs or {})
    if max_episode_steps is not None:
        extra["max_episode_steps"] = max_episode_steps
    if render_mode is not None:
        extra["render_mode"] = render_mode
    try:
        env = gym.make(env_id, **extra)
    except gym.error.Error as exc:
        raise ConfigError(f"env.id={env_id!r} cannot be made: {exc}") from exc
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        env.close()
        raise ConfigError(f"env.id={env_id!r} has a {type(space).__name__} action space: "
                          "DDPG/TD3 need a continuous (Box) action space")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        env.close()
        raise ConfigError(f"env.id={env_id!r} has an unbounded action space: finite low/high bounds are needed")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        env.close()
        raise ConfigError(f"env.id={env_id!r} needs a flat Box observation space, "
                          f"got {env.observation_space}")
    ones = np.ones(space.shape, dtype=np.float32)
    return gym.wrappers.RescaleAction(env, -ones, ones)


def make_vector_env(env_id: str, num_envs: int, kwargs: Mapping[str, Any] | None = None,
                    max_episode_steps: int | None = None) -> SyncVectorEnv:
    """num_envs copies stepped in lockstep in this process."""
    factory = partial(make_env, env_id, dict(kwargs or {}), max_episode_steps)
    return SyncVectorEnv([factory] * num_envs, autoreset_mode=AutoresetMode.SAME_STEP)
