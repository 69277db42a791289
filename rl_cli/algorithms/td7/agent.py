"""TD7 agent (Fujimoto et al. 2023, "For SALE"; the authors' sfujim/TD7 c1c280d TD7.py, read term by term).

Per gradient step on a batch (s, a, r, s', terminated) drawn by LAP (replay=prioritized):
    encoder loss = mean((zsa(zs(s), a) - sg(zs(s')))^2)                       zs, zsa: the encoder being trained
    a~' = clip(pi_targ(s', zs_T(s')) + clip(N(0, target_noise), -c, c), -1, 1)
    y   = reward_scale * r + gamma * (1 - terminated) * clip(min_i Q_targ_i(s', a~', zsa_T, zs_T), lo, hi)
    critic loss = mean_B sum_i H(|Q_i(s, a, zsa_F, zs_F) - y|),   H(x) = x^2 / 2 if x < p_min else p_min * x
    priorities  = max(max_i |Q_i - y|, p_min) ^ alpha
and every policy_delay-th update: actor loss = -mean_{i,B} Q_i(s, pi(s, zs_F), zsa_F(pi), zs_F). Every target_every
updates: the targets take the networks' weights (tau = 1: a copy), the target encoder (_T) the fixed one (_F), the
fixed encoder the trained one, [lo, hi] the range of y seen so far, and the buffer's entry priority its current
largest. (With n-step returns gamma^m replaces gamma, as for TD3.)

Policy checkpoints (algo.policy_checkpoints): the loop trains at episode ends (update_schedule=episode); the agent
assesses its current policy over ``checkpoint_episodes`` training episodes first (``checkpoint_episodes_late``
once ``checkpoint_late_after`` updates are done, when the checkpoint's score is also scaled by
``checkpoint_reset_weight``). The assessment ends early, without a checkpoint, as soon as an episode's return is below
the checkpoint's score (its lowest assessed return); if it ends whole, the policy becomes the checkpoint with its
lowest return as the score. Either way the owed updates are then made. Evaluation and export run the checkpoint.

Exploration: pi(s, zs_F(s)) of the current actor plus the noise group's noise, clipped to [-1, 1].
"""

from __future__ import annotations

import copy
import math
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from rl_cli.algorithms.base import Agent
from rl_cli.algorithms.noise import ExplorationNoise, NoNoise
from rl_cli.algorithms.normalizer import ObsNormalizer
from rl_cli.algorithms.optim import FlatAdam, flatten_parameters, soft_update
from rl_cli.algorithms.precision import matmul_precision
from rl_cli.algorithms.td7.networks import Encoder, SALEActor, SALECritics, SALEPolicy
from rl_cli.replay.buffer import Batch, Priorities
from rl_cli.training.rng import load_generator, save_generator


def lap_huber(td: Tensor, min_priority: float) -> Tensor:
    """LAP's loss on absolute TD errors [n, B, 1]: x^2 / 2 below min_priority, min_priority * x above; summed over
    the critics, averaged over the batch (the authors' LAP_huber)."""
    return torch.where(td < min_priority, 0.5 * td.pow(2), min_priority * td).sum(dim=0).mean()


