"""Preallocated replay buffer that stores each observation once.

Rows form a ring. A transition row holds (s_t, a_t, r_t, terminated_t) and a pointer ``next_row`` to the row whose
observation is s_{t+1}: normally the next transition row of the same env, and at an episode end an observation-only
row holding the true final observation (gymnasium's ``final_obs``), which is never sampled as a transition itself.
So obs and next_obs are not stored twice; one row per episode end is the only overhead.

A row is sampleable once its successor is known. Overwriting in ring order is safe: a row's successor is always
written after it, so the predecessor is overwritten first. Sampling is uniform over sampleable rows (rejection of
the few that are not), drawn from the buffer's own torch Generator.

n-step returns (``n_step > 1``) are made at sample time, nothing extra is stored: from a sampled row the walk follows
``next_row`` while the row reached is itself sampleable, i.e. a transition of the same env and episode whose successor
is known. It stops after n transitions, at an episode end (the next row is an observation-only row) or at the write
head (the env's newest row, whose successor is not written yet, so it is bootstrapped from like a truncation). Every
row it reads was written after the sampled one, so none is unwritten or overwritten, wrap-around included.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from rl_cli.training.rng import load_generator, save_generator


class Batch(NamedTuple):
    """(s, a, r, s', terminated); with n-step returns r is sum_{k<m} gamma^k r_{t+k}, s' is s_{t+m} and
    ``discount`` is gamma^m (None for one-step batches: the agent then uses its own gamma)."""

    obs: Tensor
    act: Tensor
    rew: Tensor
    next_obs: Tensor
    terminated: Tensor
    discount: Tensor | None = None
    index: Tensor | None = None  # the sampled rows: where a prioritized buffer puts the update's new priorities


class Priorities(NamedTuple):
    """What an update may hand back to a prioritized buffer through the loop: its batch rows' new priorities, and
    whether rows written from now on enter at the largest priority held now (TD7 resets it with each target copy)."""

    values: Tensor
    reset_max: bool = False


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int, num_envs: int = 1,
                 device: str | torch.device = "cpu", seed: int = 0, n_step: int = 1, gamma: float = 0.99):
        if capacity < 4 * num_envs:
            raise ValueError(f"replay buffer capacity {capacity} must be >= 4 * num_envs ({4 * num_envs})")
        if n_step < 1:
            raise ValueError(f"n_step must be >= 1, got {n_step}")
        self.capacity, self.num_envs, self.device = capacity, num_envs, torch.device(device)
        self.n_step = n_step
        # gamma^0 .. gamma^n, computed in float64 and stored once as float32
        self.gamma_powers = (gamma ** torch.arange(n_step + 1, dtype=torch.float64)).float().to(self.device)
        self.obs = torch.zeros(capacity, obs_dim, dtype=torch.float32, device=self.device)
        self.act = torch.zeros(capacity, act_dim, dtype=torch.float32, device=self.device)
        self.rew = torch.zeros(capacity, dtype=torch.float32, device=self.device)
        self.terminated = torch.zeros(capacity, dtype=torch.bool, device=self.device)
        self.next_row = torch.full((capacity,), -1, dtype=torch.int64, device=self.device)
        self.sampleable = torch.zeros(capacity, dtype=torch.bool, device=self.device)
        self.pending = np.full(num_envs, -1, dtype=np.int64)  # per env: row still waiting for its s_{t+1}
        self.pos = 0  # next row to write
        self.size = 0  # rows written so far, capped at capacity
        self.transitions = 0  # sampleable rows
        self.generator = torch.Generator(device=self.device).manual_seed(seed)

    @staticmethod
    def estimate_bytes(capacity: int, obs_dim: int, act_dim: int) -> int:
        """Bytes the preallocated storage will take: obs, act, rew (float32), terminated, next_row, sampleable."""
        return capacity * (4 * obs_dim + 4 * act_dim + 4 + 1 + 8 + 1)

    def __len__(self) -> int:
        """Number of complete (sampleable) transitions."""
        return self.transitions

    def nbytes(self) -> int:
        """Bytes held by the preallocated storage."""
        tensors = (self.obs, self.act, self.rew, self.terminated, self.next_row, self.sampleable)
        return sum(t.element_size() * t.nelement() for t in tensors)

    def _claim(self, n: int) -> Tensor:
        rows = (self.pos + torch.arange(n, device=self.device)) % self.capacity
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.capacity, self.size + n)
        self.transitions -= int(self.sampleable[rows].sum())
        self.sampleable[rows] = False
        self.next_row[rows] = -1
        return rows

    def add(self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, terminated: np.ndarray,
            ended: np.ndarray, final_obs: np.ndarray) -> None:
        """Store one vector step: s_t, a_t, r_t, terminated_t for every env.

        ``ended`` marks envs whose episode ended at this step (terminated or truncated); ``final_obs[ended]`` is
        their true last observation. For the other envs s_{t+1} arrives as ``obs`` of the next call.
        """
        ended = np.asarray(ended, dtype=bool)
        rows = self._claim(self.num_envs)
        rows_np = rows.cpu().numpy()
        waiting = self.pending >= 0
        if waiting.any():
            self._link(self.pending[waiting], rows_np[waiting])
        self.obs[rows] = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        self.act[rows] = torch.as_tensor(act, dtype=torch.float32, device=self.device)
        self.rew[rows] = torch.as_tensor(rew, dtype=torch.float32, device=self.device)
        self.terminated[rows] = torch.as_tensor(terminated, dtype=torch.bool, device=self.device)
        self.pending = np.where(ended, -1, rows_np)
        if ended.any():
            final_rows = self._claim(int(ended.sum()))
            self.obs[final_rows] = torch.as_tensor(np.stack(final_obs[ended]), dtype=torch.float32,
                                                   device=self.device)
            self._link(rows_np[ended], final_rows.cpu().numpy())

    def _link(self, rows: np.ndarray, successors: np.ndarray) -> None:
        rows_t = torch.as_tensor(rows, device=self.device)
        self.next_row[rows_t] = torch.as_tensor(successors, device=self.device)
        self.sampleable[rows_t] = True
        self.transitions += len(rows)

    def sample(self, batch_size: int) -> Batch:
        """Uniform sample (with replacement) of stored transitions."""
        if self.transitions == 0:
            raise RuntimeError("replay buffer holds no complete transition yet")
        chosen: list[Tensor] = []
        missing = batch_size
        while missing > 0:
            cand = torch.randint(0, self.size, (missing,), generator=self.generator, device=self.device)
            cand = cand[self.sampleable[cand]]
            chosen.append(cand)
            missing -= cand.numel()
        return self.batch(chosen[0] if len(chosen) == 1 else torch.cat(chosen))

    def batch(self, idx: Tensor) -> Batch:
        """The transitions starting at sampleable rows ``idx``: one-step, or n-step windows when n_step > 1."""
        if self.n_step == 1:
            return Batch(self.obs[idx], self.act[idx], self.rew[idx], self.obs[self.next_row[idx]],
                         self.terminated[idx].float(), index=idx)
        last, rew, steps = self.n_step_window(idx)
        return Batch(self.obs[idx], self.act[idx], rew, self.obs[self.next_row[last]],
                     self.terminated[last].float(), self.gamma_powers[steps], index=idx)

    def set_priorities(self, batch: Batch, priorities: Priorities | None) -> None:
        """An update's new priorities for its batch's rows: uniform replay has none to keep."""

    def n_step_window(self, idx: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """For each start row: the window's last transition row, sum_{k<m} gamma^k r_{t+k} and m (1 <= m <= n).

        The window grows while the next row is sampleable (same env and episode, successor known); its last row's
        ``terminated`` and ``next_row`` give the bootstrap mask and s_{t+m}.
        """
        last = idx
        rew = self.rew[idx]
        steps = torch.ones_like(idx)
        going = torch.ones_like(idx, dtype=torch.bool)
        for k in range(1, self.n_step):
            nxt = self.next_row[last]  # valid: ``last`` is always a sampleable row
            going &= self.sampleable[nxt]
            if not bool(going.any()):  # every window has ended (its episode did): the rest would add nothing
                break
            last = torch.where(going, nxt, last)
            rew = rew + torch.where(going, self.rew[last], 0.0) * self.gamma_powers[k]
            steps += going
        return last, rew, steps

    _STORED = ("obs", "act", "rew", "terminated", "next_row", "sampleable")

    def state_dict(self) -> dict[str, Any]:
        """The filled rows only, the write position and the sampling generator.

        The rows are copied: torch.save writes a view's whole storage, so a view of the first rows would put the
        full preallocated buffer (1.5 GB for Humanoid) into every file.
        """
        state: dict[str, Any] = {name: getattr(self, name)[: self.size].clone() for name in self._STORED}
        return {**state, "capacity": self.capacity, "pending": torch.as_tensor(self.pending), "pos": self.pos,
                "size": self.size, "transitions": self.transitions, "generator": save_generator(self.generator)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["capacity"]) != self.capacity or state["obs"].shape[1:] != self.obs.shape[1:]:
            raise ValueError(f"replay buffer of capacity {state['capacity']} and obs shape "
                             f"{tuple(state['obs'].shape[1:])} does not fit this run's buffer")
        size = int(state["size"])
        for name in self._STORED:
            getattr(self, name)[:size].copy_(state[name])
        self.pending = state["pending"].numpy().astype(np.int64)
        self.pos, self.size, self.transitions = int(state["pos"]), int(state["size"]), int(state["transitions"])
        load_generator(self.generator, state["generator"])


class PrioritizedReplayBuffer(ReplayBuffer):
    """LAP (Fujimoto et al. 2020, as TD7 uses it): rows drawn with probability proportional to their priority.

    The algorithm computes the priorities (TD7: max_i |Q_i - y| clamped below at its min_priority, to the power
    alpha) and each update hands them back through the loop (``set_priorities``); a row enters at the largest
    priority set since the last reset (``Priorities.reset_max``). Rows that are not sampleable (no successor yet,
    observation-only, overwritten) have priority 0, so they are never drawn.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, num_envs: int = 1,
                 device: str | torch.device = "cpu", seed: int = 0, n_step: int = 1, gamma: float = 0.99):
        super().__init__(capacity, obs_dim, act_dim, num_envs, device, seed, n_step, gamma)
        self.priority = torch.zeros(capacity, dtype=torch.float32, device=self.device)
        self.max_priority = 1.0

    @staticmethod
    def estimate_bytes(capacity: int, obs_dim: int, act_dim: int) -> int:
        return ReplayBuffer.estimate_bytes(capacity, obs_dim, act_dim) + 4 * capacity

    def nbytes(self) -> int:
        return super().nbytes() + self.priority.element_size() * self.priority.nelement()

    def _claim(self, n: int) -> Tensor:
        rows = super()._claim(n)
        self.priority[rows] = 0.0
        return rows

    def _link(self, rows: np.ndarray, successors: np.ndarray) -> None:
        super()._link(rows, successors)
        self.priority[torch.as_tensor(rows, device=self.device)] = self.max_priority

    def sample(self, batch_size: int) -> Batch:
        """Rows with probability priority / sum(priorities), with replacement, from the buffer's generator."""
        if self.transitions == 0:
            raise RuntimeError("replay buffer holds no complete transition yet")
        cumulative = torch.cumsum(self.priority[: self.size].double(), 0)
        # in (0, total]: the first row whose running sum reaches it has a priority above 0
        draw = (1.0 - torch.rand(batch_size, generator=self.generator, device=self.device, dtype=torch.float64))
        idx = torch.searchsorted(cumulative, draw * cumulative[-1]).clamp_(max=self.size - 1)
        return self.batch(idx)

    def set_priorities(self, batch: Batch, priorities: Priorities | None) -> None:
        if priorities is None:
            return
        new = priorities.values.detach().float()
        self.priority[batch.index] = new
        self.max_priority = max(float(new.max()), self.max_priority)
        if priorities.reset_max:  # the largest priority of the rows held now is the one new rows enter at
            self.max_priority = float(self.priority[: self.size].max())

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "priority": self.priority[: self.size].clone(),
                "max_priority": self.max_priority}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.priority.zero_()
        self.priority[: int(state["size"])].copy_(state["priority"])
        self.max_priority = float(state["max_priority"])


# replay.kind -> its buffer class (rl_cli/config/schema.py holds the same names' schemas)
REPLAYS: dict[str, type[ReplayBuffer]] = {"uniform": ReplayBuffer, "prioritized": PrioritizedReplayBuffer}
