"""n-step returns (algo.n_step): the buffer's windows and each algorithm's target against plain Python references.

Episodes are made by hand: every observation names its env and time step, so each sampled row can be looked up in
a per-env history and its window recomputed by a loop that knows nothing of the buffer's layout.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl_cli.algorithms.networks import Actor, CriticEnsemble, GaussianActor
from rl_cli.algorithms.normalizer import ObsNormalizer
from rl_cli.algorithms.sac.agent import SACAgent
from rl_cli.algorithms.td3.agent import TD3Agent
from rl_cli.analysis.run_reader import find_runs
from rl_cli.commands.report import group_runs
from rl_cli.replay.buffer import Batch, ReplayBuffer

from .conftest import TINY, train_cli
from .test_agent_math import hand_actor, hand_critic
from .test_report import make_run

OBS, ACT, GAMMA = 3, 2, 0.9


def drive(buffer: ReplayBuffer, steps: int, episodes: list[list[tuple[int, str]]], seed: int = 0) -> list[list[dict]]:
    """Feed the buffer like the training loop does; return each env's transitions in time order.

    ``episodes[e]`` cycles through (length, how it ends) for env e: "terminated", "truncated", or "never" (an episode
    longer than the run). An observation is [env, global step, 0], a true final observation [env, global step, 1].
    """
    rng = np.random.default_rng(seed)
    n = buffer.num_envs
    history: list[list[dict]] = [[] for _ in range(n)]
    spec = [0] * n  # index into episodes[e]
    into = [0] * n  # steps into the current episode
    t = 0
    obs = np.array([[e, t, 0] for e in range(n)], dtype=np.float32)
    for _ in range(steps):
        t += 1
        rew = rng.normal(size=n).astype(np.float32)
        act = rng.uniform(-1, 1, size=(n, ACT)).astype(np.float32)
        terminated, ended = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        final = np.empty(n, dtype=object)
        next_obs = np.array([[e, t, 0] for e in range(n)], dtype=np.float32)
        for e in range(n):
            length, how = episodes[e][spec[e] % len(episodes[e])]
            into[e] += 1
            if how != "never" and into[e] == length:
                ended[e], terminated[e] = True, how == "terminated"
                final[e] = np.array([e, t, 1], dtype=np.float32)
                spec[e], into[e] = spec[e] + 1, 0
            history[e].append({"obs": obs[e].copy(), "act": act[e], "rew": float(rew[e]),
                               "terminated": bool(terminated[e]), "ended": bool(ended[e]),
                               "next_obs": final[e] if ended[e] else next_obs[e].copy()})
        buffer.add(obs, act, rew, terminated, ended, final if ended.any() else None)
        obs = next_obs
    return history


def reference_window(history: list[list[dict]], obs: np.ndarray, n: int, gamma: float) -> dict:
    """The n-step window that starts at the transition with observation ``obs``, by a plain loop.

    m grows while the transition reached did not end its episode and the next one is complete (a later one exists
    or it ended): the env's newest transition, with its successor not yet seen, is never entered.
    """
    env, t = int(obs[0]), int(obs[1])
    column = history[env]
    j = next(i for i, tr in enumerate(column) if int(tr["obs"][1]) == t and tr["obs"][2] == 0)
    ret, m = 0.0, 0
    while True:
        ret += gamma**m * column[j + m]["rew"]
        m += 1
        last = column[j + m - 1]
        if m == n or last["ended"]:
            break
        following = j + m
        if following == len(column) - 1 and not column[following]["ended"]:
            break  # the newest row: its s_{t+1} is not stored yet
    return {"ret": ret, "m": m, "next_obs": last["next_obs"], "terminated": last["terminated"],
            "cut_by_head": m < n and not last["ended"]}


def all_windows(buffer: ReplayBuffer) -> Batch:
    """Every stored transition as an n-step sample (the rows sample() draws from)."""
    return buffer.batch(torch.nonzero(buffer.sampleable).squeeze(1))


def check_against_reference(batch: Batch, history: list[list[dict]], n: int) -> list[dict]:
    refs = [reference_window(history, batch.obs[i].numpy(), n, GAMMA) for i in range(batch.obs.shape[0])]
    np.testing.assert_allclose(batch.rew.numpy(), [r["ret"] for r in refs], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(batch.next_obs.numpy(), np.stack([r["next_obs"] for r in refs]))
    np.testing.assert_array_equal(batch.terminated.numpy(), [float(r["terminated"]) for r in refs])
    np.testing.assert_allclose(batch.discount.numpy(), [GAMMA ** r["m"] for r in refs], rtol=1e-6)
    return refs


MIXED = [[(4, "terminated"), (6, "truncated")],  # both kinds of end, one longer and one shorter than n
         [(2, "truncated")],                       # episodes shorter than n
         [(1, "never")]]                           # no end at all


@pytest.mark.parametrize("n", [2, 3, 5])
def test_windows_match_a_plain_loop_over_terminations_truncations_and_open_episodes(n):
    buffer = ReplayBuffer(1000, OBS, ACT, num_envs=3, seed=0, n_step=n, gamma=GAMMA)
    history = drive(buffer, 40, MIXED)
    batch = all_windows(buffer)
    refs = check_against_reference(batch, history, n)
    open_newest = sum(not column[-1]["ended"] for column in history)  # transitions still waiting for s_{t+1}
    assert batch.obs.shape[0] == len(buffer) == 3 * 40 - open_newest
    ms = {r["m"] for r in refs}
    assert ms == set(range(1, n + 1))
    assert any(r["terminated"] and r["m"] < n for r in refs)  # a termination inside the window stops it
    assert any(r["cut_by_head"] for r in refs)  # windows that reach the write head stop before it
    # the env that never ends is cut only by the write head: all its windows but the newest have m = n
    open_env = [r["m"] for _, r in sorted((float(o[1]), r) for r, o in zip(refs, batch.obs, strict=True)
                                          if o[0] == 2)]
    assert open_env == [n] * (len(open_env) - (n - 1)) + list(range(n - 1, 0, -1))
    # an action is the start row's own
    for o, a in zip(batch.obs, batch.act, strict=True):
        tr = next(tr for tr in history[int(o[0])] if tr["obs"][1] == o[1])
        np.testing.assert_array_equal(a.numpy(), tr["act"])


def test_a_window_longer_than_every_episode_ends_with_them():
    """n far past the episodes' lengths: the walk stops once every window has ended, with the same windows."""
    n = 60
    buffer = ReplayBuffer(1000, OBS, ACT, num_envs=2, seed=0, n_step=n, gamma=GAMMA)
    history = drive(buffer, 40, [[(4, "terminated"), (6, "truncated")], [(2, "truncated")]])
    refs = check_against_reference(all_windows(buffer), history, n)
    assert max(r["m"] for r in refs) <= 6 and any(r["terminated"] for r in refs)


