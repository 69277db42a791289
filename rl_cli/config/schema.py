"""Typed config schemas, registered in Hydra's ConfigStore, and the value checks run before anything is built.

The YAML files in ``conf/`` extend these schemas through their defaults lists, so a wrong type or an unknown key is
caught by OmegaConf at composition time; ``validate`` then checks ranges and consistency.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
from dataclasses import dataclass, field, fields
from enum import Enum
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf, open_dict

from rl_cli.algorithms import agent_name, algorithm, algorithms
from rl_cli.errors import ConfigError, require


class Activation(str, Enum):
    relu = "relu"
    tanh = "tanh"
    elu = "elu"
    gelu = "gelu"
    silu = "silu"
    leaky_relu = "leaky_relu"


class Device(str, Enum):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class UpdateSchedule(str, Enum):
    """When the loop makes its updates: after every env step, or all of an episode's at its end (the TD3 paper's
    and TD7's code). The number of updates is the same."""

    step = "step"
    episode = "episode"


class Precision(str, Enum):
    """fp32 everywhere (the faithful default), or bf16 matrix products in the updates
    (rl_cli/algorithms/precision.py)."""

    fp32 = "fp32"
    bf16 = "bf16"


@dataclass
class NetworkConfig:
    hidden_sizes: list[int] = field(default_factory=lambda: [256, 256])
    activation: Activation = Activation.relu
    layer_norm: bool = False


@dataclass
class EnvConfig:
    name: str = MISSING
    id: str = MISSING
    kwargs: dict[str, Any] = field(default_factory=dict)
    num_envs: int = 1
    max_episode_steps: int | None = None


@dataclass
class GaussianNoiseConfig:
    kind: str = "gaussian"
    sigma: float = 0.1
    sigma_final: float | None = None
    decay_steps: int | None = None


@dataclass
class OUNoiseConfig(GaussianNoiseConfig):
    kind: str = "ou"
    sigma: float = 0.2
    theta: float = 0.15
    dt: float = 1.0


@dataclass
class NoNoiseConfig:
    kind: str = "none"
    sigma: float = 0.0


# noise.kind -> its schema (the builder maps the same names to rl_cli/algorithms/noise.py's classes)
NOISE_SCHEMAS = {"gaussian": GaussianNoiseConfig, "ou": OUNoiseConfig, "none": NoNoiseConfig}
# how older saved configs named a noise: its class path (noise._target_)
NOISE_ALIASES = {"rl_cli.noise.GaussianNoise": "gaussian", "rl_cli.noise.OrnsteinUhlenbeckNoise": "ou",
                 "rl_cli.noise.NoNoise": "none"}


@dataclass
class UniformReplayConfig:
    kind: str = "uniform"


@dataclass
class PrioritizedReplayConfig:
    kind: str = "prioritized"


# replay.kind -> its schema (the builder maps the same names to rl_cli/replay/buffer.py's classes)
REPLAY_SCHEMAS = {"uniform": UniformReplayConfig, "prioritized": PrioritizedReplayConfig}


@dataclass
class EvalConfig:
    every: int = 5000
    episodes: int = 10
    seed_offset: int = 10_000
    record_video: bool = False
    video_size: int = 160


@dataclass
class CheckpointConfig:
    every: int = 50_000
    keep: int = 2
    replay_buffer: bool = True


@dataclass
class LogConfig:
    every: int = 1000
    progress: bool = True


@dataclass
class TensorBoardConfig:
    """TensorBoard under <run dir>/tb is always written (the local source of truth); this option names it."""


@dataclass
class WandbConfig:
    project: str = "rl_cli"
    entity: str | None = None
    group: str | None = None  # null: the sweep directory's name for a sweep's jobs, none for a single run
    name: str | None = None  # null: the run directory's name
    tags: list[str] = field(default_factory=list)
    mode: str | None = None  # online | offline | disabled; null: W&B's own choice (WANDB_MODE, else online)


