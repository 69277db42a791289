"""What every agent offers the rest of rl_cli. The loop, evaluation, logger and checkpoints use nothing else.

All actions live in the normalised action space [-1, 1]; a wrapper maps them to the env's bounds.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from rl_cli.algorithms.normalizer import ObsNormalizer
from rl_cli.replay.buffer import Batch, Priorities


class Agent(ABC):
    """An off-policy actor-critic agent.

    ``METRICS`` names the columns the agent adds to train.csv (in that order) with their TensorBoard tags: the
    per-update values ``update`` returns and the per-row values ``exploration_metrics`` returns.
    """

    METRICS: ClassVar[dict[str, str]]

    device: torch.device
    obs_normalizer: ObsNormalizer
    updates: int  # gradient updates so far

    @abstractmethod
    def act(self, obs: Tensor) -> Tensor:
        """The deterministic action for a batch of raw observations: what evaluation runs."""

    @abstractmethod
    def policy_network(self) -> nn.Module:
        """The deterministic policy on normalised observations, to [-1, 1]: ``act`` is it after the normaliser, and
        rl-eval, rl-export and ``load_policy`` run it (an algorithm whose policy needs more than its actor, an
        encoder say, returns a module that holds it). The agent's own modules, not copies."""

    @abstractmethod
    def explore(self, obs: np.ndarray, step: int) -> np.ndarray:
        """Actions to collect with after the warm-up, float32 [num_envs, act_dim] in [-1, 1]."""

    def episode_ended(self, mask: np.ndarray) -> None:
        """The envs where mask is True start a new episode (per-episode exploration state resets)."""
        return None

    def assess_episode(self, episode_return: float, length: int) -> bool:
        """A training episode that ended with updates owed, under update_schedule=episode: True makes them now (the
        TD3 paper's code), False lets them wait for a later episode end (TD7 assesses a policy over several)."""
        return True

    def exploration_metrics(self, step: int) -> dict[str, float]:
        """Values for the log row at ``step`` that do not come from updates (e.g. a noise scale)."""
        return {}

    @abstractmethod
    def update(self, batch: Batch) -> dict[str, Tensor]:
        """One gradient update; detached metric tensors, never read back from the device here."""

    def priorities(self) -> Priorities | None:
        """The last update's new replay priorities for its batch (replay=prioritized), or None: the loop hands them
        to the buffer, knowing nothing of how they were computed."""
        return None

    @abstractmethod
    def networks(self) -> list[nn.Module]:
        """The trained networks, checked for non-finite parameters before every checkpoint."""

    @abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything the agent's future depends on, apart from the exploration state."""

    @abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def exploration_state_dict(self) -> dict[str, Any]:
        """Exploration state kept outside the agent's own (a noise process), saved as the checkpoint's 'noise'."""
        return {}

    def load_exploration_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of exploration_state_dict."""
        return None