@pytest.mark.parametrize("n", [3, 4])
def test_windows_across_the_ring_wrap_read_no_overwritten_row(n):
    # 50 rows for 3 envs over 90 steps: the ring wraps several times, and windows cross the wrap point
    buffer = ReplayBuffer(50, OBS, ACT, num_envs=3, seed=1, n_step=n, gamma=GAMMA)
    history = drive(buffer, 90, MIXED, seed=1)
    assert buffer.size == 50
    batch = all_windows(buffer)
    check_against_reference(batch, history, n)
    rows = torch.nonzero(buffer.sampleable).squeeze(1)
    last, _, steps = buffer.n_step_window(rows)
    assert ((last < rows) & (steps > 1)).any()  # some windows run over the end of the ring into its start
    # sample() draws from the same windows
    sampled = buffer.sample(500)
    check_against_reference(sampled, history, n)


def test_newest_rows_are_windows_cut_at_the_write_head():
    buffer = ReplayBuffer(100, OBS, ACT, num_envs=1, seed=0, n_step=4, gamma=GAMMA)
    history = drive(buffer, 6, [[(1, "never")]])
    batch = all_windows(buffer)
    refs = check_against_reference(batch, history, 4)
    order = torch.argsort(batch.obs[:, 1])
    assert batch.obs[order, 1].tolist() == [0, 1, 2, 3, 4]  # step 5 is the open newest: not a transition yet
    assert [refs[i]["m"] for i in order] == [4, 4, 3, 2, 1]
    assert batch.next_obs[order, 1].tolist() == [4, 5, 5, 5, 5]
    assert batch.next_obs[:, 1].max() == 5  # s_5 is stored, nothing past it is read


