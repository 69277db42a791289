"""SAC (Haarnoja et al. 2018) with the automatic temperature of the follow-up paper (Haarnoja et al. 2018b).

Per gradient step on a batch (s, a, r, s', terminated), with a' ~ pi(.|s') and a~ ~ pi(.|s) drawn afresh:
    y           = reward_scale * r + gamma * (1 - terminated) * (min_i Q_targ_i(s', a') - alpha * log pi(a'|s'))
    critic loss = sum_i mean((Q_i(s, a) - y)^2)
    actor loss  = mean(alpha * log pi(a~|s) - min_i Q_i(s, a~))      (the critics' weights held constant)
    alpha loss  = -mean(log_alpha * (log pi(a~|s) + target_entropy))  (log pi detached; skipped for a fixed alpha)
then the soft update theta' <- tau * theta + (1 - tau) * theta' of the critics, every update. The policy is a
tanh-squashed Gaussian (networks.GaussianActor); it explores by sampling itself and evaluates with tanh(mean).
With n-step returns (algo.n_step) r = sum_{k<m} gamma^k r_{t+k}, s' = s_{t+m} and gamma^m replaces gamma; the
entropy term enters at s' only.
"""

from __future__ import annotations

import copy
import math
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from rl_cli.algorithms.base import Agent
from rl_cli.algorithms.networks import CriticEnsemble, GaussianActor, GaussianMode
from rl_cli.algorithms.normalizer import ObsNormalizer
from rl_cli.algorithms.optim import FlatAdam, flatten_parameters, soft_update
from rl_cli.algorithms.precision import matmul_precision
from rl_cli.replay.buffer import Batch
from rl_cli.training.rng import load_generator, save_generator


class Temperature(nn.Module):
    """log alpha as a learnable parameter (optimising the log keeps alpha positive)."""

    def __init__(self, init_alpha: float):
        super().__init__()
        self.log_alpha = nn.Parameter(torch.tensor([math.log(init_alpha)]))

    def forward(self) -> Tensor:
        return self.log_alpha.exp()


