"""TD3 agent; DDPG is the same agent with one critic, policy_delay=1 and no target smoothing.

Per gradient step on a batch (s, a, r, s', terminated):
    a~' = clip(mu_targ(s') + clip(N(0, target_noise), -c, c), -1, 1)     (skipped when target_noise == 0)
    y   = reward_scale * r + gamma * (1 - terminated) * min_i Q_targ_i(s', a~')
(with n-step returns, algo.n_step: r = sum_{k<m} gamma^k r_{t+k}, s' = s_{t+m} and gamma^m in place of gamma)
    critic loss = sum_i mean((Q_i(s, a) - y)^2)
and every policy_delay-th critic update: actor loss = -mean(Q_1(s, mu(s))), then the soft update of all targets
theta' <- tau * theta + (1 - tau) * theta'. ``update`` returns detached metric tensors and never syncs the device.

Exploration is deterministic policy plus noise: a = clip(mu(s) + noise, -1, 1), the noise process owned by the agent.
"""

from __future__ import annotations

import copy
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from rl_cli.algorithms.base import Agent
from rl_cli.algorithms.networks import Actor, CriticEnsemble
from rl_cli.algorithms.noise import ExplorationNoise, NoNoise
from rl_cli.algorithms.normalizer import ObsNormalizer
from rl_cli.algorithms.optim import FlatAdam, flatten_parameters, soft_update
from rl_cli.algorithms.precision import matmul_precision
from rl_cli.replay.buffer import Batch
from rl_cli.training.rng import load_generator, save_generator


