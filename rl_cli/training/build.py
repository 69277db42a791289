"""cfg -> components. The only module that turns config into objects: components are named (algo.agent,
noise.kind), never given as class paths, so no config can name code."""

from __future__ import annotations

import random
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorEnv
from omegaconf import DictConfig, OmegaConf

from rl_cli.algorithms import agent_name, algorithm, algorithms
from rl_cli.algorithms.base import Agent
from rl_cli.algorithms.noise import NOISES, ExplorationNoise
from rl_cli.algorithms.precision import has_native_bf16
from rl_cli.config.schema import upgrade_saved_config
from rl_cli.errors import CheckpointError, ConfigError, first_line
from rl_cli.replay.buffer import REPLAYS, ReplayBuffer
from rl_cli.rundir.checkpoint import Checkpointer
from rl_cli.rundir.logs import RunLogger
from rl_cli.rundir.trackers import TrackerSet, make_trackers
from rl_cli.training.envs import make_env, make_render_env, make_vector_env, probe_env
from rl_cli.training.threads import ThreadGovernor, counts_invariant, torch_default_threads, user_fixed_count


@dataclass
class LoopSettings:
    """Plain numbers the loop needs; everything else it receives already built."""

    seed: int
    total_steps: int
    learning_starts: int
    batch_size: int
    utd: float
    updates_at_episode_end: bool  # update_schedule=episode: the updates earned in an episode, made at its end
    eval_every: int
    eval_episodes: int
    eval_seed: int
    checkpoint_every: int
    log_every: int
    config: dict[str, Any]


@dataclass
class Components:
    envs: VectorEnv
    eval_env: gym.Env
    agent: Agent
    buffer: ReplayBuffer
    warmup_rng: np.random.Generator
    logger: RunLogger
    checkpointer: Checkpointer
    threads: ThreadGovernor
    video_env: gym.Env | None = None  # renders the first eval episode when eval.record_video is on

    def close(self) -> None:
        self.logger.close()
        self.envs.close()
        self.eval_env.close()
        if self.video_env is not None:
            self.video_env.close()


def resolve_device(name: str) -> torch.device:
    name = str(getattr(name, "value", name))
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:  # torch's own message lists every backend it knows; one line says what rl_cli takes
        raise ConfigError(f"device={name!r} is not allowed: must be cpu, cuda (or cuda:N) or auto") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={name!r} is not available on this machine: use device=cpu or device=auto")
    return device


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def build_noise(cfg: DictConfig, num_envs: int, act_dim: int, seed: int) -> ExplorationNoise:
    """The noise process noise.kind names, with the option's own keys (validate has checked both)."""
    options = OmegaConf.to_container(cfg, resolve=True)
    kind = options.pop("kind")
    return NOISES[kind](num_envs=num_envs, act_dim=act_dim, seed=seed, **options)


def build_agent(cfg: DictConfig, obs_dim: int, act_dim: int, device: torch.device,
                noise: ExplorationNoise | None = None) -> Agent:
    """The agent of the algorithm that algo.agent names (the registry: rl_cli/algorithms/)."""
    agent = str(cfg.algo.get("agent", ""))
    if agent_name(agent) is None:
        raise ConfigError(f"algo.agent={agent!r} is not allowed: one of {', '.join(algorithms())}")
    return algorithm(agent).build(cfg, obs_dim, act_dim, device, noise)


def build_policy(config: dict[str, Any], agent_state: dict[str, Any], obs_dim: int, act_dim: int,
                 device: str = "cpu", source: Any = "the checkpoint") -> Agent:
    """A saved agent (weights and observation normaliser) from a checkpoint's config, for evaluation and export;
    a policy with a non-finite weight is refused (rl-eval would score it, rl-export refused it)."""
    # acting is fp32 in every precision (precision.py): only the updates use bf16
    cfg = OmegaConf.create({**upgrade_saved_config(config), "compile": False, "precision": "fp32"})
    agent = build_agent(cfg, obs_dim, act_dim, resolve_device(device))
    load_agent_state(agent, agent_state, source)
    policy = [agent.obs_normalizer, agent.policy_network()]
    if not all(bool(torch.isfinite(t).all()) for module in policy for t in module.state_dict().values()
               if t.is_floating_point()):
        raise CheckpointError(f"checkpoint {source} holds a policy with non-finite weights (NaN or inf): it "
                              "cannot be evaluated or exported")
    return agent


def load_agent_state(agent: Agent, agent_state: dict[str, Any], source: Any) -> None:
    """Load saved agent weights; keys or shapes that do not fit are one CheckpointError naming the file."""
    try:
        agent.load_state_dict(agent_state)
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        first = first_line(exc, 160)
        raise CheckpointError(f"checkpoint {source} does not fit this run's agent ({type(exc).__name__}: "
                              f"{first})") from exc


def available_memory() -> int | None:
    """Bytes the kernel says can be allocated without swapping (MemAvailable), or None where it does not say."""
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def check_n_step_fits(n_step: int, env: gym.Env) -> None:
    """A window longer than an episode cannot happen (it ends with the episode): refuse it instead of walking it."""
    limit = env.spec.max_episode_steps if env.spec is not None else None
    if limit is not None and n_step > limit:
        raise ConfigError(f"algo.n_step={n_step} is not allowed: must be <= {limit}, the length of "
                          f"{env.spec.id}'s episodes (a window ends with its episode)")