def test_n_step_one_draws_the_same_rows_and_the_memory_does_not_grow_with_n():
    buffers = {n: ReplayBuffer(300, OBS, ACT, num_envs=2, seed=7, n_step=n, gamma=GAMMA) for n in (1, 3, 8)}
    for buffer in buffers.values():
        drive(buffer, 100, MIXED[:2], seed=2)
    one, three = buffers[1].sample(256), buffers[3].sample(256)
    assert one.discount is None  # the one-step batch: the agent's own gamma, exactly as before
    assert torch.equal(one.obs, three.obs) and torch.equal(one.act, three.act)  # the same generator draws
    assert buffers[1].nbytes() == buffers[3].nbytes() == buffers[8].nbytes()
    assert ReplayBuffer.estimate_bytes(300, OBS, ACT) == buffers[8].nbytes()


# ------------------------------------------------------------------------------------- each algorithm's target
N = 3


def filled_buffer(num_envs: int = 2) -> tuple[ReplayBuffer, list[list[dict]]]:
    buffer = ReplayBuffer(200, OBS, ACT, num_envs=num_envs, seed=3, n_step=N, gamma=GAMMA)
    history = drive(buffer, 60, MIXED[:num_envs], seed=3)
    return buffer, history


def reference_targets(batch: Batch, history: list[list[dict]], bootstrap_value) -> torch.Tensor:
    """y_i = reward_scale * sum_{k<m} gamma^k r_{t+k} + gamma^m (1 - terminated) V(s_{t+m}), from the history."""
    refs = [reference_window(history, o.numpy(), N, GAMMA) for o in batch.obs]
    next_obs = torch.as_tensor(np.stack([r["next_obs"] for r in refs]))
    value = bootstrap_value(next_obs)
    return torch.stack([2.0 * r["ret"] + GAMMA ** r["m"] * (1.0 - r["terminated"]) * value[i]
                        for i, r in enumerate(refs)]).float()


