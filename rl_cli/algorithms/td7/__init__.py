"""TD7 (Fujimoto et al. 2023, "For SALE: State-Action Representation Learning for Deep Reinforcement Learning"):
TD3 with SALE's learned embeddings, LAP prioritized replay, value clipping, target copies and policy checkpoints.
Its own networks (algo.*_hidden, algo.zs_dim); a network value other than the default is refused
(check), not silently dropped."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from rl_cli.algorithms.spec import AlgorithmSpec, OffPolicyConfig
from rl_cli.config.schema import Activation, NetworkConfig
from rl_cli.errors import ConfigError, require

if TYPE_CHECKING:
    import torch
    from omegaconf import DictConfig

    from rl_cli.algorithms.noise import ExplorationNoise
    from rl_cli.algorithms.td7.agent import TD7Agent


@dataclass
class TD7Config(OffPolicyConfig):
    """TD7's hyper-parameters (the authors' Hyperparameters class, sfujim/TD7 c1c280d TD7.py)."""

    agent: str = "td7"
    name: str = "td7"
    tau: float = 1.0  # targets copied every target_every updates (< 1 mixes them in instead)
    target_every: int = 250
    lr_encoder: float = 3e-4
    policy_delay: int = 2
    target_noise: float = 0.2
    target_noise_clip: float = 0.5
    zs_dim: int = 256
    encoder_hidden: int = 256
    critic_hidden: int = 256
    actor_hidden: int = 256
    encoder_activation: Activation = Activation.elu
    critic_activation: Activation = Activation.elu
    actor_activation: Activation = Activation.relu
    lap_alpha: float = 0.4  # priority = max(|TD|, lap_min_priority) ^ lap_alpha
    lap_min_priority: float = 1.0  # also where LAP's Huber loss turns linear
    policy_checkpoints: bool = True  # evaluate the best assessed policy (needs update_schedule=episode)
    checkpoint_episodes: int = 1  # training episodes that assess a policy
    checkpoint_episodes_late: int = 20  # ... once checkpoint_late_after updates are done
    checkpoint_late_after: int = 750_000
    checkpoint_reset_weight: float = 0.9  # the checkpoint's score is scaled by it then


WIDTH_KEYS = ("zs_dim", "encoder_hidden", "critic_hidden", "actor_hidden")  # and algo.*_activation


def check(cfg: DictConfig) -> None:
    algo = cfg.algo
    default = NetworkConfig()
    for key in ("hidden_sizes", "activation", "layer_norm"):  # TD7 builds its own networks: a change would be lost
        value = cfg.network[key]
        if (list(value) if key == "hidden_sizes" else value) != getattr(default, key):
            shown = getattr(value, "name", str(value).lower() if isinstance(value, bool) else value)
            own = ", ".join(f"algo.{name}" for name in WIDTH_KEYS)
            raise ConfigError(f"network.{key}={shown} is not read by algo=td7: its networks are set by {own} and "
                              "algo.*_activation")
    for key in ("target_every", "policy_delay", "zs_dim", "encoder_hidden", "critic_hidden", "actor_hidden",
                "checkpoint_episodes", "checkpoint_episodes_late"):
        require(algo[key] >= 1, f"algo.{key}", "an integer >= 1", algo[key])
    require(algo.lr_encoder > 0, "algo.lr_encoder", "> 0", algo.lr_encoder)
    require(algo.target_noise >= 0, "algo.target_noise", ">= 0 (0 turns smoothing off)", algo.target_noise)
    require(algo.target_noise_clip >= 0, "algo.target_noise_clip", ">= 0", algo.target_noise_clip)
    require(0 <= algo.lap_alpha <= 1, "algo.lap_alpha", "in [0, 1] (0: uniform draws)", algo.lap_alpha)
    require(algo.lap_min_priority > 0, "algo.lap_min_priority", "> 0", algo.lap_min_priority)
    require(algo.checkpoint_late_after >= 0, "algo.checkpoint_late_after", ">= 0", algo.checkpoint_late_after)
    require(0 <= algo.checkpoint_reset_weight <= 1, "algo.checkpoint_reset_weight", "in [0, 1]",
            algo.checkpoint_reset_weight)
    schedule = getattr(cfg.update_schedule, "name", cfg.update_schedule)
    if algo.policy_checkpoints and schedule != "episode":
        raise ConfigError(f"algo.policy_checkpoints=true needs update_schedule=episode (it assesses a policy over "
                          f"whole episodes between training bursts), not {schedule}: set "
                          "algo.policy_checkpoints=false to train every step")


def build(cfg: DictConfig, obs_dim: int, act_dim: int, device: torch.device,
          noise: ExplorationNoise | None) -> TD7Agent:
    from rl_cli.algorithms.normalizer import ObsNormalizer
    from rl_cli.algorithms.td7.agent import TD7Agent
    from rl_cli.algorithms.td7.networks import Encoder, SALEActor, SALECritics

    algo = cfg.algo
    encoder = Encoder(obs_dim, act_dim, algo.zs_dim, algo.encoder_hidden, algo.encoder_activation)
    actor = SALEActor(obs_dim, act_dim, algo.zs_dim, algo.actor_hidden, algo.actor_activation)
    critic = SALECritics(obs_dim, act_dim, algo.zs_dim, algo.critic_hidden, algo.n_critics, algo.critic_activation)
    return TD7Agent(
        encoder, actor, critic, ObsNormalizer(obs_dim, enabled=algo.obs_norm, clip=algo.obs_norm_clip),
        gamma=algo.gamma, tau=algo.tau, policy_delay=algo.policy_delay, target_noise=algo.target_noise,
        target_noise_clip=algo.target_noise_clip, target_every=algo.target_every, lr_actor=algo.lr_actor,
        lr_critic=algo.lr_critic, lr_encoder=algo.lr_encoder, lap_alpha=algo.lap_alpha,
        lap_min_priority=algo.lap_min_priority, policy_checkpoints=algo.policy_checkpoints,
        checkpoint_episodes=algo.checkpoint_episodes, checkpoint_episodes_late=algo.checkpoint_episodes_late,
        checkpoint_late_after=algo.checkpoint_late_after, checkpoint_reset_weight=algo.checkpoint_reset_weight,
        critic_weight_decay=algo.critic_weight_decay, reward_scale=algo.reward_scale,
        grad_clip_norm=algo.grad_clip_norm, device=device, seed=cfg.seed + 1, compile=cfg.compile, noise=noise,
        precision=cfg.precision,
    )


SPEC = AlgorithmSpec(agent="td7", config=TD7Config, check=check, build=build, sets_priorities=True,
                     width_keys=WIDTH_KEYS)