@dataclass
class MlflowConfig:
    tracking_uri: str | None = None  # null: MLflow's own (MLFLOW_TRACKING_URI, else its local default)
    experiment: str | None = None  # null: the sweep directory's name for a sweep's jobs, else rl_cli
    run_name: str | None = None  # null: the run directory's name


@dataclass
class LoggerConfig:
    """The trackers a run writes to (conf/logger/); each option sets one key, so options compose."""

    tensorboard: TensorBoardConfig | None = None
    wandb: WandbConfig | None = None
    mlflow: MlflowConfig | None = None


WANDB_MODES = ("online", "offline", "disabled")


@dataclass
class TrainConfig:
    algo: Any = MISSING  # typed by the chosen algorithm's schema (rl_cli/algorithms/<agent>/)
    noise: Any = MISSING
    replay: Any = MISSING  # typed by the chosen option's schema (REPLAY_SCHEMAS)
    network: NetworkConfig = MISSING
    env: EnvConfig = MISSING
    seed: int = 0
    device: Device = Device.auto
    threads: int | None = None
    precision: Precision = Precision.fp32
    compile: bool = False
    total_steps: int = 1_000_000
    learning_starts: int = 25_000
    update_schedule: UpdateSchedule = UpdateSchedule.step
    eval: EvalConfig = field(default_factory=EvalConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    log: LogConfig = field(default_factory=LogConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    resume: str | None = None


# Sweep job directories carry their overrides in the name, cut to stay well inside filesystem name limits (255).
JOB_DIRNAME_MAX = 200


def job_dirname(num: Any, overrides: str) -> str:
    """``<job num>_<overrides>``; '/' becomes '~' (no nesting), and a long name ends in a hash of the full one."""
    name = f"{num}_{overrides}".replace("/", "~")
    if len(name) <= JOB_DIRNAME_MAX:
        return name
    digest = hashlib.sha1(name.encode()).hexdigest()[:10]
    return f"{name[:JOB_DIRNAME_MAX - 11]}-{digest}"


# Keys that never change what a job computes stay out of its directory name, so that re-running a sweep with
# resume=auto (or other threads, logging, checkpointing or trackers) maps each job to the directory it already has.
NOT_IN_JOB_NAME = ("resume", "threads", "log", "checkpoint", "logger", "hydra")


def _override_key(override: Any) -> str:
    return str(override.key_or_group)


def _computes(key: str) -> bool:
    return not any(key == skip or key.startswith(f"{skip}.") or key.startswith(f"{skip}/")
                   for skip in NOT_IN_JOB_NAME)


@functools.lru_cache(maxsize=8)
def _swept_on_command_line(multirun_yaml: str, mtime_ns: int) -> frozenset[str]:
    """The keys swept by the command line that started the sweep (Hydra's basic sweeper saves it there)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    task = OmegaConf.select(OmegaConf.load(multirun_yaml), "hydra.overrides.task", default=None) or []
    parsed = OverridesParser.create().parse_overrides([str(o) for o in task])
    return frozenset(_override_key(o) for o in parsed if o.is_sweep_override())


def swept_keys(root: DictConfig) -> set[str] | None:
    """The keys this sweep varies: its sweeper's params (Optuna's search space) and the command line's sweeps;
    None where neither says (another sweeper, no multirun.yaml)."""
    params = OmegaConf.select(root, "hydra.sweeper.params", default=None)
    keys = {str(k).lstrip("+~") for k in params} if params else set()
    multirun = Path(str(OmegaConf.select(root, "hydra.sweep.dir", default="."))) / "multirun.yaml"
    if multirun.is_file():
        return keys | _swept_on_command_line(str(multirun), multirun.stat().st_mtime_ns)
    return keys or None


def job_name_overrides(root: DictConfig) -> list[str]:
    """The job's overrides of the swept keys that change what it computes (all such overrides when nothing is
    known to be swept); index.csv keeps the full list."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    task = [str(o) for o in (OmegaConf.select(root, "hydra.overrides.task", default=None) or [])]
    parsed = OverridesParser.create().parse_overrides(task)
    swept = swept_keys(root)
    chosen = [o for o in parsed if _computes(_override_key(o)) and (swept is None or _override_key(o) in swept)]
    if not chosen:  # a one-job "sweep" of fixed values: name it by them, as before
        chosen = [o for o in parsed if _computes(_override_key(o))]
    return sorted(o.input_line for o in chosen)


