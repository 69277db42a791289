"""Environment construction: gymnasium.make + action rescaling to [-1, 1], vectorised with same-step autoreset.

Same-step autoreset makes gymnasium put the true final observation of an ended episode in ``info["final_obs"]``
while the returned observation is already the first one of the next episode.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from functools import partial
from typing import Any, TextIO

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from rl_cli.errors import ConfigError, first_line

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; read when MuJoCo first renders
# PyOpenGL announces at INFO level on every import that its optional C accelerator is absent: noise, not news.
logging.getLogger("OpenGL.acceleratesupport").setLevel(logging.WARNING)

# MuJoCo warnings that come from a model's XML (gymnasium's own assets) and that no user can act on
MUJOCO_QUIET = ("compiler attribute 'settotalmass' is deprecated",)


def mujoco_warning(message: str, stream: TextIO | None = None) -> None:
    """MuJoCo's warning handler: drop the asset deprecations above, print the rest as one line on stderr.

    MuJoCo's C library prints its warnings itself (and appends them to MUJOCO_LOG.TXT in the working directory);
    with a handler installed it calls this instead, so real warnings still show and nothing is left on disk.
    """
    if not message.startswith(MUJOCO_QUIET):
        print(f"warning: MuJoCo: {message}", file=stream or sys.stderr, flush=True)


def may_use_mujoco(env_id: str) -> bool:
    """False only for a registered task whose entry point is a class outside gymnasium's MuJoCo tasks (Pendulum, the
    classic-control ones): those start without importing MuJoCo (0.15-0.25 s)."""
    if "mujoco" in sys.modules:
        return True
    try:
        entry_point = gym.spec(env_id).entry_point
    except gym.error.Error:  # a module:Task id not imported yet, or an unknown id: its module may use MuJoCo
        return True
    return not isinstance(entry_point, str) or "mujoco" in entry_point.lower()


def quiet_mujoco_warnings(env_id: str) -> None:
    """Install ``mujoco_warning`` as MuJoCo's warning handler, unless someone else installed one (idempotent)."""
    if not may_use_mujoco(env_id):
        return
    try:
        import mujoco
    except ImportError:  # no MuJoCo: nothing prints
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(mujoco_warning)


def make_env(env_id: str, kwargs: Mapping[str, Any] | None = None, max_episode_steps: int | None = None,
             render_mode: str | None = None) -> gym.Env:
    """One env whose actions are in [-1, 1]^act_dim; the wrapper rescales them to the env's own bounds."""
    extra: dict[str, Any] = dict(kwargs or {})
    if max_episode_steps is not None:
        extra["max_episode_steps"] = max_episode_steps
    if render_mode is not None:
        extra["render_mode"] = render_mode
    quiet_mujoco_warnings(env_id)
    try:
        env = gym.make(env_id, **extra)
    except ModuleNotFoundError as exc:
        module = env_id.split(":", 1)[0] if ":" in env_id else exc.name
        raise ConfigError(f"env.id={env_id!r}: module {module!r} cannot be imported ({str(exc).split('.')[0]}; "
                          "is it installed, or on PYTHONPATH?)") from exc
    except gym.error.Error as exc:
        first = str(exc).strip().splitlines()[0]
        raise ConfigError(f"env.id={env_id!r} cannot be made: {first}") from exc
    except (TypeError, ValueError) as exc:  # the env's constructor refused a keyword or its value
        first = str(exc).strip().splitlines()[0].split(" was raised from the environment creator")[0]
        raise ConfigError(f"env.kwargs={dict(kwargs or {})} rejected by {env_id}: {first}") from exc
    if env.spec is not None and env.spec.max_episode_steps is None and max_episode_steps is None:
        env.close()
        raise ConfigError(f"env.id={env_id!r} has no time limit, so an evaluation episode might never end: set "
                          "env.max_episode_steps")
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        env.close()
        raise ConfigError(f"env.id={env_id!r} has a {type(space).__name__} action space: "
                          "DDPG/TD3 need a continuous (Box) action space")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        env.close()
        raise ConfigError(f"env.id={env_id!r} has an unbounded action space: finite low/high bounds are needed")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        env.close()
        raise ConfigError(f"env.id={env_id!r} needs a flat Box observation space, "
                          f"got {env.observation_space}")
    ones = np.ones(space.shape, dtype=np.float32)
    return gym.wrappers.RescaleAction(env, -ones, ones)


def probe_env(env: gym.Env, env_id: str, kwargs: Mapping[str, Any] | None) -> None:
    """One reset and one step, so kwargs the env only trips over when it runs fail before any log exists.

    Run on the evaluation env, whose every episode starts from reset(seed=...): the probe changes nothing later.
    """
    try:
        env.reset(seed=0)
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    except Exception as exc:
        first = first_line(exc)
        what = f"with env.kwargs={dict(kwargs)}" if kwargs else "as configured"
        raise ConfigError(f"env.id={env_id!r} {what} fails on its first step ({type(exc).__name__}: {first})") \
            from exc