class TD3Agent(Agent):
    METRICS: ClassVar[dict[str, str]] = {
        "critic_loss": "loss/critic", "actor_loss": "loss/actor", "q_mean": "q/mean",
        "target_q_mean": "q/target_mean", "sigma": "train/sigma",
    }

    def __init__(self, actor: Actor, critic: CriticEnsemble, obs_normalizer: ObsNormalizer, *,
                 gamma: float, tau: float, policy_delay: int, target_noise: float, target_noise_clip: float,
                 lr_actor: float, lr_critic: float, critic_weight_decay: float = 0.0,
                 reward_scale: float = 1.0, grad_clip_norm: float | None = None,
                 device: str | torch.device = "cpu", seed: int = 0, compile: bool = False,
                 noise: ExplorationNoise | None = None, precision: str = "fp32"):
        self.device = torch.device(device)
        self.matmuls = matmul_precision(self.device, precision)
        self.noise = noise if noise is not None else NoNoise(1, actor.out.out_features, seed)
        self.actor = actor.to(self.device)
        self.critic = critic.to(self.device)
        self.obs_normalizer = obs_normalizer.to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # one flat tensor per network: Adam, zeroing, clipping and the target update are one kernel each
        self.actor_opt = FlatAdam(self.actor, lr_actor, grad_clip_norm=grad_clip_norm)
        self.critic_opt = FlatAdam(self.critic, lr_critic, critic_weight_decay, grad_clip_norm)
        self.actor_target_params = flatten_parameters(self.actor_target)
        self.critic_target_params = flatten_parameters(self.critic_target)
        self.gamma, self.tau, self.policy_delay = gamma, tau, policy_delay
        self.target_noise, self.target_noise_clip = target_noise, target_noise_clip
        self.reward_scale = reward_scale
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.updates = 0  # critic updates so far; the actor updates on every policy_delay-th
        if compile:  # same mathematics, fused kernels; costs compile time at the first updates
            self.critic_loss = torch.compile(self.critic_loss)
            self.actor_loss = torch.compile(self.actor_loss)

    @torch.inference_mode()
    def act(self, obs: Tensor) -> Tensor:
        """Deterministic action mu(s) in [-1, 1] for a batch of raw observations."""
        return self.actor(self.obs_normalizer(obs))

    def policy_network(self) -> nn.Module:
        return self.actor

    def explore(self, obs: np.ndarray, step: int) -> np.ndarray:
        """mu(s) + noise, clipped to [-1, 1]."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        action = self.act(obs_t).cpu().numpy()
        return np.clip(action + self.noise.sample(step), -1.0, 1.0).astype(np.float32)

    def episode_ended(self, mask: np.ndarray) -> None:
        self.noise.reset(mask)

    def exploration_metrics(self, step: int) -> dict[str, float]:
        return {"sigma": self.noise.sigma(step)}

    def networks(self) -> list[nn.Module]:
        return [self.actor, self.critic]

    def target_action(self, next_obs: Tensor) -> Tensor:
        """mu_targ(s') with clipped smoothing noise (TD3); plain mu_targ(s') when target_noise == 0 (DDPG)."""
        action = self.actor_target(next_obs)
        if self.target_noise > 0:
            eps = torch.randn(action.shape, generator=self.generator, device=self.device)
            eps = (eps * self.target_noise).clamp(-self.target_noise_clip, self.target_noise_clip)
            action = (action + eps).clamp(-1.0, 1.0)
        return action

    @torch.no_grad()
    def td_target(self, rew: Tensor, next_obs: Tensor, terminated: Tensor, discount: Tensor | None = None) -> Tensor:
        """y = reward_scale * r + gamma * (1 - terminated) * min_i Q_targ_i(s', a~'), shape [B, 1].

        n-step batches bring their own per-row ``discount`` gamma^m in place of gamma (r is then the window's
        discounted reward sum and s' the observation m steps on).
        """
        q_next = self.critic_target(next_obs, self.target_action(next_obs)).amin(dim=0)
        gamma = self.gamma if discount is None else discount.unsqueeze(-1)
        return self.reward_scale * rew.unsqueeze(-1) + gamma * (1.0 - terminated.unsqueeze(-1)) * q_next

    def critic_loss(self, obs: Tensor, act: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        """sum_i mean((Q_i(s, a) - y)^2), and the mean Q for the logs."""
        q = self.critic(obs, act)
        return (q - y).pow(2).mean(dim=(1, 2)).sum(), q.detach().mean()

    def actor_loss(self, obs: Tensor) -> Tensor:
        """-mean Q_1(s, mu(s)); the critic's weights are treated as constants."""
        return -self.critic.q1_frozen(obs, self.actor(obs)).mean()

    def update(self, batch: Batch) -> dict[str, Tensor]:
        """One critic update, and the delayed actor + target update when it is due."""
        obs = self.obs_normalizer(batch.obs)
        next_obs = self.obs_normalizer(batch.next_obs)
        with self.matmuls():  # forwards only: backward and optimiser steps run outside autocast
            y = self.td_target(batch.rew, next_obs, batch.terminated, batch.discount)
            critic_loss, q_mean = self.critic_loss(obs, batch.act, y)
        self.critic_opt.step(critic_loss)
        self.updates += 1
        metrics = {"critic_loss": critic_loss.detach(), "q_mean": q_mean, "target_q_mean": y.mean()}
        if self.updates % self.policy_delay == 0:
            with self.matmuls():
                actor_loss = self.actor_loss(obs)
            self.actor_opt.step(actor_loss)
            soft_update(self.actor_target_params, self.actor_opt.params, self.tau)
            soft_update(self.critic_target_params, self.critic_opt.params, self.tau)
            metrics["actor_loss"] = actor_loss.detach()
        return metrics

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "obs_normalizer": self.obs_normalizer.state_dict(),
            "generator": save_generator(self.generator),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("actor", "critic", "actor_target", "critic_target", "obs_normalizer"):
            getattr(self, name).load_state_dict(state[name])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        load_generator(self.generator, state["generator"])
        self.updates = int(state["updates"])

    def exploration_state_dict(self) -> dict[str, Any]:
        return self.noise.state_dict()

    def load_exploration_state_dict(self, state: dict[str, Any]) -> None:
        self.noise.load_state_dict(state)
