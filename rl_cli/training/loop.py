"""The training loop: warm-up, act, step, store, update, log, evaluate, checkpoint. It builds nothing.

Step counters count env transitions summed over the vectorised envs. Reading order follows what happens per step.
Everything the future depends on is either in the components (each with a state_dict) or in ``LoopState``, so a
checkpoint taken between two steps resumes into exactly the run that would have happened.
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rl_cli.errors import CheckpointError, Diverged, first_line
from rl_cli.rundir.checkpoint import Resumable, restore_rng, rng_state
from rl_cli.rundir.logs import hparams_from_config
from rl_cli.training.build import Components, LoopSettings, load_agent_state
from rl_cli.training.envs import restore_vector_env, vector_env_snapshot
from rl_cli.training.episodes import record_episode, run_episodes
from rl_cli.training.graceful_stop import GracefulStop, StopRequested
from rl_cli.training.rng import device_change_note
from rl_cli.training.threads import on_one_thread


def crossed(previous: int, current: int, every: int) -> bool:
    """True when the counter passed a multiple of ``every`` going from previous to current."""
    return current // every > previous // every


class MetricAverager:
    """Sums metric tensors between log rows without reading them back from the device on every step."""

    def __init__(self) -> None:
        self.sums: dict[str, Tensor] = {}
        self.counts: dict[str, int] = {}

    def add(self, metrics: dict[str, Tensor]) -> None:
        for key, value in metrics.items():
            self.sums[key] = self.sums[key] + value if key in self.sums else value.clone()
            self.counts[key] = self.counts.get(key, 0) + 1

    def pop(self) -> dict[str, float]:
        means = {key: float(total) / self.counts[key] for key, total in self.sums.items()}
        self.sums.clear()
        self.counts.clear()
        return means

    def state_dict(self) -> dict[str, Any]:
        return {"sums": dict(self.sums), "counts": dict(self.counts)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.sums, self.counts = dict(state["sums"]), dict(state["counts"])


class EpisodeTracker:
    """Per-env running return/length; collects finished episodes between log rows."""

    def __init__(self, num_envs: int):
        self.returns = np.zeros(num_envs)
        self.lengths = np.zeros(num_envs, dtype=np.int64)
        self.finished_returns: list[float] = []
        self.finished_lengths: list[int] = []
        self.episodes = 0

    def step(self, reward: np.ndarray, ended: np.ndarray) -> list[tuple[float, int]]:
        """Add one step's rewards; the (return, length) of each episode that ended with it."""
        self.returns += reward
        self.lengths += 1
        finished = []
        for i in np.flatnonzero(ended):
            finished.append((float(self.returns[i]), int(self.lengths[i])))
            self.returns[i] = 0.0
            self.lengths[i] = 0
            self.episodes += 1
        self.finished_returns.extend(episode_return for episode_return, _ in finished)
        self.finished_lengths.extend(length for _, length in finished)
        return finished

    def pop(self) -> dict[str, float | None]:
        row: dict[str, float | None] = {"episode_return": None, "episode_length": None}
        if self.finished_returns:
            row = {"episode_return": float(np.mean(self.finished_returns)),
                   "episode_length": float(np.mean(self.finished_lengths))}
        self.finished_returns.clear()
        self.finished_lengths.clear()
        return row

    def state_dict(self) -> dict[str, Any]:
        return {"returns": torch.from_numpy(self.returns.copy()), "lengths": torch.from_numpy(self.lengths.copy()),
                "finished_returns": list(self.finished_returns), "finished_lengths": list(self.finished_lengths),
                "episodes": self.episodes}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.returns, self.lengths = state["returns"].numpy().copy(), state["lengths"].numpy().copy()
        self.finished_returns = list(state["finished_returns"])
        self.finished_lengths = list(state["finished_lengths"])
        self.episodes = int(state["episodes"])