def _job_dirname_resolver(num: Any, *_old_args: Any, _root_: DictConfig) -> str:
    """``${job_dirname:${hydra.job.num}}``: the job number and its swept keys (older configs passed the full
    override_dirname as a second argument: ignored)."""
    return job_dirname(num, ",".join(job_name_overrides(_root_)))


def _by_task_resolver(task: str, values: dict[str, Any], default: Any) -> Any:
    """``${by_task:${env.name},{hopper: 1000},10000}``: a value a paper set per task (the presets), else its default."""
    return values.get(task, default)


def register_schemas() -> None:
    """Put the schemas where the YAML defaults lists look for them, and the resolvers it uses (idempotent)."""
    if not OmegaConf.has_resolver("job_dirname"):
        OmegaConf.register_new_resolver("job_dirname", _job_dirname_resolver)
    if not OmegaConf.has_resolver("by_task"):
        OmegaConf.register_new_resolver("by_task", _by_task_resolver)
    cs = ConfigStore.instance()
    # top-level names, not config groups: `rl-train --help` lists every group, and these are not choices
    cs.store(name="train_schema", node=TrainConfig)
    for spec in algorithms().values():
        cs.store(name=f"algo_schema_{spec.agent}", node=spec.config)
    for kind, node in NOISE_SCHEMAS.items():
        cs.store(name=f"noise_schema_{kind}", node=node)
    for kind, node in REPLAY_SCHEMAS.items():
        cs.store(name=f"replay_schema_{kind}", node=node)


# Above this many torch threads MKL's strict mode stopped giving threads=1's numbers: from 22 threads on a 2-core
# AVX2 EPYC (Pendulum, 256-256, batch 64), from 32 on another kind. More threads than cores only wait for each other.
THREADS_MAX = 16


