"""TD3 (Fujimoto et al. 2018), and DDPG as its configuration with one critic, no delay and no target smoothing."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from rl_cli.algorithms.spec import AlgorithmSpec, OffPolicyConfig
from rl_cli.errors import require

if TYPE_CHECKING:
    import torch
    from omegaconf import DictConfig

    from rl_cli.algorithms.noise import ExplorationNoise
    from rl_cli.algorithms.td3.agent import TD3Agent


@dataclass
class TD3Config(OffPolicyConfig):
    """TD3 hyper-parameters; DDPG is the same agent with n_critics=1, policy_delay=1, target_noise=0."""

    agent: str = "td3"
    name: str = "td3"
    policy_delay: int = 2
    target_noise: float = 0.2
    target_noise_clip: float = 0.5


def check(cfg: DictConfig) -> None:
    algo = cfg.algo
    require(algo.policy_delay >= 1, "algo.policy_delay", "an integer >= 1", algo.policy_delay)
    require(algo.target_noise >= 0, "algo.target_noise", ">= 0 (0 turns smoothing off)", algo.target_noise)
    require(algo.target_noise_clip >= 0, "algo.target_noise_clip", ">= 0", algo.target_noise_clip)


def build(cfg: DictConfig, obs_dim: int, act_dim: int, device: torch.device,
          noise: ExplorationNoise | None) -> TD3Agent:
    from rl_cli.algorithms.networks import Actor, CriticEnsemble
    from rl_cli.algorithms.normalizer import ObsNormalizer
    from rl_cli.algorithms.td3.agent import TD3Agent

    net, algo = cfg.network, cfg.algo
    hidden = list(net.hidden_sizes)
    actor = Actor(obs_dim, act_dim, hidden, net.activation, net.layer_norm)
    critic = CriticEnsemble(obs_dim, act_dim, hidden, algo.n_critics, net.activation, net.layer_norm)
    normalizer = ObsNormalizer(obs_dim, enabled=algo.obs_norm, clip=algo.obs_norm_clip)
    return TD3Agent(
        actor, critic, normalizer, gamma=algo.gamma, tau=algo.tau, policy_delay=algo.policy_delay,
        target_noise=algo.target_noise, target_noise_clip=algo.target_noise_clip, lr_actor=algo.lr_actor,
        lr_critic=algo.lr_critic, critic_weight_decay=algo.critic_weight_decay, reward_scale=algo.reward_scale,
        grad_clip_norm=algo.grad_clip_norm, device=device, seed=cfg.seed + 1, compile=cfg.compile, noise=noise,
        precision=cfg.precision,
    )


SPEC = AlgorithmSpec(agent="td3", config=TD3Config, check=check, build=build,
                     aliases=("rl_cli.agents.td3.TD3Agent",))
