"""The training loop: warm-up, act, step, store, update, log, evaluate, checkpoint. It builds nothing.

Step counters count env transitions summed over the vectorised envs. Reading order follows what happens per step.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rl_cli.build import Components, LoopSettings
from rl_cli.evaluation import run_episodes


def crossed(previous: int, current: int, every: int) -> bool:
    """True when the counter passed a multiple of ``every`` going from previous to current."""
    return current // every > previous // every


class MetricAverager:
    """Sums metric tensors between log rows without reading them back from the device on every step."""

    def __init__(self) -> None:
        self.sums: dict[str, Tensor] = {}
        self.counts: dict[str, int] = {}

    def add(self, metrics: dict[str, Tensor]) -> None:
        for key, value in metrics.items():
            self.sums[key] = self.sums[key] + value if key in self.sums else value.clone()
            self.counts[key] = self.counts.get(key, 0) + 1

    def pop(self) -> dict[str, float]:
        means = {key: float(total) / self.counts[key] for key, total in self.sums.items()}
        self.sums.clear()
        self.counts.clear()
        return means


class EpisodeTracker:
    """Per-env running return/length; collects finished episodes between log rows."""

    def __init__(self, num_envs: int):
        self.returns = np.zeros(num_envs)
        self.lengths = np.zeros(num_envs, dtype=np.int64)
        self.finished_returns: list[float] = []
        self.finished_lengths: list[int] = []
        self.episodes = 0

    def step(self, reward: np.ndarray, ended: np.ndarray) -> None:
        self.returns += reward
        self.lengths += 1
        for i in np.flatnonzero(ended):
            self.finished_returns.append(float(self.returns[i]))
            self.finished_lengths.append(int(self.lengths[i]))
            self.returns[i] = 0.0
            self.lengths[i] = 0
            self.episodes += 1

    def pop(self) -> dict[str, float | None]:
        row: dict[str, float | None] = {"episode_return": None, "episode_length": None}
        if self.finished_returns:
            row = {"episode_return": float(np.mean(self.finished_returns)),
                   "episode_length": float(np.mean(self.finished_lengths))}
        self.finished_returns.clear()
        self.finished_lengths.clear()
        return row


def collect_action(c: Components, s: LoopSettings, obs: np.ndarray, step: int) -> np.ndarray:
    """Uniform random actions during warm-up, then mu(s) + noise clipped to [-1, 1]."""
    shape = (obs.shape[0], c.envs.single_action_space.shape[0])
    if step < s.learning_starts:
        return c.warmup_rng.uniform(-1.0, 1.0, size=shape).astype(np.float32)
    obs_t = torch.as_tensor(obs, dtype=torch.float32, device=c.agent.device)
    action = c.agent.act(obs_t).cpu().numpy()
    return np.clip(action + c.noise.sample(step), -1.0, 1.0).astype(np.float32)


def checkpoint_state(c: Components, s: LoopSettings, counters: dict[str, Any]) -> dict[str, Any]:
    return {"agent": c.agent.state_dict(), "noise": c.noise.state_dict(), "counters": dict(counters),
            "config": s.config}


def train_loop(c: Components, s: LoopSettings) -> float:
    """Run to s.total_steps env steps and return the final deterministic eval return mean."""
    num_envs = c.envs.num_envs
    obs, _ = c.envs.reset(seed=s.seed)
    c.agent.obs_normalizer.update(torch.as_tensor(obs))
    episodes = EpisodeTracker(num_envs)
    averager = MetricAverager()
    step, update_credit = 0, 0.0
    best_return, last_eval_step, final_return = -math.inf, -1, math.nan
    started = log_clock = time.perf_counter()
    log_step, paused = 0, 0.0

    def counters() -> dict[str, Any]:
        return {"step": step, "updates": c.agent.updates, "episodes": episodes.episodes,
                "best_return": best_return}

    def evaluate() -> float:
        nonlocal best_return, last_eval_step, paused
        eval_started = time.perf_counter()
        result = run_episodes(c.agent, c.eval_env, s.eval_episodes, s.eval_seed)
        c.logger.log_eval(result.row(step, episodes.episodes))
        last_eval_step = step
        if result.return_mean > best_return:
            best_return = result.return_mean
            c.checkpointer.save_best(checkpoint_state(c, s, counters()))
        paused += time.perf_counter() - eval_started
        return result.return_mean

    while step < s.total_steps:
        action = collect_action(c, s, obs, step)
        next_obs, reward, terminated, truncated, info = c.envs.step(action)
        ended = np.logical_or(terminated, truncated)
        c.buffer.add(obs, action, reward, terminated, ended, info.get("final_obs"))
        c.agent.obs_normalizer.update(torch.as_tensor(next_obs))
        episodes.step(reward, ended)
        if ended.any():
            c.noise.reset(ended)
        obs = next_obs
        previous, step = step, step + num_envs

        if step > s.learning_starts:
            update_credit += s.utd * num_envs
            while update_credit >= 1.0:
                averager.add(c.agent.update(c.buffer.sample(s.batch_size)))
                update_credit -= 1.0

        if crossed(previous, step, s.log_every):
            now = time.perf_counter()
            sps = (step - log_step) / max(now - log_clock - paused, 1e-9)
            c.logger.log_train({"step": step, "updates": c.agent.updates, "episodes": episodes.episodes,
                                **episodes.pop(), **averager.pop(), "sigma": c.noise.sigma(step),
                                "sps": sps, "time_s": now - started})
            log_clock, log_step, paused = now, step, 0.0
        if crossed(previous, step, s.eval_every):
            final_return = evaluate()
        if crossed(previous, step, s.checkpoint_every):
            c.checkpointer.save_last(checkpoint_state(c, s, counters()))
        c.logger.log_progress(step)

    if last_eval_step != step:
        final_return = evaluate()
    c.checkpointer.save_last(checkpoint_state(c, s, counters()))
    return final_return
