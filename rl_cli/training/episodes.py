"""Deterministic evaluation: the policy without noise on its own env, episode i reset with seed ``seed + i``.

Seeding every episode makes an evaluation a pure function of the policy (and its frozen normaliser), so it gives the
same result whenever and wherever it runs: during training, after a resume, or from rl-eval.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from rl_cli.algorithms.base import Agent


@dataclass
class EvalResult:
    returns: list[float]
    lengths: list[int]

    @property
    def return_mean(self) -> float:
        return float(np.mean(self.returns))

    def row(self, step: int, episodes: int) -> dict[str, float | int]:
        returns = np.asarray(self.returns, dtype=np.float64)
        return {"step": step, "episodes": episodes, "return_mean": float(returns.mean()),
                "return_std": float(returns.std()), "return_min": float(returns.min()),
                "return_max": float(returns.max()), "length_mean": float(np.mean(self.lengths))}


# what on_step receives at each step: the observation and action tensors (unbatched), the reward, and whether the
# episode terminated there (not cut by its time limit)
StepHook = Callable[[torch.Tensor, torch.Tensor, float, bool], None]


def play_episode(agent: Agent, env: gym.Env, seed: int, on_frame: Callable[[np.ndarray], None] | None = None,
                 on_step: StepHook | None = None) -> tuple[float, int]:
    """One deterministic episode from ``env.reset(seed=seed)``; on_frame receives each rendered frame and on_step
    each step (benchmarks/mujoco/value_bias.py sets the critics beside the returns) if given."""
    obs, _ = env.reset(seed=seed)
    total, length, done = 0.0, 0, False
    if on_frame is not None:
        on_frame(env.render())
    while not done:
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=agent.device).unsqueeze(0)
        action_t = agent.act(obs_t)[0]
        obs, reward, terminated, truncated, _ = env.step(action_t.cpu().numpy())
        total += float(reward)
        length += 1
        done = terminated or truncated
        if on_frame is not None:
            on_frame(env.render())
        if on_step is not None:
            on_step(obs_t[0], action_t, float(reward), bool(terminated))
    return total, length


def run_episodes(agent: Agent, env: gym.Env, episodes: int, seed: int) -> EvalResult:
    played = [play_episode(agent, env, seed + i) for i in range(episodes)]
    return EvalResult([total for total, _ in played], [length for _, length in played])


def record_episode(agent: Agent, render_env: gym.Env, seed: int) -> tuple[list[np.ndarray], float]:
    """The frames (H, W, 3 uint8) of the episode seeded ``seed``: the same trajectory run_episodes scores."""
    frames: list[np.ndarray] = []
    total, _ = play_episode(agent, render_env, seed, on_frame=frames.append)
    return frames, total