class TD7Agent(Agent):
    METRICS: ClassVar[dict[str, str]] = {
        "critic_loss": "loss/critic", "actor_loss": "loss/actor", "encoder_loss": "loss/encoder",
        "q_mean": "q/mean", "target_q_mean": "q/target_mean", "sigma": "train/sigma",
    }

    def __init__(self, encoder: Encoder, actor: SALEActor, critic: SALECritics, obs_normalizer: ObsNormalizer, *,
                 gamma: float, tau: float, policy_delay: int, target_noise: float, target_noise_clip: float,
                 target_every: int, lr_actor: float, lr_critic: float, lr_encoder: float, lap_alpha: float,
                 lap_min_priority: float, policy_checkpoints: bool, checkpoint_episodes: int,
                 checkpoint_episodes_late: int, checkpoint_late_after: int, checkpoint_reset_weight: float,
                 critic_weight_decay: float = 0.0, reward_scale: float = 1.0, grad_clip_norm: float | None = None,
                 device: str | torch.device = "cpu", seed: int = 0, compile: bool = False,
                 noise: ExplorationNoise | None = None, precision: str = "fp32"):
        self.device = torch.device(device)
        self.matmuls = matmul_precision(self.device, precision)
        self.noise = noise if noise is not None else NoNoise(1, actor.l3.out_features, seed)
        self.encoder = encoder.to(self.device)
        self.actor = actor.to(self.device)
        self.critic = critic.to(self.device)
        self.obs_normalizer = obs_normalizer.to(self.device)
        frozen = {name: copy.deepcopy(module).requires_grad_(False) for name, module in (
            ("fixed_encoder", self.encoder), ("target_encoder", self.encoder), ("checkpoint_encoder", self.encoder),
            ("actor_target", self.actor), ("checkpoint_actor", self.actor), ("critic_target", self.critic))}
        self.fixed_encoder: Encoder = frozen["fixed_encoder"]
        self.target_encoder: Encoder = frozen["target_encoder"]
        self.checkpoint_encoder: Encoder = frozen["checkpoint_encoder"]
        self.actor_target: SALEActor = frozen["actor_target"]
        self.checkpoint_actor: SALEActor = frozen["checkpoint_actor"]
        self.critic_target: SALECritics = frozen["critic_target"]
        self.encoder_opt = FlatAdam(self.encoder, lr_encoder, grad_clip_norm=grad_clip_norm)
        self.actor_opt = FlatAdam(self.actor, lr_actor, grad_clip_norm=grad_clip_norm)
        self.critic_opt = FlatAdam(self.critic, lr_critic, critic_weight_decay, grad_clip_norm)
        self.flat = {name: flatten_parameters(module) for name, module in frozen.items()}
        self.gamma, self.tau, self.policy_delay, self.target_every = gamma, tau, policy_delay, target_every
        self.target_noise, self.target_noise_clip = target_noise, target_noise_clip
        self.lap_alpha, self.lap_min_priority = lap_alpha, lap_min_priority
        self.reward_scale = reward_scale
        self.policy_checkpoints = policy_checkpoints
        self.checkpoint_episodes_late = checkpoint_episodes_late
        self.checkpoint_late_after, self.checkpoint_reset_weight = checkpoint_late_after, checkpoint_reset_weight
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.updates = 0
        # value clipping: [target_min, target_max] clips the targets' Q, the range of y seen up to the last copy
        self.seen_min = torch.tensor(math.inf, device=self.device)
        self.seen_max = torch.tensor(-math.inf, device=self.device)
        self.target_min = torch.tensor(0.0, device=self.device)
        self.target_max = torch.tensor(0.0, device=self.device)
        # policy checkpoints: the assessment under way and the checkpoint's score
        self.episodes_per_assessment = checkpoint_episodes
        self.assessed_episodes = 0
        self.assessed_min_return = math.inf
        self.checkpoint_score = -math.inf
        self.last_priorities: Priorities | None = None
        acting = (self.checkpoint_encoder, self.checkpoint_actor) if policy_checkpoints else (self.fixed_encoder,
                                                                                               self.actor)
        self.evaluation_policy = SALEPolicy(*acting)
        if compile:  # same mathematics, fused kernels; costs compile time at the first updates
            self.encoder_loss = torch.compile(self.encoder_loss)
            self.critic_loss = torch.compile(self.critic_loss)
            self.actor_loss = torch.compile(self.actor_loss)

    @torch.inference_mode()
    def act(self, obs: Tensor) -> Tensor:
        """The evaluation action for raw observations: the checkpoint policy (the current one without checkpoints)."""
        return self.evaluation_policy(self.obs_normalizer(obs))

    def policy_network(self) -> nn.Module:
        return self.evaluation_policy

    def explore(self, obs: np.ndarray, step: int) -> np.ndarray:
        """pi(s, zs_F(s)) of the current actor + noise, clipped to [-1, 1]."""
        with torch.inference_mode():
            obs_t = self.obs_normalizer(torch.as_tensor(obs, dtype=torch.float32, device=self.device))
            action = self.actor(obs_t, self.fixed_encoder.zs(obs_t)).cpu().numpy()
        return np.clip(action + self.noise.sample(step), -1.0, 1.0).astype(np.float32)

    def episode_ended(self, mask: np.ndarray) -> None:
        self.noise.reset(mask)

    def exploration_metrics(self, step: int) -> dict[str, float]:
        return {"sigma": self.noise.sigma(step)}

    def networks(self) -> list[nn.Module]:
        return [self.encoder, self.actor, self.critic, self.checkpoint_actor, self.checkpoint_encoder]

    def assess_episode(self, episode_return: float, length: int) -> bool:
        """TD7's checkpoint assessment (maybe_train_and_checkpoint): True when it ends and the updates are due."""
        if not self.policy_checkpoints:
            return True
        self.assessed_episodes += 1
        self.assessed_min_return = min(self.assessed_min_return, episode_return)
        if self.assessed_min_return < self.checkpoint_score:  # worse than the checkpoint: stop assessing
            self.end_assessment()
            return True
        if self.assessed_episodes == self.episodes_per_assessment:
            self.checkpoint_score = self.assessed_min_return
            with torch.no_grad():
                self.flat["checkpoint_actor"].copy_(self.actor_opt.params)
                self.flat["checkpoint_encoder"].copy_(self.flat["fixed_encoder"])
            self.end_assessment()
            return True
        return False

    def end_assessment(self) -> None:
        self.assessed_episodes = 0
        self.assessed_min_return = math.inf

    def target_action(self, next_obs: Tensor, next_zs: Tensor) -> Tensor:
        """pi_targ(s', zs_T(s')) with clipped smoothing noise."""
        action = self.actor_target(next_obs, next_zs)
        if self.target_noise > 0:
            eps = torch.randn(action.shape, generator=self.generator, device=self.device)
            eps = (eps * self.target_noise).clamp(-self.target_noise_clip, self.target_noise_clip)
            action = (action + eps).clamp(-1.0, 1.0)
        return action

    @torch.no_grad()
    def td_target(self, rew: Tensor, next_obs: Tensor, terminated: Tensor, discount: Tensor | None = None) -> Tensor:
        """y = reward_scale * r + gamma * (1 - terminated) * clip(min_i Q_targ_i, target_min, target_max), [B, 1]."""
        next_zs = self.target_encoder.zs(next_obs)
        next_act = self.target_action(next_obs, next_zs)
        next_zsa = self.target_encoder.zsa(next_zs, next_act)
        q_next = self.critic_target(next_obs, next_act, next_zsa, next_zs).amin(dim=0)
        q_next = q_next.clamp(self.target_min, self.target_max)
        gamma = self.gamma if discount is None else discount.unsqueeze(-1)
        return self.reward_scale * rew.unsqueeze(-1) + gamma * (1.0 - terminated.unsqueeze(-1)) * q_next

    def encoder_loss(self, obs: Tensor, act: Tensor, next_obs: Tensor) -> Tensor:
        """mean((zsa(zs(s), a) - zs(s'))^2), the next embedding treated as a constant. Averaged row by row, then
        over the batch: one mean over all B * zs_dim elements would be split between threads (other last bits)."""
        with torch.no_grad():
            next_zs = self.encoder.zs(next_obs)
        return (self.encoder.zsa(self.encoder.zs(obs), act) - next_zs).pow(2).mean(dim=-1).mean()

    def critic_loss(self, obs: Tensor, act: Tensor, zsa: Tensor, zs: Tensor,
                    y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """LAP's Huber loss, the absolute TD errors [n, B, 1] and the mean Q for the logs."""
        q = self.critic(obs, act, zsa, zs)
        td = (q - y).abs()
        return lap_huber(td, self.lap_min_priority), td.detach(), q.detach().mean()

    def actor_loss(self, obs: Tensor, zs: Tensor) -> Tensor:
        """-mean over critics and batch of Q_i(s, pi(s, zs), zsa_F(zs, pi), zs); gradients reach the actor only."""
        action = self.actor(obs, zs)
        return -self.critic(obs, action, self.fixed_encoder.zsa(zs, action), zs, frozen=True).mean()

    def update(self, batch: Batch) -> dict[str, Tensor]:
        """One encoder and critic update, the delayed actor update, and every target_every updates the copies."""
        if self.updates == self.checkpoint_late_after:  # long runs: assess over more episodes, from a lower score
            self.checkpoint_score *= self.checkpoint_reset_weight
            self.episodes_per_assessment = self.checkpoint_episodes_late
        obs = self.obs_normalizer(batch.obs)
        next_obs = self.obs_normalizer(batch.next_obs)
        with self.matmuls():  # forwards only: backward and optimiser steps run outside autocast
            encoder_loss = self.encoder_loss(obs, batch.act, next_obs)
        self.encoder_opt.step(encoder_loss)
        with self.matmuls():
            y = self.td_target(batch.rew, next_obs, batch.terminated, batch.discount)
            with torch.no_grad():
                zs = self.fixed_encoder.zs(obs)
                zsa = self.fixed_encoder.zsa(zs, batch.act)
            critic_loss, td, q_mean = self.critic_loss(obs, batch.act, zsa, zs, y)
        self.critic_opt.step(critic_loss)
        self.seen_max = torch.maximum(self.seen_max, y.max())
        self.seen_min = torch.minimum(self.seen_min, y.min())
        self.updates += 1
        metrics = {"critic_loss": critic_loss.detach(), "encoder_loss": encoder_loss.detach(), "q_mean": q_mean,
                   "target_q_mean": y.mean()}
        if self.updates % self.policy_delay == 0:
            with self.matmuls():
                actor_loss = self.actor_loss(obs, zs)
            self.actor_opt.step(actor_loss)
            metrics["actor_loss"] = actor_loss.detach()
        copy_now = self.updates % self.target_every == 0
        if copy_now:
            self.copy_targets()
        priorities = td.amax(dim=0).squeeze(-1).clamp(min=self.lap_min_priority).pow(self.lap_alpha)
        self.last_priorities = Priorities(priorities, reset_max=copy_now)
        return metrics

    @torch.no_grad()
    def copy_targets(self) -> None:
        """Targets take the networks' weights (mixed by tau; 1: copied), the encoders shift by one, the value range
        seen becomes the clip of the targets' Q."""
        soft_update(self.flat["actor_target"], self.actor_opt.params, self.tau)
        soft_update(self.flat["critic_target"], self.critic_opt.params, self.tau)
        self.flat["target_encoder"].copy_(self.flat["fixed_encoder"])
        self.flat["fixed_encoder"].copy_(self.encoder_opt.params)
        self.target_min, self.target_max = self.seen_min.clone(), self.seen_max.clone()

    def priorities(self) -> Priorities | None:
        return self.last_priorities

    MODULES = ("encoder", "fixed_encoder", "target_encoder", "checkpoint_encoder", "actor", "actor_target",
               "checkpoint_actor", "critic", "critic_target", "obs_normalizer")
    OPTIMIZERS = ("encoder_opt", "actor_opt", "critic_opt")

    def state_dict(self) -> dict[str, Any]:
        return {
            **{name: getattr(self, name).state_dict() for name in (*self.MODULES, *self.OPTIMIZERS)},
            "generator": save_generator(self.generator),
            "updates": self.updates,
            "value_range": torch.stack([self.seen_min, self.seen_max, self.target_min, self.target_max]).cpu(),
            "assessment": {"episodes_per_assessment": self.episodes_per_assessment,
                           "assessed_episodes": self.assessed_episodes,
                           "assessed_min_return": self.assessed_min_return,
                           "checkpoint_score": self.checkpoint_score},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in (*self.MODULES, *self.OPTIMIZERS):
            getattr(self, name).load_state_dict(state[name])
        load_generator(self.generator, state["generator"])
        self.updates = int(state["updates"])
        seen_min, seen_max, target_min, target_max = state["value_range"].to(self.device)
        self.seen_min, self.seen_max, self.target_min, self.target_max = seen_min, seen_max, target_min, target_max
        assessment = state["assessment"]
        self.episodes_per_assessment = int(assessment["episodes_per_assessment"])
        self.assessed_episodes = int(assessment["assessed_episodes"])
        self.assessed_min_return = float(assessment["assessed_min_return"])
        self.checkpoint_score = float(assessment["checkpoint_score"])

    def exploration_state_dict(self) -> dict[str, Any]:
        return self.noise.state_dict()

    def load_exploration_state_dict(self, state: dict[str, Any]) -> None:
        self.noise.load_state_dict(state)