class SACAgent(Agent):
    METRICS: ClassVar[dict[str, str]] = {
        "critic_loss": "loss/critic", "actor_loss": "loss/actor", "q_mean": "q/mean",
        "target_q_mean": "q/target_mean", "alpha": "train/alpha", "alpha_loss": "loss/alpha",
        "entropy": "train/entropy",
    }

    def __init__(self, actor: GaussianActor, critic: CriticEnsemble, obs_normalizer: ObsNormalizer, *,
                 gamma: float, tau: float, lr_actor: float, lr_critic: float, lr_alpha: float,
                 init_alpha: float = 1.0, autotune: bool = True, target_entropy: float | None = None,
                 critic_weight_decay: float = 0.0, reward_scale: float = 1.0, grad_clip_norm: float | None = None,
                 device: str | torch.device = "cpu", seed: int = 0, compile: bool = False, precision: str = "fp32"):
        self.device = torch.device(device)
        self.matmuls = matmul_precision(self.device, precision)
        self.actor = actor.to(self.device)
        self.critic = critic.to(self.device)
        self.obs_normalizer = obs_normalizer.to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.temperature = Temperature(init_alpha).to(self.device)
        self.actor_opt = FlatAdam(self.actor, lr_actor, grad_clip_norm=grad_clip_norm)
        self.critic_opt = FlatAdam(self.critic, lr_critic, critic_weight_decay, grad_clip_norm)
        self.alpha_opt = FlatAdam(self.temperature, lr_alpha)
        self.critic_target_params = flatten_parameters(self.critic_target)
        self.gamma, self.tau, self.reward_scale, self.autotune = gamma, tau, reward_scale, autotune
        # the follow-up paper's heuristic: a target entropy of -|A|
        self.target_entropy = float(-actor.act_dim if target_entropy is None else target_entropy)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.updates = 0
        if compile:
            self.critic_loss = torch.compile(self.critic_loss)
            self.actor_loss = torch.compile(self.actor_loss)

    @property
    def alpha(self) -> Tensor:
        return self.temperature().detach()

    @torch.inference_mode()
    def act(self, obs: Tensor) -> Tensor:
        """tanh(mean): the deterministic action evaluation runs."""
        return self.actor.deterministic(self.obs_normalizer(obs))

    def policy_network(self) -> nn.Module:
        return GaussianMode(self.actor)

    @torch.inference_mode()
    def explore(self, obs: np.ndarray, step: int) -> np.ndarray:
        """A sample of the policy itself (no added noise), from the agent's generator."""
        obs_t = self.obs_normalizer(torch.as_tensor(obs, dtype=torch.float32, device=self.device))
        action, _ = self.actor.sample(obs_t, self.generator, with_log_prob=False)
        return action.cpu().numpy().astype(np.float32)

    @torch.no_grad()
    def td_target(self, rew: Tensor, next_obs: Tensor, terminated: Tensor, discount: Tensor | None = None) -> Tensor:
        """y = reward_scale * r + gamma * (1 - terminated) * (min_i Q_targ_i(s', a') - alpha log pi(a'|s')).

        n-step batches bring their own per-row ``discount`` gamma^m in place of gamma; the entropy term enters at
        the bootstrap state s_{t+m} only, as in SB3's NStepReplayBuffer and Tianshou.
        """
        next_action, next_log_prob = self.actor.sample(next_obs, self.generator)
        q_next = self.critic_target(next_obs, next_action).amin(dim=0) - self.alpha * next_log_prob
        gamma = self.gamma if discount is None else discount.unsqueeze(-1)
        return self.reward_scale * rew.unsqueeze(-1) + gamma * (1.0 - terminated.unsqueeze(-1)) * q_next

    def critic_loss(self, obs: Tensor, act: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        """sum_i mean((Q_i(s, a) - y)^2), and the mean Q for the logs."""
        q = self.critic(obs, act)
        return (q - y).pow(2).mean(dim=(1, 2)).sum(), q.detach().mean()

    def actor_loss(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """mean(alpha log pi(a~|s) - min_i Q_i(s, a~)) with a~ ~ pi(.|s); the critics' weights are constants.

        Returns the loss and log pi(a~|s) (for the temperature and the entropy log).
        """
        action, log_prob = self.actor.sample(obs, self.generator)
        q = self.critic.forward_frozen(obs, action).amin(dim=0)
        return (self.alpha * log_prob - q).mean(), log_prob

    def alpha_loss(self, log_prob: Tensor) -> Tensor:
        """-mean(log_alpha * (log pi + target_entropy)): alpha rises while the entropy is below its target."""
        return -(self.temperature.log_alpha * (log_prob.detach() + self.target_entropy)).mean()

    def update(self, batch: Batch) -> dict[str, Tensor]:
        """Critic, actor and temperature updates, then the soft update of the critics."""
        obs = self.obs_normalizer(batch.obs)
        next_obs = self.obs_normalizer(batch.next_obs)
        with self.matmuls():  # forwards only: backward and optimiser steps run outside autocast
            y = self.td_target(batch.rew, next_obs, batch.terminated, batch.discount)
            critic_loss, q_mean = self.critic_loss(obs, batch.act, y)
        self.critic_opt.step(critic_loss)
        with self.matmuls():
            actor_loss, log_prob = self.actor_loss(obs)
        self.actor_opt.step(actor_loss)
        metrics = {"critic_loss": critic_loss.detach(), "q_mean": q_mean, "target_q_mean": y.mean(),
                   "actor_loss": actor_loss.detach(), "entropy": -log_prob.detach().mean(), "alpha": self.alpha[0]}
        if self.autotune:
            alpha_loss = self.alpha_loss(log_prob)
            self.alpha_opt.step(alpha_loss)
            metrics["alpha_loss"] = alpha_loss.detach()
        soft_update(self.critic_target_params, self.critic_opt.params, self.tau)
        self.updates += 1
        return metrics

    def networks(self) -> list[nn.Module]:
        return [self.actor, self.critic, self.temperature]

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "temperature": self.temperature.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "obs_normalizer": self.obs_normalizer.state_dict(),
            "generator": save_generator(self.generator),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("actor", "critic", "critic_target", "temperature", "obs_normalizer"):
            getattr(self, name).load_state_dict(state[name])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        load_generator(self.generator, state["generator"])
        self.updates = int(state["updates"])
