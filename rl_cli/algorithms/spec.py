"""What an algorithm declares to the rest of rl_cli: its config, its checks and its builder (no torch here, so a
config error answers before torch loads; the builder imports the agent when it is called)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from omegaconf import MISSING

if TYPE_CHECKING:
    from omegaconf import DictConfig


@dataclass
class OffPolicyConfig:
    """The keys every algorithm here shares; each one's config adds its own (rl_cli/algorithms/<agent>/)."""

    agent: str = MISSING  # the algorithm that builds the agent (a registry name; ddpg is a td3 configuration)
    name: str = MISSING  # what logs, reports and exports call the configuration
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 256
    buffer_size: int = 1_000_000
    lr_actor: float = 3e-4
    lr_critic: float = 3e-4
    critic_weight_decay: float = 0.0
    n_critics: int = 2
    utd: float = 1.0
    obs_norm: bool = False
    obs_norm_clip: float = 10.0
    reward_scale: float = 1.0
    grad_clip_norm: float | None = None
    n_step: int = 1  # n-step returns: rewards summed over up to n steps, bootstrap with gamma^m


@dataclass(frozen=True)
class AlgorithmSpec:
    """One algorithm as the registry (rl_cli/algorithms/__init__.py) knows it."""

    agent: str  # the name configs and checkpoints carry (algo.agent)
    config: type  # its schema, a dataclass on OffPolicyConfig
    check: Callable[[DictConfig], None]  # its own range checks; validate() has run the shared ones
    build: Callable[..., Any]  # (cfg, obs_dim, act_dim, device, noise) -> Agent
    aliases: tuple[str, ...] = ()  # how older saved configs named it (their algo._target_ class path)
    sets_priorities: bool = False  # its updates hand priorities back (Agent.priorities): replay=prioritized works
    # the algo.* keys that set its networks' widths where it builds its own (the network group is then not read);
    # empty: the network group's hidden_sizes
    width_keys: tuple[str, ...] = ()