def cores_available() -> int:
    """The cores this process may run on (a SLURM job's or a container's share, not the machine's)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS
        return os.cpu_count() or 1


def most_threads() -> int:
    return min(THREADS_MAX, max(4, 2 * cores_available()))




def _check_positive(cfg: DictConfig, key: str) -> None:
    value = OmegaConf.select(cfg, key)
    require(value is not None and value > 0, key, "> 0", value)


_DEFAULT_OPTION = {"algo": "td3", "noise": "gaussian", "replay": "uniform", "network": "mlp", "env": "hopper"}
# numpy's legacy global seed (np.random.seed) takes 0 .. 2**32 - 1; gymnasium's seeds must be >= 0.
SEED_MAX = 2**32 - 1
REQUIRED_GROUPS = ("algo", "noise", "replay", "network", "env")


def _float_leaves(node: Any, prefix: str = "") -> list[tuple[str, float]]:
    """Every float value in the config with its dotted key (env.kwargs aside: those belong to the env)."""
    if isinstance(node, dict):
        out = []
        for key, value in node.items():
            full = f"{prefix}.{key}" if prefix else str(key)
            if full != "env.kwargs":
                out += _float_leaves(value, full)
        return out
    if isinstance(node, list):
        return [leaf for i, v in enumerate(node) for leaf in _float_leaves(v, f"{prefix}[{i}]")]
    return [(prefix, node)] if isinstance(node, float) else []


def validate(cfg: DictConfig) -> None:
    """Check ranges and consistency of a composed config; raise ConfigError naming the first bad key."""
    for group in REQUIRED_GROUPS:
        if group not in cfg or OmegaConf.is_missing(cfg, group) or not isinstance(cfg[group], DictConfig):
            raise ConfigError(f"{group}: no {group} is selected (was it removed with ~{group}?): choose one, "
                              f"e.g. {group}={_DEFAULT_OPTION[group]}")
    plain = OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)
    for key, value in _float_leaves({k: v for k, v in plain.items() if k != "hydra"}):
        require(math.isfinite(value), key, "a finite number", value)
    require(0 <= cfg.seed <= SEED_MAX, "seed", f"an integer in [0, {SEED_MAX}]", cfg.seed)
    algo = cfg.algo
    for key in ("algo.lr_actor", "algo.lr_critic", "algo.batch_size", "algo.buffer_size", "algo.utd",
                "algo.reward_scale", "algo.obs_norm_clip", "total_steps", "eval.every", "eval.episodes",
                "checkpoint.every", "log.every", "env.num_envs"):
        _check_positive(cfg, key)
    require(0.0 <= algo.gamma < 1.0, "algo.gamma", "in [0, 1)", algo.gamma)
    require(0.0 < algo.tau <= 1.0, "algo.tau", "in (0, 1]", algo.tau)
    require(algo.n_critics >= 1, "algo.n_critics", "an integer >= 1", algo.n_critics)
    require(1 <= algo.get("n_step", 1) <= algo.buffer_size, "algo.n_step",
             f"an integer in [1, algo.buffer_size ({algo.buffer_size})] (1: one-step targets)", algo.get("n_step", 1))
    require(algo.critic_weight_decay >= 0, "algo.critic_weight_decay", ">= 0", algo.critic_weight_decay)
    if algo.grad_clip_norm is not None:
        require(algo.grad_clip_norm > 0, "algo.grad_clip_norm", "> 0 or null (off)", algo.grad_clip_norm)
    require(algo.batch_size <= algo.buffer_size, "algo.batch_size",
             f"<= algo.buffer_size ({algo.buffer_size})", algo.batch_size)
    require(algo.buffer_size >= 4 * cfg.env.num_envs, "algo.buffer_size",
             f">= 4 * env.num_envs ({4 * cfg.env.num_envs})", algo.buffer_size)
    agent = str(algo.get("agent", ""))
    require(agent in algorithms(), "algo.agent", f"one of rl_cli's algorithms: {', '.join(algorithms())}", agent)
    algorithm(agent).check(cfg)
    replay = cfg.replay.get("kind")
    require(replay in REPLAY_SCHEMAS, "replay.kind", f"one of {', '.join(REPLAY_SCHEMAS)}", replay)
    if replay == "prioritized" and not algorithm(agent).sets_priorities:
        raise ConfigError(f"replay=prioritized: {algo.name} sets no priorities, so every row would stay at the "
                          "first one: use replay=uniform with it")
    require(cfg.learning_starts >= 0, "learning_starts", ">= 0", cfg.learning_starts)
    require(cfg.learning_starts >= algo.batch_size, "learning_starts",
             f">= algo.batch_size ({algo.batch_size}) so the first batch is full", cfg.learning_starts)
    if cfg.update_schedule == UpdateSchedule.episode:
        require(cfg.env.num_envs == 1, "env.num_envs", "1 with update_schedule=episode (a burst per episode's end "
                 "of one env)", cfg.env.num_envs)
    require(cfg.checkpoint.keep >= 1, "checkpoint.keep", "an integer >= 1", cfg.checkpoint.keep)
    require(cfg.eval.seed_offset >= 0, "eval.seed_offset", ">= 0", cfg.eval.seed_offset)
    require(16 <= cfg.eval.video_size <= 2048, "eval.video_size", "in [16, 2048] pixels", cfg.eval.video_size)
    if cfg.threads is not None:
        most = most_threads()
        require(1 <= cfg.threads <= most, "threads", f"an integer in [1, {most}] or null (torch's default): at most "
                 f"twice the {cores_available()} cores here and {THREADS_MAX}, where a thread count still gives "
                 "threads=1's numbers", cfg.threads)
    wandb = OmegaConf.select(cfg, "logger.wandb", default=None)
    if wandb is not None and wandb.mode is not None:
        require(wandb.mode in WANDB_MODES, "logger.wandb.mode", f"one of {', '.join(WANDB_MODES)} or null",
                 wandb.mode)
    hidden = list(cfg.network.hidden_sizes)
    require(len(hidden) >= 1 and all(h >= 1 for h in hidden), "network.hidden_sizes",
             "a non-empty list of positive integers", hidden)
    noise = cfg.noise
    kind = noise.get("kind")
    require(kind in NOISE_SCHEMAS, "noise.kind", f"one of {', '.join(NOISE_SCHEMAS)}", kind)
    known = [f.name for f in fields(NOISE_SCHEMAS[kind])]
    if unknown := sorted(set(noise) - set(known)):
        raise ConfigError(f"noise.{unknown[0]}: noise={kind} has no such key (its keys: {', '.join(known)})")
    require(noise.sigma >= 0, "noise.sigma", ">= 0", noise.sigma)
    if "sigma_final" in noise and (noise.sigma_final is None) != (noise.decay_steps is None):
        raise ConfigError("noise.sigma_final and noise.decay_steps must be set together (or both null)")
    if "sigma_final" in noise and noise.sigma_final is not None:
        require(noise.sigma_final >= 0, "noise.sigma_final", ">= 0", noise.sigma_final)
        require(noise.decay_steps > 0, "noise.decay_steps", "> 0", noise.decay_steps)
    if "theta" in noise:
        require(noise.theta > 0, "noise.theta", "> 0", noise.theta)
        require(noise.dt > 0, "noise.dt", "> 0", noise.dt)
    if cfg.env.max_episode_steps is not None:
        require(cfg.env.max_episode_steps >= 1, "env.max_episode_steps", ">= 1 or null",
                 cfg.env.max_episode_steps)


def upgrade_saved_config(config: dict[str, Any]) -> dict[str, Any]:
    """A saved config as today's code reads it. Older ones named the agent and the noise by their class paths
    (algo._target_, none before SAC: TD3; noise._target_), had no n-step returns (one-step targets) and updated
    after every step."""
    upgraded = {"update_schedule": "step", "replay": {"kind": "uniform"}, **config}
    algo = config.get("algo")
    if isinstance(algo, dict):
        algo = dict(algo)
        if "agent" not in algo:
            saved = str(algo.pop("_target_", "rl_cli.agents.td3.TD3Agent"))
            algo = {"agent": agent_name(saved) or saved, **algo}  # a name no algorithm has is refused by the builder
        upgraded["algo"] = {**algo, "n_step": algo.get("n_step", 1)}
    noise = config.get("noise")
    if isinstance(noise, dict) and "kind" not in noise:
        saved = str(noise.get("_target_"))
        rest = {key: value for key, value in noise.items() if key != "_target_"}
        upgraded["noise"] = {"kind": NOISE_ALIASES.get(saved, saved), **rest}
    return upgraded


def upgrade_composed(cfg: DictConfig) -> DictConfig:
    """A config composed from an older run's saved .hydra/config.yaml (--config-path), named as today's."""
    plain = OmegaConf.to_container(cfg, resolve=False)
    upgraded = upgrade_saved_config(plain)
    if upgraded != plain:
        with open_dict(cfg):
            for key in ("update_schedule", "replay", "algo", "noise"):
                if key in upgraded:
                    cfg[key] = upgraded[key]
    return cfg


# Keys that must match between a checkpoint and the run that resumes it; the rest (total_steps, eval, log,
# checkpoint, device, threads, precision, compile, resume) may change.
RESUME_MUST_MATCH = ("seed", "algo", "network", "env", "noise", "replay", "learning_starts", "update_schedule")


def flatten(prefix: str, value: Any) -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for key, sub in value.items():
            out.update(flatten(f"{prefix}.{key}" if prefix else str(key), sub))
        return out
    return {prefix: value}


def check_resume_compatible(saved: dict[str, Any], current: dict[str, Any]) -> None:
    """Raise ConfigError naming the first key where the checkpoint's config and this run's config differ."""
    for section in RESUME_MUST_MATCH:
        old, new = flatten(section, saved.get(section)), flatten(section, current.get(section))
        for key in sorted(old.keys() | new.keys()):
            if old.get(key) != new.get(key):
                raise ConfigError(f"resume: the checkpoint was made with {key}={old.get(key)!r} but this run has "
                                  f"{key}={new.get(key)!r}; they must match to continue the run")
