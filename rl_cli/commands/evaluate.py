"""rl-eval: score a saved policy on N deterministic seeded episodes, optionally rendering one to mp4.

    rl-eval run=outputs/runs/<run-dir> episodes=10 video=true
    rl-eval checkpoint=outputs/runs/<run-dir>/checkpoints/best.pt

The policy runs exactly as in training's evaluation (no noise, the saved observation normaliser, episode i reset
with seed ``seed + i``, by default the run's own eval seed), so with the same episode count it reproduces the
return logged in eval.csv at the checkpoint's step.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from rl_cli.config.messages import format_config_error, is_config_error
from rl_cli.config.paths import owning_run
from rl_cli.errors import CheckpointError, ConfigError, WriteError, os_error_line
from rl_cli.rundir.atomic import partial_beside


@dataclass
class EvalArgs:
    run: str | None = None  # a run directory; its checkpoints/<checkpoint>.pt is scored
    checkpoint: str = "last"  # last | best | a .pt file (alone, or relative to run)
    episodes: int = 10
    seed: int | None = None  # first episode's seed; default: the run's eval seed (seed + eval.seed_offset)
    video: bool = False  # also render episode 0 to an mp4 in <run>/eval/
    video_size: int = 480
    out: str | None = None  # JSON path; default <run>/eval/<checkpoint>_step<N>_<episodes>ep_seed<seed>.json
    device: str = "cpu"


DEVICES = ("cpu", "cuda", "auto")
SEED_MAX = 2**32 - 1
RESULT_KEYS = {"checkpoint", "step", "env", "algo", "seed", "episodes", "returns"}  # what every rl-eval JSON has
MAX_RESULT_BYTES = 64 * 2**20  # far above any result JSON; a larger file is not read to find out


def parse_key_values(argv: list[str], schema: type, doc: str) -> Any:
    """key=value arguments typed by a dataclass (rl-eval's, rl-export's); --help prints ``doc`` and the keys."""
    if any(arg in ("-h", "--help") for arg in argv):
        print(doc.strip())
        print("\nkeys: " + ", ".join(f"{k}={v}" for k, v in vars(schema()).items()))
        sys.exit(0)
    bad = [arg for arg in argv if "=" not in arg]
    if bad:
        raise ConfigError(f"{bad[0]!r}: arguments are key=value (keys: {', '.join(vars(schema()))})")
    merged = OmegaConf.merge(OmegaConf.structured(schema), OmegaConf.from_dotlist(argv))
    return OmegaConf.to_object(merged)


def parse_args(argv: list[str]) -> EvalArgs:
    """key=value arguments, typed and checked against EvalArgs."""
    args: EvalArgs = parse_key_values(argv, EvalArgs, __doc__ or "")
    if args.episodes < 1:
        raise ConfigError(f"episodes={args.episodes} is not allowed: must be >= 1")
    if not 16 <= args.video_size <= 2048:
        raise ConfigError(f"video_size={args.video_size} is not allowed: must be in [16, 2048] pixels")
    if args.run is None and args.checkpoint in ("last", "best"):
        raise ConfigError("run=<run dir> or checkpoint=<file.pt> is required")
    if args.device not in DEVICES:
        raise ConfigError(f"device={args.device!r} is not allowed: must be one of {', '.join(DEVICES)}")
    if args.seed is not None and not 0 <= args.seed <= SEED_MAX:
        raise ConfigError(f"seed={args.seed} is not allowed: must be an integer in [0, {SEED_MAX}]")
    if args.out is not None:
        out = Path(args.out)
        check_out_path(out, is_eval_result, "an rl-eval result")
        if args.video:
            check_video_path(out)
    return args


def check_out_path(out: Path, is_ours: Callable[[Path], bool], what: str) -> None:
    """out= must name a file that can be written: not a directory, under a directory (made if missing), and not
    someone else's file. It may replace only what this command wrote there before, so a run's eval.csv or a
    checkpoint named by mistake is never overwritten."""
    from rl_cli.rundir.directory import check_can_write

    if out.is_dir():
        raise ConfigError(f"out={out} is a directory: give a file name, e.g. out={out / 'scores.json'}")
    if out.exists() and not is_ours(out):
        raise ConfigError(f"out={out} exists and is not {what}: it was left as it is; give a new file name")
    check_can_write(out.parent, "out=")


def read_small_json(path: Path) -> Any:
    """A JSON file's content, or None for anything else (large, binary, unreadable, not JSON)."""
    try:
        if path.stat().st_size > MAX_RESULT_BYTES:
            return None
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None


