"""Deterministic evaluation: the policy without noise on its own env, episode i reset with seed ``seed + i``.

Seeding every episode makes an evaluation a pure function of the policy (and its frozen normaliser), so it gives the
same result whenever and wherever it runs: during training, after a resume, or from rl-eval.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from rl_cli.agent import TD3Agent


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


def run_episodes(agent: TD3Agent, env: gym.Env, episodes: int, seed: int) -> EvalResult:
    returns, lengths = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, length, done = 0.0, 0, False
        while not done:
            obs_t = torch.as_tensor(obs, dtype=torch.float32, device=agent.device).unsqueeze(0)
            action = agent.act(obs_t)[0].cpu().numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            length += 1
            done = terminated or truncated
        returns.append(total)
        lengths.append(length)
    return EvalResult(returns, lengths)
