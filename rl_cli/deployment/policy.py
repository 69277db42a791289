"""A checkpoint's deterministic policy as one module: raw observation in, env action out.

Training and rl-eval run the policy in three pieces: the observation normaliser, the actor in the normalised action
space [-1, 1] (TD3/DDPG ``mu(s)``, SAC ``tanh(mean)``), and gymnasium's ``RescaleAction`` wrapper to the env's own
bounds. ``PolicyModule`` is the three in one ``nn.Module`` (what rl-export writes); ``Policy`` wraps it for numpy.

    policy = rl_cli.load_policy("outputs/runs/<run-dir>")
    action = policy(obs)  # one observation or a batch [B, obs_dim], numpy in, numpy out
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor, nn

from rl_cli.algorithms.base import Agent


def rescale_constants(space: gym.spaces.Box) -> tuple[np.ndarray, np.ndarray]:
    """(gradient, intercept) of gymnasium's RescaleAction from [-1, 1] to ``space``: env action = (a - c) / g.

    The same arithmetic as ``gymnasium.wrappers.utils.rescale_box`` (float128 range, then the box's dtype), so the
    baked-in rescale gives the wrapper's actions to the last bit; tests compare it with the wrapper itself.
    """
    low, high = np.asarray(space.low), np.asarray(space.high)
    wide = getattr(np, "float128", np.float64)
    new_min, new_max = -np.ones(space.shape, np.float32), np.ones(space.shape, np.float32)
    gradient = np.ones_like(new_min, dtype=space.dtype)
    gradient[...] = (new_max - new_min) / (np.array(high, dtype=wide) - np.array(low, dtype=wide))
    intercept = gradient * -low + new_min
    return gradient.astype(np.float32), intercept.astype(np.float32)


class PolicyModule(nn.Module):
    """obs [B, obs_dim] float32 -> env action [B, act_dim] float32: normaliser, deterministic actor, rescale.

    It holds the agent's own normaliser and actor (not copies), so it computes exactly what ``agent.act`` does.
    """

    def __init__(self, agent: Agent, action_space: gym.spaces.Box):
        super().__init__()
        self.obs_normalizer = agent.obs_normalizer
        self.actor = agent.policy_network()  # TD3/DDPG mu(s), SAC tanh(mean)
        gradient, intercept = rescale_constants(action_space)
        self.register_buffer("gradient", torch.as_tensor(gradient, device=agent.device))
        self.register_buffer("intercept", torch.as_tensor(intercept, device=agent.device))

    def forward(self, obs: Tensor) -> Tensor:
        x = self.obs_normalizer(obs)
        return (self.actor(x) - self.intercept) / self.gradient


@dataclass
class PolicyInfo:
    """What a policy was trained on and where it comes from (rl-export writes it beside the exported file)."""

    algo: str
    env: str
    checkpoint: str
    step: int
    eval_return: float | None  # the last evaluation's mean return when the checkpoint was written
    eval_step: int | None
    obs_norm: bool
    obs_shape: list[int]
    obs_low: list[float]
    obs_high: list[float]
    action_shape: list[int]
    action_low: list[float]
    action_high: list[float]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class Policy:
    """Maps numpy observations (one [obs_dim] or a batch [B, obs_dim]) to env actions, float32, on ``device``."""

    def __init__(self, module: PolicyModule, info: PolicyInfo, device: torch.device):
        self.module, self.info, self.device = module.eval(), info, device

    @property
    def obs_dim(self) -> int:
        return self.info.obs_shape[0]

    def __call__(self, obs: Any) -> np.ndarray:
        x = np.array(obs, dtype=np.float32)  # a copy: reversed (negative strides) and read-only arrays work too
        if x.ndim not in (1, 2) or x.shape[-1] != self.obs_dim:
            raise ValueError(f"observation of shape {x.shape}: expected ({self.obs_dim},) or (batch, {self.obs_dim})")
        with torch.inference_mode():
            out = self.module(torch.as_tensor(x, device=self.device).reshape(-1, self.obs_dim))
        action = out.cpu().numpy()
        return action[0] if x.ndim == 1 else action

    def __repr__(self) -> str:
        i = self.info
        return f"Policy({i.algo} on {i.env}, step {i.step}, {self.device})"


def _last_eval(state: dict[str, Any]) -> tuple[float | None, int | None]:
    loop = state.get("loop", {})
    value, step = loop.get("final_return"), loop.get("last_eval_step")
    if value is None or not np.isfinite(float(value)) or step is None or int(step) < 0:
        return None, None
    return float(value), int(step)


def policy_from_checkpoint(path: Path, device: str = "cpu") -> Policy:
    """The policy of one checkpoint file, built as rl-eval builds it (same agent, same env spaces)."""
    from rl_cli.rundir.checkpoint import load_validated
    from rl_cli.training.build import build_policy, resolve_device
    from rl_cli.training.envs import make_env

    state = load_validated(path)
    config = state["config"]
    env_cfg = config["env"]
    env = make_env(env_cfg["id"], env_cfg.get("kwargs"), env_cfg.get("max_episode_steps"))
    try:
        obs_space, action_space = env.observation_space, env.env.action_space  # make_env's RescaleAction wraps
    finally:
        env.close()
    obs_dim, act_dim = obs_space.shape[0], action_space.shape[0]
    agent = build_policy(config, state["agent"], obs_dim, act_dim, device, source=path)
    eval_return, eval_step = _last_eval(state)
    info = PolicyInfo(
        algo=config["algo"]["name"], env=env_cfg["id"], checkpoint=str(path), step=int(state["counters"]["step"]),
        eval_return=eval_return, eval_step=eval_step, obs_norm=bool(config["algo"].get("obs_norm", False)),
        obs_shape=list(obs_space.shape), obs_low=obs_space.low.tolist(), obs_high=obs_space.high.tolist(),
        action_shape=list(action_space.shape), action_low=action_space.low.tolist(),
        action_high=action_space.high.tolist(),
    )
    return Policy(PolicyModule(agent, action_space), info, resolve_device(device))


def load_policy(path: str | Path, device: str = "cpu", checkpoint: str = "last") -> Policy:
    """A run directory (its checkpoints/<checkpoint>.pt: last, best or a file) or a .pt file -> its Policy."""
    from rl_cli.commands.evaluate import resolve_checkpoint

    target = Path(path)
    if target.is_dir():
        file, _ = resolve_checkpoint(str(target), checkpoint)
    else:
        file, _ = resolve_checkpoint(None, str(target))
    return policy_from_checkpoint(file, device)