def eval_result(path: Path) -> dict[str, Any] | None:
    """The JSON rl-eval wrote at ``path`` (recognised by its keys), or None for any other file."""
    content = read_small_json(path)
    return content if isinstance(content, dict) and content.keys() >= RESULT_KEYS else None


def is_eval_result(path: Path) -> bool:
    """Whether ``path`` holds a JSON that rl-eval wrote, i.e. one a rerun may replace."""
    return eval_result(path) is not None


def check_video_path(out: Path) -> None:
    """The video goes beside the JSON as <stem>.mp4: never onto the JSON itself, nor over another file."""
    video = out.with_suffix(".mp4")
    if video == out:
        raise ConfigError(f"out={out} names the results JSON and the video would be written to the same file: "
                          f"give a .json name, e.g. out={out.with_suffix('.json')} (the video goes beside it)")
    filmed = ((eval_result(out) if out.exists() else None) or {}).get("video")
    if video.exists() and not (filmed and Path(filmed).resolve() == video.resolve()):
        raise ConfigError(f"out={out}: the video would replace {video}, which no earlier rl-eval with this out= "
                          "wrote; it was left as it is; give a new file name")


def _finite_or_none(value: Any) -> Any:
    """JSON has no NaN or infinity: such a number is written as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    return value


def checkpoint_path(args: EvalArgs) -> tuple[Path, Path]:
    """(checkpoint file, run directory) from run= and checkpoint=."""
    return resolve_checkpoint(args.run, args.checkpoint)


def resolve_checkpoint(run_arg: str | None, checkpoint: str) -> tuple[Path, Path]:
    """(checkpoint file, run directory) from a run directory and last | best | a .pt file (alone or under run)."""
    if checkpoint in ("last", "best"):
        if run_arg is None:
            raise ConfigError("run=<run dir> or checkpoint=<file.pt> is required")
        run = Path(run_arg)
        if not run.is_dir():
            raise ConfigError(f"run={run_arg}: no such run directory")
        path = run / "checkpoints" / f"{checkpoint}.pt"
    else:
        path = Path(checkpoint)
        if run_arg is not None and not path.is_absolute():
            path = Path(run_arg) / path
        run = Path(run_arg) if run_arg is not None else \
            (path.parent.parent if path.parent.name == "checkpoints" else path.parent)
    if not path.is_file():
        raise CheckpointError(f"checkpoint={path}: no such file (a run dir holds checkpoints/last.pt and best.pt)")
    return path, run


def evaluate(args: EvalArgs) -> dict[str, Any]:
    """Run the episodes (and the video) and write the JSON; returns what was written."""
    from rl_cli.rundir.checkpoint import load_validated
    from rl_cli.training.build import build_policy
    from rl_cli.training.envs import make_env, make_render_env
    from rl_cli.training.episodes import record_episode, run_episodes
    from rl_cli.training.video import write_mp4

    path, run = checkpoint_path(args)
    state = load_validated(path)
    config = state["config"]
    env_cfg = config["env"]
    seed = args.seed if args.seed is not None else config["seed"] + config["eval"]["seed_offset"]
    env = make_env(env_cfg["id"], env_cfg.get("kwargs"), env_cfg.get("max_episode_steps"))
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = build_policy(config, state["agent"], obs_dim, act_dim, args.device, source=path)
    try:
        result = run_episodes(agent, env, args.episodes, seed)
    finally:
        env.close()
    step = int(state["counters"]["step"])
    out = Path(args.out) if args.out is not None else run / "eval" / f"{result_stem(path, run, step, args, seed)}.json"
    report: dict[str, Any] = {
        "checkpoint": str(path), "step": step, "env": env_cfg["id"], "algo": config["algo"]["name"],
        "seed": seed, "episodes": args.episodes, "returns": result.returns, "lengths": result.lengths,
        **{k: v for k, v in result.row(step, 0).items() if k not in ("step", "episodes")},
        "video": None,
    }
    if args.video:
        render_env = make_render_env(env_cfg["id"], env_cfg.get("kwargs"), env_cfg.get("max_episode_steps"),
                                     args.video_size)
        try:
            frames, video_return = record_episode(agent, render_env, seed)
            fps = int(render_env.metadata.get("render_fps", 30))
        finally:
            render_env.close()
        video = write_mp4(frames, out.with_suffix(".mp4"), fps)
        report.update(video=str(video), video_seed=seed, video_return=video_return, video_frames=len(frames))
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = partial_beside(out)
    try:
        partial.write_text(json.dumps(_finite_or_none(report), indent=2, allow_nan=False) + "\n")
        os.replace(partial, out)
    except OSError as exc:
        raise WriteError(f"cannot write {out}: {exc.strerror or exc}; nothing was written") from exc
    finally:
        partial.unlink(missing_ok=True)
    return {**report, "json": str(out)}


def path_hash(path: Path) -> str:
    """8 hex digits of the resolved path: two runs with the same directory name (every sweep's 0_seed=0) differ."""
    return hashlib.sha256(str(Path(path).resolve()).encode()).hexdigest()[:8]


def checkpoint_name(path: Path, run: Path) -> str:
    """The checkpoint's stem, with its run's name in front when it is not ``run``'s own: another run is named by its
    directory and a hash of its path, as two runs may share a directory name (every sweep's 0_seed=0)."""
    owner = owning_run(path) or path.parent  # a file kept outside checkpoints/ is named by its own folder
    prefix = "" if owner.resolve() == Path(run).resolve() else f"{owner.name}-{path_hash(owner)}_"
    return f"{prefix}{path.stem}"


def result_stem(path: Path, run: Path, step: int, args: EvalArgs, seed: int) -> str:
    """A name that says what was scored: the checkpoint (with its run's name when it is another run's), its step,
    the episode count and the first seed. Scoring something else never overwrites an earlier result."""
    return f"{checkpoint_name(path, run)}_step{step}_{args.episodes}ep_seed{seed}"


def exit_on_error(exc: Exception) -> None:
    """One line and a non-zero exit for a command's failure (2: bad input); HYDRA_FULL_ERROR=1 re-raises it."""
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise exc
    if isinstance(exc, CheckpointError) or is_config_error(exc):
        print(f"error: {format_config_error(exc)}", file=sys.stderr)
        sys.exit(2)
    if isinstance(exc, OSError):
        print(f"error: {os_error_line(exc)}", file=sys.stderr)
        sys.exit(1)
    first = (str(exc).strip().splitlines() or [""])[0]
    print(f"error: unexpected {type(exc).__name__}: {first} (HYDRA_FULL_ERROR=1 shows the traceback)",
          file=sys.stderr)
    sys.exit(1)


def cli(argv: list[str] | None = None) -> None:
    """Console entry for rl-eval."""
    try:
        report = evaluate(parse_args(sys.argv[1:] if argv is None else argv))
    except KeyboardInterrupt:
        print("stopped by Ctrl-C; nothing was written", file=sys.stderr)
        sys.exit(130)
    except Exception as exc:
        exit_on_error(exc)
    print(f"{report['env']} {report['algo']} step {report['step']}: return {report['return_mean']:.2f} "
          f"+- {report['return_std']:.2f} over {report['episodes']} episodes (seeds {report['seed']}..)")
    if report["video"]:
        print(f"video: {report['video']}")
    print(f"results: {report['json']}")


if __name__ == "__main__":
    cli()