@dataclass
class LoopState:
    """The loop's own counters and the observation it acts on next."""

    obs: np.ndarray
    episodes: EpisodeTracker
    averager: MetricAverager = field(default_factory=MetricAverager)
    step: int = 0
    update_credit: float = 0.0
    best_return: float = -math.inf
    last_eval_step: int = -1
    final_return: float = math.nan
    resumed: bool = False  # continued from a checkpoint (not saved: a property of this process's start)

    def state_dict(self) -> dict[str, Any]:
        return {"obs": torch.from_numpy(np.array(self.obs)), "episodes": self.episodes.state_dict(),
                "averager": self.averager.state_dict(), "step": self.step, "update_credit": self.update_credit,
                "best_return": self.best_return, "last_eval_step": self.last_eval_step,
                "final_return": self.final_return}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.obs = state["obs"].numpy().copy()
        self.episodes.load_state_dict(state["episodes"])
        self.averager.load_state_dict(state["averager"])
        self.step, self.update_credit = int(state["step"]), float(state["update_credit"])
        self.best_return, self.last_eval_step = float(state["best_return"]), int(state["last_eval_step"])
        self.final_return = float(state["final_return"])


def collect_action(c: Components, s: LoopSettings, obs: np.ndarray, step: int) -> np.ndarray:
    """Uniform random actions during warm-up, then however the agent explores."""
    shape = (obs.shape[0], c.envs.single_action_space.shape[0])
    if step < s.learning_starts:
        return c.warmup_rng.uniform(-1.0, 1.0, size=shape).astype(np.float32)
    with on_one_thread():  # a row per env: bits that would depend on the thread count, and no gain from threads
        return c.agent.explore(obs, step)


def updates_due(c: Components, state: LoopState, finished: list[tuple[float, int]]) -> bool:
    """update_schedule=episode: whether the updates owed are made at this episode end. The agent hears of every
    episode that ends once updates are owed (TD7 trains only once it has assessed its policy, over one or more
    episodes); the others train at every episode end."""
    if state.update_credit < 1.0:
        return False
    due = [c.agent.assess_episode(episode_return, length) for episode_return, length in finished]
    return any(due)


def checkpoint_state(c: Components, s: LoopSettings, state: LoopState) -> dict[str, Any]:
    """Everything the rest of the run depends on, apart from the replay buffer (its own file)."""
    return {"agent": c.agent.state_dict(), "noise": c.agent.exploration_state_dict(), "loop": state.state_dict(),
            "warmup_rng": c.warmup_rng.bit_generator.state, "envs": vector_env_snapshot(c.envs),
            "rng": rng_state(), "config": s.config,
            "counters": {"step": state.step, "updates": c.agent.updates, "episodes": state.episodes.episodes,
                         "best_return": state.best_return}}


def start_state(c: Components, s: LoopSettings, resume: Resumable | None = None) -> LoopState:
    """The state the loop starts from: a fresh run's (envs reset with the seed), or every part of the checkpoint
    loaded into the built components. A checkpoint that does not fit this run is a CheckpointError naming the file,
    raised before anything is written."""
    obs, _ = c.envs.reset(seed=s.seed)
    state = LoopState(obs=obs, episodes=EpisodeTracker(c.envs.num_envs))
    if resume is None:
        c.agent.obs_normalizer.update(torch.as_tensor(obs))
        return state
    load_agent_state(c.agent, resume.state["agent"], resume.path)
    if (note := device_change_note(resume.state["agent"]["generator"], c.agent.device)) is not None:
        print(note, file=sys.stderr)
    restore(c, state, resume)
    state.resumed = True
    return state


def restore(c: Components, state: LoopState, resumable: Resumable) -> None:
    """Load the rest of the checkpoint (the agent's weights are in): exploration, RNGs, envs, buffer, counters."""
    ckpt = resumable.state
    try:
        c.agent.load_exploration_state_dict(ckpt["noise"])
        c.warmup_rng.bit_generator.state = ckpt["warmup_rng"]
        restore_vector_env(c.envs, ckpt["envs"])
        restore_rng(ckpt["rng"])
        state.load_state_dict(ckpt["loop"])
        if resumable.buffer is not None:
            c.buffer.load_state_dict(resumable.buffer)
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        what = f"{type(exc).__name__}: {first_line(exc, 180)}"
        raise CheckpointError(f"checkpoint {resumable.path} does not fit this run ({what})") from exc


def _all_finite(c: Components) -> bool:
    params = [p for m in c.agent.networks() for p in m.parameters()]
    norms = torch._foreach_norm(params)
    return bool(torch.isfinite(torch.stack(norms)).all())