def check_buffer_fits(replay: type[ReplayBuffer], capacity: int, obs_dim: int, act_dim: int) -> None:
    """Refuse a replay buffer larger than the free memory before allocating it (the OOM killer gives no line)."""
    needed, free = replay.estimate_bytes(capacity, obs_dim, act_dim), available_memory()
    if free is not None and needed > free:
        raise ConfigError(f"algo.buffer_size={capacity} needs {needed / 2**30:.1f} GiB for {obs_dim}-dim "
                          f"observations, more than the {free / 2**30:.1f} GiB free: lower algo.buffer_size")


def build_thread_governor(cfg: DictConfig, device: torch.device) -> ThreadGovernor:
    """torch's thread count: the user's (or a launcher's share) when given, else one that follows the machine."""
    fixed_by = thread_count_fixed_by(cfg, device)
    governor = ThreadGovernor(cfg.threads or torch_default_threads(), fixed=fixed_by is not None)
    if fixed_by is None and governor.sample is not None:
        print(f"torch threads: {governor.describe()} (threads=N fixes the count)", flush=True)
    return governor


def thread_count_fixed_by(cfg: DictConfig, device: torch.device) -> str | None:
    """What keeps the thread count fixed, if anything: the user's choice, or numbers that would change with it
    (the defaults switched off, bf16's oneDNN kernels) or nothing to gain (a GPU run's CPU threads step envs)."""
    if cfg.threads is not None:
        return "threads="
    if user_fixed_count() is not None:
        return user_fixed_count()
    if device.type != "cpu":
        return f"device={device.type}"
    if not counts_invariant(cfg.precision):
        return "numbers that depend on the thread count"
    return None


def build_checkpointer(cfg: DictConfig, run_dir: Path) -> Checkpointer:
    return Checkpointer(run_dir, keep=cfg.checkpoint.keep, replay_buffer=cfg.checkpoint.replay_buffer)


def build(cfg: DictConfig, run_dir: Path, resume_step: int | None = None) -> tuple[Components, LoopSettings]:
    """Seed, then build envs, agent, buffer, noise, logger and checkpointer for one run (nothing touches disk;
    their state is a fresh run's until the loop's ``start_state`` loads a checkpoint into them).

    ``resume_step``: the step of the checkpoint the run continues, where its logs continue instead of starting empty.
    """
    device = resolve_device(cfg.device)
    threads = build_thread_governor(cfg, device)
    if cfg.precision == "bf16" and not has_native_bf16(device):
        print(f"warning: precision=bf16: this {device.type.upper()} has no native bf16 matrix units (AMX, "
              "AVX512-BF16): they are emulated and slower than fp32", file=sys.stderr)
    config = OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)
    trackers = TrackerSet(make_trackers(config.get("logger"), config))  # a missing package fails here, first
    seed_everything(cfg.seed)
    env_cfg = cfg.env
    kwargs = OmegaConf.to_container(env_cfg.kwargs, resolve=True)
    envs = make_vector_env(env_cfg.id, env_cfg.num_envs, kwargs, env_cfg.max_episode_steps)
    eval_env = make_env(env_cfg.id, kwargs, env_cfg.max_episode_steps)
    probe_env(eval_env, env_cfg.id, kwargs)
    check_n_step_fits(cfg.algo.get("n_step", 1), eval_env)
    obs_dim = int(np.prod(envs.single_observation_space.shape))
    act_dim = int(np.prod(envs.single_action_space.shape))
    noise = build_noise(cfg.noise, num_envs=env_cfg.num_envs, act_dim=act_dim, seed=cfg.seed + 3)
    agent = build_agent(cfg, obs_dim, act_dim, device, noise)
    replay = REPLAYS[cfg.replay.kind]
    check_buffer_fits(replay, cfg.algo.buffer_size, obs_dim, act_dim)
    buffer = replay(cfg.algo.buffer_size, obs_dim, act_dim, env_cfg.num_envs, device, seed=cfg.seed + 2,
                          n_step=cfg.algo.get("n_step", 1), gamma=cfg.algo.gamma)
    components = Components(
        envs=envs, eval_env=eval_env, agent=agent, buffer=buffer,
        warmup_rng=np.random.default_rng(cfg.seed + 4),
        logger=RunLogger(run_dir, cfg.total_steps, cfg.log.progress, resume_step,
                         metrics=type(agent).METRICS, trackers=trackers),
        checkpointer=build_checkpointer(cfg, run_dir),
        threads=threads,
        video_env=make_render_env(env_cfg.id, kwargs, env_cfg.max_episode_steps, cfg.eval.video_size)
        if cfg.eval.record_video else None,
    )
    settings = LoopSettings(
        seed=cfg.seed, total_steps=cfg.total_steps, learning_starts=cfg.learning_starts,
        batch_size=cfg.algo.batch_size, utd=cfg.algo.utd, updates_at_episode_end=cfg.update_schedule == "episode",
        eval_every=cfg.eval.every,
        eval_episodes=cfg.eval.episodes, eval_seed=cfg.seed + cfg.eval.seed_offset,
        checkpoint_every=cfg.checkpoint.every, log_every=cfg.log.every,
        config=OmegaConf.to_container(cfg, resolve=True, enum_to_str=True),
    )
    return components, settings