def hand_min_q(critic, n_critics, obs, act):
    return torch.stack([hand_critic(critic, k, obs, act) for k in range(n_critics)]).amin(0)


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_td3_and_ddpg_n_step_targets_match_a_reference(algo):
    torch.manual_seed(0)
    n_critics, target_noise = (2, 0.2) if algo == "td3" else (1, 0.0)
    agent = TD3Agent(Actor(OBS, ACT, [5, 4]), CriticEnsemble(OBS, ACT, [5, 4], n_critics), ObsNormalizer(OBS),
                     gamma=0.99, tau=0.1, policy_delay=1, target_noise=target_noise, target_noise_clip=0.5,
                     lr_actor=1e-2, lr_critic=1e-2, reward_scale=2.0, seed=0)  # gamma=0.99: the batch's wins
    buffer, history = filled_buffer()
    batch = buffer.sample(64)
    state = agent.generator.get_state()
    eps = torch.randn(64, ACT, generator=torch.Generator().set_state(state))

    def value(next_obs):
        with torch.no_grad():
            action = hand_actor(agent.actor_target, next_obs)
            if target_noise:
                action = (action + (0.2 * eps).clamp(-0.5, 0.5)).clamp(-1, 1)
            return hand_min_q(agent.critic_target, n_critics, next_obs, action)[:, 0]

    expected = reference_targets(batch, history, value)[:, None]
    with torch.no_grad():
        q = torch.stack([hand_critic(agent.critic, k, batch.obs, batch.act) for k in range(n_critics)])
        expected_loss = (q - expected).pow(2).mean(dim=(1, 2)).sum()
    y = agent.td_target(batch.rew, batch.next_obs, batch.terminated, batch.discount)
    torch.testing.assert_close(y, expected, rtol=1e-5, atol=1e-5)
    agent.generator.set_state(state)
    metrics = agent.update(batch)  # the update uses the n-step target, from the same generator draw
    torch.testing.assert_close(metrics["target_q_mean"], expected.mean(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(metrics["critic_loss"], expected_loss, rtol=1e-5, atol=1e-5)


def test_sac_n_step_target_has_the_entropy_term_at_the_bootstrap_state_only():
    torch.manual_seed(0)
    agent = SACAgent(GaussianActor(OBS, ACT, [8, 8]), CriticEnsemble(OBS, ACT, [8, 8], 2), ObsNormalizer(OBS),
                     gamma=0.99, tau=0.1, lr_actor=1e-3, lr_critic=1e-3, lr_alpha=1e-3, init_alpha=0.5,
                     reward_scale=2.0, seed=0)
    buffer, history = filled_buffer(num_envs=2)
    batch = buffer.sample(64)
    state = agent.generator.get_state()

    def value(next_obs):  # min Q_targ(s_{t+m}, a') - alpha log pi(a'|s_{t+m}), a' ~ pi from the same draw
        generator = torch.Generator().set_state(state)
        with torch.no_grad():
            action, log_prob = agent.actor.sample(next_obs, generator)
            return (hand_min_q(agent.critic_target, 2, next_obs, action) - 0.5 * log_prob)[:, 0]

    expected = reference_targets(batch, history, value)[:, None]
    y = agent.td_target(batch.rew, batch.next_obs, batch.terminated, batch.discount)
    torch.testing.assert_close(y, expected, rtol=1e-5, atol=1e-5)
    agent.generator.set_state(state)
    metrics = agent.update(batch)
    torch.testing.assert_close(metrics["target_q_mean"], expected.mean(), rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------- config, resume, report
@pytest.mark.parametrize("algo", ["td3", "sac"])
@pytest.mark.parametrize("value", ["0", "-2"])
def test_n_step_below_one_is_one_line(algo, value, tmp_path):
    result = train_cli(*TINY, f"algo={algo}", f"algo.n_step={value}", f"hydra.run.dir={tmp_path}")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"error: algo.n_step={value} is not allowed: must be an integer "
                                                  "in [1, algo.buffer_size (1000000)] (1: one-step targets)"]
    assert not (tmp_path / ".hydra").exists() and not (tmp_path / "checkpoints").exists()  # nothing half-written


def test_n_step_must_be_an_integer(tmp_path):
    result = train_cli(*TINY, "algo.n_step=2.5", f"hydra.run.dir={tmp_path}")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: algo.n_step") and "2.5" in lines[0]


def test_resume_with_another_n_step_is_refused(tmp_path):
    short = [*TINY, "total_steps=200", "checkpoint.every=200"]  # a checkpoint, and no update needed for it
    assert train_cli(*short, "algo.n_step=3", f"hydra.run.dir={tmp_path / 'a'}").returncode == 0
    result = train_cli(*short, "total_steps=400", f"hydra.run.dir={tmp_path / 'b'}", f"resume={tmp_path / 'a'}")
    assert result.returncode == 2
    line = result.stderr.strip().splitlines()[-1]
    assert "algo.n_step=3" in line and "algo.n_step=1" in line


def test_rl_report_labels_variants_by_n_step(tmp_path):
    for seed in (0, 1):
        make_run(tmp_path / f"one_{seed}", "td3", "Pendulum-v1", seed, [100, 200], [-900.0, -300.0])
        make_run(tmp_path / f"three_{seed}", "td3", "Pendulum-v1", seed, [100, 200], [-800.0, -200.0],
                 extra=("algo.n_step=3",))
    groups = group_runs(find_runs([tmp_path]))
    assert sorted((g.variant, len(g.runs)) for g in groups) == [("td3", 2), ("td3 algo.n_step=3", 2)]
    swept = tmp_path / "sweep"
    for i, n in enumerate((1, 3)):
        make_run(swept / f"{i}_job", "td3", "Pendulum-v1", 0, [100], [-500.0], extra=(f"algo.n_step={n}",))
    assert sorted(g.variant for g in group_runs(find_runs([swept]))) == ["td3 algo.n_step=1", "td3 algo.n_step=3"]
