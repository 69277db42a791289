"""SAC (Haarnoja et al. 2018) with the learned temperature of the follow-up paper; it explores by sampling its
own policy, so its noise must be none."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from rl_cli.algorithms.spec import AlgorithmSpec, OffPolicyConfig
from rl_cli.errors import ConfigError, require

if TYPE_CHECKING:
    import torch
    from omegaconf import DictConfig

    from rl_cli.algorithms.noise import ExplorationNoise
    from rl_cli.algorithms.sac.agent import SACAgent


@dataclass
class SACConfig(OffPolicyConfig):
    """SAC hyper-parameters (the SAC papers' defaults)."""

    agent: str = "sac"
    name: str = "sac"
    lr_alpha: float = 3e-4
    init_alpha: float = 1.0
    autotune: bool = True  # learn alpha towards target_entropy; false keeps alpha = init_alpha
    target_entropy: float | None = None  # null: -|A| (the follow-up paper's heuristic)
    log_std_min: float = -5.0
    log_std_max: float = 2.0


def check(cfg: DictConfig) -> None:
    algo = cfg.algo
    for key in ("lr_alpha", "init_alpha"):
        require(algo[key] is not None and algo[key] > 0, f"algo.{key}", "> 0", algo[key])
    require(algo.log_std_min < algo.log_std_max, "algo.log_std_min", f"< algo.log_std_max ({algo.log_std_max})",
            algo.log_std_min)
    if cfg.noise.kind != "none":
        raise ConfigError(f"noise: {algo.name} explores by sampling its own policy, so exploration noise would be "
                          f"added on top of it (noise={cfg.noise.kind}): leave noise at its default for this "
                          "algorithm (noise=none)")


def build(cfg: DictConfig, obs_dim: int, act_dim: int, device: torch.device,
          noise: ExplorationNoise | None) -> SACAgent:
    """SAC samples its own policy to explore: ``noise`` (none, checked above) is not used."""
    from rl_cli.algorithms.networks import CriticEnsemble, GaussianActor
    from rl_cli.algorithms.normalizer import ObsNormalizer
    from rl_cli.algorithms.sac.agent import SACAgent

    net, algo = cfg.network, cfg.algo
    hidden = list(net.hidden_sizes)
    actor = GaussianActor(obs_dim, act_dim, hidden, net.activation, net.layer_norm, algo.log_std_min,
                          algo.log_std_max)
    critic = CriticEnsemble(obs_dim, act_dim, hidden, algo.n_critics, net.activation, net.layer_norm)
    normalizer = ObsNormalizer(obs_dim, enabled=algo.obs_norm, clip=algo.obs_norm_clip)
    return SACAgent(
        actor, critic, normalizer, gamma=algo.gamma, tau=algo.tau, lr_actor=algo.lr_actor, lr_critic=algo.lr_critic,
        lr_alpha=algo.lr_alpha, init_alpha=algo.init_alpha, autotune=algo.autotune,
        target_entropy=algo.target_entropy, critic_weight_decay=algo.critic_weight_decay,
        reward_scale=algo.reward_scale, grad_clip_norm=algo.grad_clip_norm, device=device, seed=cfg.seed + 1,
        compile=cfg.compile, precision=cfg.precision,
    )


SPEC = AlgorithmSpec(agent="sac", config=SACConfig, check=check, build=build,
                     aliases=("rl_cli.agents.sac.SACAgent",))