def train_loop(c: Components, s: LoopSettings, state: LoopState | None = None,
               stop: GracefulStop | None = None) -> float:
    """Run from ``state`` (``start_state``'s; a fresh start when None) to s.total_steps env steps and return the
    final deterministic eval return mean."""
    num_envs = c.envs.num_envs
    if state is None:
        state = start_state(c, s)
    c.logger.open()
    # log repair (issue 21): an eval row lost at the checkpoint's own step is recomputed; it depends only on the policy
    if state.resumed and state.last_eval_step == state.step and c.logger.eval_rows_end not in (None, state.step):
        lost = run_episodes(c.agent, c.eval_env, s.eval_episodes, s.eval_seed)
        c.logger.restore_eval(lost.row(state.step, state.episodes.episodes))
    started = log_clock = time.perf_counter()
    log_step, paused = state.step, 0.0

    writing = stop.writes if stop is not None else contextlib.nullcontext

    def save_checkpoint() -> str:
        if not _all_finite(c):
            diverge("non-finite network parameters")
        with writing():
            return str(c.checkpointer.save(checkpoint_state(c, s, state), state.step, c.buffer.state_dict()))

    def diverge(what: str) -> None:
        with writing():
            path = c.checkpointer.save_diverged(checkpoint_state(c, s, state))
        raise Diverged(f"training diverged at step {state.step}: {what}; state saved to {path}")

    def evaluate() -> None:
        nonlocal paused
        eval_started = time.perf_counter()
        result = run_episodes(c.agent, c.eval_env, s.eval_episodes, s.eval_seed)
        c.logger.log_eval(result.row(state.step, state.episodes.episodes))
        if c.video_env is not None:
            frames, _ = record_episode(c.agent, c.video_env, s.eval_seed)
            c.logger.log_video("eval/video", frames, state.step, int(c.video_env.metadata.get("render_fps", 30)))
        state.last_eval_step, state.final_return = state.step, result.return_mean
        if result.return_mean > state.best_return:
            state.best_return = result.return_mean
            with writing():
                c.checkpointer.save_best(checkpoint_state(c, s, state))
        paused += time.perf_counter() - eval_started

    while state.step < s.total_steps:
        action = collect_action(c, s, state.obs, state.step)
        next_obs, reward, terminated, truncated, info = c.envs.step(action)
        ended = np.logical_or(terminated, truncated)
        c.buffer.add(state.obs, action, reward, terminated, ended, info.get("final_obs"))
        c.agent.obs_normalizer.update(torch.as_tensor(next_obs))
        finished = state.episodes.step(reward, ended)
        if ended.any():
            c.agent.episode_ended(ended)
        state.obs = next_obs
        previous = state.step
        state.step += num_envs

        if state.step > s.learning_starts and len(c.buffer) >= s.batch_size:
            state.update_credit += s.utd * num_envs
        if not s.updates_at_episode_end or (finished and updates_due(c, state, finished)):
            while state.update_credit >= 1.0:
                batch = c.buffer.sample(s.batch_size)
                state.averager.add(c.agent.update(batch))
                c.buffer.set_priorities(batch, c.agent.priorities())
                state.update_credit -= 1.0

        if crossed(previous, state.step, s.log_every):
            now = time.perf_counter()
            metrics = state.averager.pop()
            if not all(math.isfinite(v) for v in metrics.values()):
                diverge("non-finite " + ", ".join(k for k, v in metrics.items() if not math.isfinite(v)))
            sps = (state.step - log_step) / max(now - log_clock - paused, 1e-9)
            c.logger.log_train({"step": state.step, "updates": c.agent.updates,
                                "episodes": state.episodes.episodes, **state.episodes.pop(), **metrics,
                                **c.agent.exploration_metrics(state.step), "threads": c.threads.threads,
                                "sps": sps, "time_s": now - started})
            log_clock, log_step, paused = now, state.step, 0.0
        if crossed(previous, state.step, s.eval_every):
            evaluate()
        if crossed(previous, state.step, s.checkpoint_every):
            save_checkpoint()
        c.logger.log_progress(state.step)
        c.threads.poll()
        if stop is not None and stop.requested:
            path = save_checkpoint()
            c.logger.flush()
            handler = stop.chained_handler()
            if handler is not None:
                handler(stop.signum, None)  # e.g. submitit: requeue this job, then exit
            raise StopRequested(stop.signum, state.step, path)

    if state.last_eval_step != state.step:
        evaluate()
    save_checkpoint()
    c.logger.log_hparams(hparams_from_config(s.config), {"hparams/final_return": state.final_return,
                                                          "hparams/best_return": state.best_return}, state.step)
    return state.final_return