def make_render_env(env_id: str, kwargs: Mapping[str, Any] | None = None, max_episode_steps: int | None = None,
                    size: int = 480) -> gym.Env:
    """make_env with rgb_array rendering; MuJoCo tasks render offscreen at size x size (MUJOCO_GL, egl headless)."""
    extra = dict(kwargs or {})
    spec = gym.spec(env_id) if env_id in gym.registry else None
    if spec is not None and "mujoco" in str(spec.entry_point):
        extra.update(width=size, height=size)
    env = make_env(env_id, extra, max_episode_steps, render_mode="rgb_array")
    try:
        env.reset(seed=0)
        frame = env.render()
    except Exception as exc:
        env.close()
        raise ConfigError(f"env.id={env_id!r} cannot render offscreen ({type(exc).__name__}: {exc}); MuJoCo needs "
                          "MUJOCO_GL=egl (or osmesa) without a display") from exc
    if not isinstance(frame, np.ndarray) or frame.ndim != 3:
        env.close()
        raise ConfigError(f"env.id={env_id!r} renders no rgb_array frames")
    return env


def make_vector_env(env_id: str, num_envs: int, kwargs: Mapping[str, Any] | None = None,
                    max_episode_steps: int | None = None) -> SyncVectorEnv:
    """num_envs copies stepped in lockstep in this process."""
    factory = partial(make_env, env_id, dict(kwargs or {}), max_episode_steps)
    return SyncVectorEnv([factory] * num_envs, autoreset_mode=AutoresetMode.SAME_STEP)


_PLAIN = (bool, int, float, str, type(None))


def _wrappers(env: gym.Env) -> list[gym.Env]:
    chain = [env]
    while hasattr(chain[-1], "env"):
        chain.append(chain[-1].env)
    return chain


def env_snapshot(env: gym.Env) -> dict[str, Any]:
    """Everything a fresh env of the same id needs to continue this one bit for bit.

    The unwrapped env's RNG, the wrappers' counters (TimeLimit's elapsed steps), every numpy-array and plain
    attribute of the unwrapped env (classic control keeps its state there), and for MuJoCo every array field of
    MjData plus its time (measured exact on Hopper/Walker2d/Ant/Humanoid v5). Plain arrays and numbers only, so it
    fits a weights-only checkpoint.
    """
    base = env.unwrapped
    attrs: dict[str, Any] = {}
    for name, value in vars(base).items():
        if name.startswith("_np_random"):
            continue
        if isinstance(value, np.ndarray):
            attrs[name] = torch.from_numpy(value.copy())
        elif isinstance(value, np.generic):
            attrs[name] = value.item()
        elif isinstance(value, _PLAIN):
            attrs[name] = value
    snap: dict[str, Any] = {
        "np_random": base.np_random.bit_generator.state,
        "elapsed_steps": [getattr(w, "_elapsed_steps", None) for w in _wrappers(env)],
        "attrs": attrs,
    }
    data = getattr(base, "data", None)
    if data is not None and type(data).__name__ == "MjData":
        snap["mjdata"] = {name: torch.from_numpy(getattr(data, name).copy()) for name in dir(data)
                          if not name.startswith("_") and isinstance(getattr(data, name, None), np.ndarray)}
        snap["mjtime"] = float(data.time)
    return snap


def restore_env(env: gym.Env, snap: dict[str, Any]) -> None:
    """Inverse of env_snapshot on a fresh, already reset env of the same id."""
    base = env.unwrapped
    base.np_random.bit_generator.state = snap["np_random"]
    for wrapper, steps in zip(_wrappers(env), snap["elapsed_steps"], strict=True):
        if steps is not None:
            wrapper._elapsed_steps = steps
    for name, value in snap["attrs"].items():
        setattr(base, name, value.numpy().copy() if isinstance(value, torch.Tensor) else value)
    if "mjdata" in snap:
        data = base.data
        for name, value in snap["mjdata"].items():
            field = getattr(data, name)
            if field.shape == value.shape:  # constraint arrays (efc_*, contact) are resized and rebuilt per step
                field[...] = value.numpy()
        data.time = snap["mjtime"]


def vector_env_snapshot(envs: SyncVectorEnv) -> list[dict[str, Any]]:
    """Same-step autoreset keeps no pending reset between steps, so the sub-envs' snapshots are the whole state."""
    return [env_snapshot(env) for env in envs.envs]


def restore_vector_env(envs: SyncVectorEnv, snaps: list[dict[str, Any]]) -> None:
    if len(snaps) != len(envs.envs):
        raise ValueError(f"checkpoint holds {len(snaps)} envs, this run has {len(envs.envs)}")
    for env, snap in zip(envs.envs, snaps, strict=True):
        restore_env(env, snap)
