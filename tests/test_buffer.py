"""Replay buffer: exact storage and retrieval, episode boundaries, wrap-around, vector envs, uniformity."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl_cli.replay.buffer import ReplayBuffer
from rl_cli.training.envs import make_env

OBS = 2


def obs_of(env: int, t: int) -> np.ndarray:
    """A distinct, recognisable observation for (env, time index)."""
    return np.array([env, t], dtype=np.float32)


def final_of(env: int, t: int) -> np.ndarray:
    return np.array([env, -t - 1000], dtype=np.float32)


def fill(buffer: ReplayBuffer, steps: int, episode_len: dict[int, int], terminate: bool = False):
    """Drive the buffer like the loop; returns ground truth {(env, t): (next_obs, rew, terminated)}."""
    n = buffer.num_envs
    truth = {}
    t_in_episode = np.zeros(n, dtype=int)
    time_index = np.zeros(n, dtype=int)  # global per-env counter, unique per obs
    obs = np.stack([obs_of(e, 0) for e in range(n)])
    for _ in range(steps):
        ended = np.array([t_in_episode[e] + 1 == episode_len[e] for e in range(n)])
        final = np.empty(n, dtype=object)
        next_obs = np.zeros((n, OBS), dtype=np.float32)
        for e in range(n):
            time_index[e] += 1
            if ended[e]:
                final[e] = final_of(e, int(time_index[e]))
                next_obs[e] = obs_of(e, int(time_index[e]) + 100_000)  # reset obs of the next episode
            else:
                next_obs[e] = obs_of(e, int(time_index[e]))
        rew = obs[:, 1] * 0.5
        act = np.stack([obs[:, 1], -obs[:, 1]], axis=1)
        term = ended & terminate
        buffer.add(obs, act, rew, term, ended, final if ended.any() else None)
        for e in range(n):
            truth[tuple(obs[e])] = (final[e] if ended[e] else next_obs[e], rew[e], bool(term[e]))
            t_in_episode[e] = 0 if ended[e] else t_in_episode[e] + 1
        obs = next_obs
    return truth


def check_batch(batch, truth):
    for i in range(batch.obs.shape[0]):
        key = tuple(batch.obs[i].numpy())
        nxt, rew, term = truth[key]
        np.testing.assert_array_equal(batch.next_obs[i].numpy(), nxt)
        assert batch.rew[i].item() == pytest.approx(rew)
        assert batch.terminated[i].item() == float(term)
        np.testing.assert_array_equal(batch.act[i].numpy(), [key[1], -key[1]])


@pytest.mark.parametrize("terminate", [False, True])
def test_episode_boundaries_return_true_final_observation(terminate):
    buffer = ReplayBuffer(1000, OBS, 2, num_envs=1, seed=0)
    truth = fill(buffer, 50, {0: 7}, terminate=terminate)
    batch = buffer.sample(2000)
    check_batch(batch, truth)
    final_rows = batch.next_obs[:, 1] < -999
    assert final_rows.any()  # boundaries are sampled, and they carry the final observation
    assert (batch.terminated[final_rows] == float(terminate)).all()
    assert not (batch.obs[:, 1] < -999).any()  # a final observation is never the start of a transition


def test_vector_envs_keep_each_env_stream_apart():
    buffer = ReplayBuffer(5000, OBS, 2, num_envs=3, seed=1)
    truth = fill(buffer, 200, {0: 5, 1: 11, 2: 1000})
    batch = buffer.sample(4000)
    check_batch(batch, truth)
    assert set(batch.obs[:, 0].tolist()) == {0.0, 1.0, 2.0}


def test_wrap_around_keeps_only_recent_and_consistent_transitions():
    buffer = ReplayBuffer(16, OBS, 2, num_envs=1, seed=2)
    truth = fill(buffer, 100, {0: 9})
    assert buffer.size == 16
    batch = buffer.sample(3000)
    check_batch(batch, truth)
    times = batch.obs[:, 1]
    times = torch.where(times >= 100_000, times - 100_000, times)
    assert times.min() >= 100 - 16  # nothing older than the ring holds


def test_sampling_is_uniform_over_stored_transitions():
    buffer = ReplayBuffer(200, OBS, 2, num_envs=2, seed=3)
    fill(buffer, 60, {0: 4, 1: 6})
    stored = int(buffer.sampleable.sum())
    assert len(buffer) == stored
    batch = buffer.sample(stored * 400)
    _, counts = np.unique(batch.obs.numpy(), axis=0, return_counts=True)
    assert len(counts) == stored
    expected = 400
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < stored + 5 * np.sqrt(2 * stored)  # chi-square with `stored` dof, ~5 sigma


def test_sampling_is_reproducible_from_its_generator():
    a, b = ReplayBuffer(100, OBS, 2, seed=7), ReplayBuffer(100, OBS, 2, seed=7)
    fill(a, 30, {0: 8})
    fill(b, 30, {0: 8})
    assert torch.equal(a.sample(64).obs, b.sample(64).obs)


def test_state_dict_round_trip():
    a = ReplayBuffer(64, OBS, 2, num_envs=2, seed=4)
    fill(a, 40, {0: 3, 1: 9})
    b = ReplayBuffer(64, OBS, 2, num_envs=2, seed=99)
    b.load_state_dict(a.state_dict())
    for name in ("obs", "act", "rew", "next_row", "sampleable"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    assert torch.equal(a.sample(32).next_obs, b.sample(32).next_obs)


def test_each_observation_is_stored_once():
    capacity = 1000
    buffer = ReplayBuffer(capacity, 348, 17, num_envs=1)
    per_row = buffer.nbytes() / capacity
    assert per_row < 2 * 348 * 4  # obs and next_obs stored separately would need twice the obs bytes
    assert per_row == 348 * 4 + 17 * 4 + 4 + 1 + 8 + 1


def test_empty_buffer_refuses_to_sample():
    with pytest.raises(RuntimeError, match="no complete transition"):
        ReplayBuffer(10, OBS, 2).sample(4)


def test_training_stores_the_true_final_observation_of_a_truncated_episode(tmp_path):
    """Re-simulate the stored actions on a fresh env: every stored (s, s') must be the real dynamics."""
    from rl_cli.training.build import build
    from rl_cli.training.loop import train_loop

    from .conftest import compose_cfg

    cfg = compose_cfg(["env=pendulum", "env.max_episode_steps=5", "total_steps=23", "learning_starts=64",
                       "algo.batch_size=8", "eval.every=1000", "eval.episodes=1", "log.progress=false"])
    components, settings = build(cfg, tmp_path)
    train_loop(components, settings)
    components.close()
    buf = components.buffer
    env = make_env("Pendulum-v1", max_episode_steps=5)
    obs, _ = env.reset(seed=cfg.seed)
    row, truncations = 0, 0
    for step in range(23):
        np.testing.assert_allclose(buf.obs[row].numpy(), obs, rtol=0, atol=1e-6)
        if step == 22:
            assert not buf.sampleable[row]  # the newest transition still waits for its next observation
            break
        assert buf.sampleable[row]
        obs, reward, terminated, truncated, _ = env.step(buf.act[row].numpy())
        nxt = int(buf.next_row[row])
        np.testing.assert_allclose(buf.obs[nxt].numpy(), obs, rtol=0, atol=1e-6)
        assert buf.rew[row].item() == pytest.approx(reward, abs=1e-5)
        assert not buf.terminated[row] and not terminated
        if truncated:
            truncations += 1
            assert not buf.sampleable[nxt]  # the final-observation row is not a transition start
            obs, _ = env.reset()
            row = nxt + 1
        else:
            row = nxt
    assert truncations == 4


# ------------------------------------------------------------------ prioritized replay (replay=prioritized, LAP)


def prioritized(capacity: int = 64, steps: int = 30, seed: int = 0):
    from rl_cli.replay.buffer import PrioritizedReplayBuffer

    buffer = PrioritizedReplayBuffer(capacity, OBS, 2, num_envs=1, seed=seed)
    truth = fill(buffer, steps, {0: 7})
    return buffer, truth


def test_prioritized_draws_rows_in_proportion_to_their_priorities():
    from rl_cli.replay.buffer import Priorities

    buffer, truth = prioritized()
    rows = torch.nonzero(buffer.sampleable).flatten()
    weights = torch.arange(1, rows.numel() + 1, dtype=torch.float32)  # row k: priority k + 1
    first = buffer.sample(1)
    buffer.set_priorities(first._replace(index=rows), Priorities(weights))
    counts = torch.zeros(buffer.capacity)
    for draw in range(200):
        batch = buffer.sample(500)
        if draw < 4:  # what a row holds still comes with it (row by row in Python: every batch took 10 s)
            check_batch(batch, truth)
        counts += torch.bincount(batch.index, minlength=buffer.capacity).float()
    assert counts[~buffer.sampleable].sum() == 0  # observation-only rows and the newest row: never drawn
    expected = weights / weights.sum() * counts.sum()
    observed = counts[rows]
    chi2 = float(((observed - expected) ** 2 / expected).sum())
    assert chi2 < 2 * rows.numel(), chi2  # about rows.numel() when the draws follow the priorities
    # and a flat draw would not pass: the most likely row is drawn about 26 times as often as the least
    assert observed[-1] > 10 * observed[0]


def test_prioritized_new_rows_enter_at_the_largest_priority_and_reset_lowers_it():
    from rl_cli.replay.buffer import Priorities

    buffer, _ = prioritized(steps=10)
    assert buffer.max_priority == 1.0 and set(buffer.priority[buffer.sampleable].tolist()) == {1.0}
    batch = buffer.sample(4)
    buffer.set_priorities(batch, Priorities(torch.full((4,), 5.0)))
    fill(buffer, 3, {0: 100})  # three more steps: the rows that get a successor enter at 5
    assert buffer.max_priority == 5.0 and buffer.priority[buffer.sampleable].max() == 5.0
    buffer.set_priorities(buffer.sample(64)._replace(index=torch.nonzero(buffer.sampleable).flatten()),
                          Priorities(torch.full((int(buffer.sampleable.sum()),), 0.5), reset_max=True))
    assert buffer.max_priority == 0.5  # the largest held now, not the 5 seen before


def test_prioritized_state_dict_continues_the_same_draws_and_uniform_keeps_no_priorities():
    from rl_cli.replay.buffer import Priorities, PrioritizedReplayBuffer

    buffer, _ = prioritized(steps=40, seed=3)
    batch = buffer.sample(16)
    buffer.set_priorities(batch, Priorities(torch.rand(16, generator=torch.Generator().manual_seed(0)) * 4))
    copy = PrioritizedReplayBuffer(64, OBS, 2, num_envs=1, seed=99)
    copy.load_state_dict(buffer.state_dict())
    assert torch.equal(copy.sample(32).index, buffer.sample(32).index)
    uniform = ReplayBuffer(64, OBS, 2, seed=0)
    fill(uniform, 20, {0: 7})
    before = uniform.state_dict()
    uniform.set_priorities(uniform.sample(4), Priorities(torch.ones(4)))
    assert all(torch.equal(before[k], v) for k, v in uniform.state_dict().items() if isinstance(v, torch.Tensor))
