"""TD7 term by term: each loss and rule against its formula, then the fast agent (critic ensemble, flat parameters,
fused Adam) against a plain reference written as the authors wrote TD7.py (sfujim/TD7 c1c280d): two separate
critic heads, torch.optim.Adam, load_state_dict copies, maybe_train_and_checkpoint's bookkeeping."""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from rl_cli.algorithms.normalizer import ObsNormalizer
from rl_cli.algorithms.td7.agent import TD7Agent, lap_huber
from rl_cli.algorithms.td7.networks import Encoder, SALEActor, SALECritics, avg_l1_norm
from rl_cli.replay.buffer import Batch

OBS, ACT, ZS, HIDDEN, B = 6, 2, 8, 16, 12


def make_agent(seed: int = 0, **kwargs) -> TD7Agent:
    torch.manual_seed(seed)
    settings = {"gamma": 0.99, "tau": 1.0, "policy_delay": 2, "target_noise": 0.2, "target_noise_clip": 0.5,
                "target_every": 3, "lr_actor": 1e-3, "lr_critic": 1e-3, "lr_encoder": 1e-3, "lap_alpha": 0.4,
                "lap_min_priority": 1.0, "policy_checkpoints": True, "checkpoint_episodes": 1,
                "checkpoint_episodes_late": 20, "checkpoint_late_after": 750_000, "checkpoint_reset_weight": 0.9,
                "seed": 5, **kwargs}
    return TD7Agent(Encoder(OBS, ACT, ZS, HIDDEN, "elu"), SALEActor(OBS, ACT, ZS, HIDDEN, "relu"),
                    SALECritics(OBS, ACT, ZS, HIDDEN, 2, "elu"), ObsNormalizer(OBS), **settings)


def batch(g: torch.Generator) -> Batch:
    return Batch(torch.randn(B, OBS, generator=g), torch.rand(B, ACT, generator=g) * 2 - 1,
                 torch.randn(B, generator=g) * 3, torch.randn(B, OBS, generator=g),
                 (torch.rand(B, generator=g) < 0.2).float())


def test_avg_l1_norm_gives_unit_mean_absolute_value():
    x = torch.randn(5, 7) * 30
    torch.testing.assert_close(avg_l1_norm(x).abs().mean(-1), torch.ones(5))
    torch.testing.assert_close(avg_l1_norm(x), x / x.abs().mean(-1, keepdim=True))
    assert torch.equal(avg_l1_norm(torch.zeros(2, 3)), torch.zeros(2, 3))  # eps keeps it finite


def test_lap_huber_is_quadratic_below_min_priority_and_linear_above():
    td = torch.tensor([0.5, 2.0, 0.1, 3.0]).reshape(2, 2, 1)  # [critics, batch, 1]
    expected = ((0.5 * 0.5**2 + 0.5 * 0.1**2) + (2.0 + 3.0)) / 2  # summed over critics, averaged over the batch
    assert lap_huber(td, 1.0).item() == pytest.approx(expected)
    assert lap_huber(td, 4.0).item() == pytest.approx(0.5 * (0.25 + 0.01 + 4 + 9) / 2)


def test_td_target_clips_the_target_q_to_the_range_seen_at_the_last_copy():
    agent = make_agent(target_noise=0.0)
    b = batch(torch.Generator().manual_seed(1))
    zs = agent.target_encoder.zs(b.next_obs)
    act = agent.actor_target(b.next_obs, zs)
    q = agent.critic_target(b.next_obs, act, agent.target_encoder.zsa(zs, act), zs).amin(0).detach()
    for lo, hi in ((0.0, 0.0), (-0.05, 0.02), (-1e3, 1e3)):
        agent.target_min, agent.target_max = torch.tensor(lo), torch.tensor(hi)
        y = agent.td_target(b.rew, b.next_obs, b.terminated)
        expected = b.rew[:, None] + 0.99 * (1 - b.terminated[:, None]) * q.clamp(lo, hi)
        torch.testing.assert_close(y, expected)
    assert not torch.equal(q.clamp(-0.05, 0.02), q)  # the clip did bite in the middle case


def test_encoder_loss_predicts_the_next_state_embedding_and_leaves_it_alone():
    agent = make_agent()
    b = batch(torch.Generator().manual_seed(2))
    loss = agent.encoder_loss(b.obs, b.act, b.next_obs)
    enc = agent.encoder
    expected = F.mse_loss(enc.zsa(enc.zs(b.obs), b.act), enc.zs(b.next_obs).detach())
    torch.testing.assert_close(loss, expected)
    loss.backward()
    # zs(s') is a constant: its gradient would also reach zs3 through the next state, so compare with autograd's
    # gradient of the loss written with the constant
    grads = [p.grad.clone() for p in enc.parameters()]
    for p in enc.parameters():
        p.grad.zero_()
    expected.backward()
    for got, want in zip(grads, [p.grad for p in enc.parameters()], strict=True):
        torch.testing.assert_close(got, want)


def test_actor_loss_is_minus_the_mean_of_both_critics_and_trains_the_actor_only():
    agent = make_agent()
    b = batch(torch.Generator().manual_seed(3))
    zs = agent.fixed_encoder.zs(b.obs).detach()
    loss = agent.actor_loss(b.obs, zs)
    act = agent.actor(b.obs, zs)
    q = agent.critic(b.obs, act, agent.fixed_encoder.zsa(zs, act), zs)
    torch.testing.assert_close(loss, -q.mean())
    assert not torch.allclose(q[0], q[1])  # two different critics, both in the mean
    for p in (*agent.critic.parameters(), *agent.actor.parameters()):
        p.grad.zero_()
    loss.backward()
    assert all(not p.grad.any() for p in agent.critic.parameters())
    assert all(p.grad is None or not p.grad.any() for p in agent.fixed_encoder.parameters())
    assert any(p.grad.any() for p in agent.actor.parameters())


def test_priorities_are_the_larger_td_error_clamped_below_and_raised_to_alpha():
    agent = make_agent()
    b = batch(torch.Generator().manual_seed(4))
    zs = agent.fixed_encoder.zs(b.obs)
    q = agent.critic(b.obs, b.act, agent.fixed_encoder.zsa(zs, b.act), zs).detach()
    y = agent.td_target(b.rew, b.next_obs, b.terminated)
    agent.update(b)
    td = (q - y).abs().amax(0).squeeze(-1)
    torch.testing.assert_close(agent.priorities().values, td.clamp(min=1.0).pow(0.4))
    assert (td < 1).any() and (td > 1).any()  # both sides of the clamp were exercised
    assert not agent.priorities().reset_max  # no copy at the first update (target_every=3)


def test_targets_and_encoders_are_copied_every_target_every_updates():
    agent = make_agent(target_every=3)
    g = torch.Generator().manual_seed(5)
    initial = copy.deepcopy(agent.encoder.state_dict())
    for update in range(1, 7):
        before_fixed = copy.deepcopy(agent.fixed_encoder.state_dict())
        agent.update(batch(g))
        copied = update % 3 == 0
        assert agent.priorities().reset_max == copied
        same_critic = all(torch.equal(a, t) for a, t in zip(agent.critic.parameters(),
                                                            agent.critic_target.parameters(), strict=True))
        assert same_critic == copied  # the critics train every update
        if copied:
            assert all(torch.equal(a, t) for a, t in zip(agent.actor.parameters(), agent.actor_target.parameters(),
                                                          strict=True))
        if copied:
            trained = agent.encoder.state_dict()
            assert all(torch.equal(a, trained[k]) for k, a in agent.fixed_encoder.state_dict().items())
            assert all(torch.equal(a, before_fixed[k]) for k, a in agent.target_encoder.state_dict().items())
            assert agent.target_max.item() == agent.seen_max.item() > agent.target_min.item()
        elif update < 3:  # untouched until the first copy; the value clip stays at [0, 0]
            assert all(torch.equal(a, initial[k]) for k, a in agent.fixed_encoder.state_dict().items())
            assert agent.target_min.item() == agent.target_max.item() == 0.0


class AuthorsCheckpointing:
    """maybe_train_and_checkpoint and train_and_reset as TD7.py has them, counting what would be trained."""

    def __init__(self, late_after: int = 75e4, max_eps_when_checkpointing: int = 20):
        self.eps_since_update, self.timesteps_since_update, self.max_eps_before_update = 0, 0, 1
        self.min_return, self.best_min_return, self.training_steps = 1e8, -1e8, 0
        self.late_after, self.late_episodes, self.checkpoints = late_after, max_eps_when_checkpointing, []

    def maybe_train_and_checkpoint(self, ep_timesteps, ep_return, policy):
        self.eps_since_update += 1
        self.timesteps_since_update += ep_timesteps
        self.min_return = min(self.min_return, ep_return)
        if self.min_return < self.best_min_return:
            self.train_and_reset()
        elif self.eps_since_update == self.max_eps_before_update:
            self.best_min_return = self.min_return
            self.checkpoints.append(policy)
            self.train_and_reset()

    def train_and_reset(self):
        for _ in range(self.timesteps_since_update):
            if self.training_steps == self.late_after:
                self.best_min_return *= 0.9
                self.max_eps_before_update = self.late_episodes
            self.training_steps += 1
        self.eps_since_update, self.timesteps_since_update, self.min_return = 0, 0, 1e8


def test_policy_checkpoints_follow_the_authors_assessment_early_and_late():
    """A return sequence through both the agent (its updates made when it says so, as the loop does) and the
    authors' bookkeeping: the same episodes trigger training, the same policies become checkpoints, and the
    switch to 20-episode assessments with the lowered score happens at the same update."""
    agent = make_agent(checkpoint_late_after=40, checkpoint_episodes_late=3)
    authors = AuthorsCheckpointing(late_after=40, max_eps_when_checkpointing=3)
    g = torch.Generator().manual_seed(6)
    returns = torch.Generator().manual_seed(7)
    owed, trained_at, checkpoints = 0, [], []
    for episode in range(30):
        episode_return = float(torch.randn(1, generator=returns)) * 100 - 200 + 5 * episode
        length = 7
        owed += length
        policy = agent.updates  # which policy collected the episode: named by its update count
        before = agent.flat["checkpoint_actor"].clone()
        authors.maybe_train_and_checkpoint(length, episode_return, policy)
        if agent.assess_episode(episode_return, length):
            trained_at.append(episode)
            for _ in range(owed):
                agent.update(batch(g))
            owed = 0
        if not torch.equal(before, agent.flat["checkpoint_actor"]):
            checkpoints.append(policy)
        assert agent.updates == authors.training_steps, episode
    assert checkpoints == authors.checkpoints[1:]  # the first checkpoint copies the untrained actor: no change
    assert agent.episodes_per_assessment == authors.max_eps_before_update == 3
    assert agent.checkpoint_score == pytest.approx(authors.best_min_return)
    assert len(trained_at) < 30  # some assessments ran over several episodes
    assert len(authors.checkpoints) >= 3


class RefTD7:
    """TD7.Agent.train as the authors wrote it, on the same initial weights."""

    def __init__(self, agent: TD7Agent):
        self.encoder = copy.deepcopy(agent.encoder)
        self.actor = copy.deepcopy(agent.actor)
        self.q1, self.q2 = (self._head(agent.critic, i) for i in range(2))
        self.fixed_encoder = copy.deepcopy(self.encoder)
        self.fixed_encoder_target = copy.deepcopy(self.encoder)
        self.actor_target = copy.deepcopy(self.actor)
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        adam = {"lr": 1e-3, "foreach": False}
        self.encoder_opt = torch.optim.Adam(self.encoder.parameters(), **adam)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), **adam)
        self.critic_opt = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], **adam)
        self.generator = torch.Generator().manual_seed(5)
        self.training_steps, self.max, self.min, self.max_target, self.min_target = 0, -1e8, 1e8, 0, 0
        self.priority = None

    @staticmethod
    def _head(critic: SALECritics, member: int) -> nn.ModuleList:
        layers = nn.ModuleList()
        for ensemble in (critic.sa, critic.l1, critic.l2, critic.out):
            linear = nn.Linear(*ensemble.weight.shape[1:])
            with torch.no_grad():
                linear.weight.copy_(ensemble.weight[member].T)
                linear.bias.copy_(ensemble.bias[member, 0])
            layers.append(linear)
        return layers

    @staticmethod
    def _q(head, state, action, zsa, zs):
        q = avg_l1_norm(head[0](torch.cat([state, action], 1)))
        q = torch.cat([q, zsa, zs], 1)
        return head[3](F.elu(head[2](F.elu(head[1](q)))))

    def critic(self, heads, state, action, zsa, zs):
        return torch.cat([self._q(h, state, action, zsa, zs) for h in heads], 1)

    def train(self, b: Batch):
        self.training_steps += 1
        state, action, next_state = b.obs, b.act, b.next_obs
        reward, not_done = b.rew[:, None], 1 - b.terminated[:, None]
        with torch.no_grad():
            next_zs = self.encoder.zs(next_state)
        encoder_loss = F.mse_loss(self.encoder.zsa(self.encoder.zs(state), action), next_zs)
        self.encoder_opt.zero_grad()
        encoder_loss.backward()
        self.encoder_opt.step()
        with torch.no_grad():
            fixed_target_zs = self.fixed_encoder_target.zs(next_state)
            noise = (torch.randn(action.shape, generator=self.generator) * 0.2).clamp(-0.5, 0.5)
            next_action = (self.actor_target(next_state, fixed_target_zs) + noise).clamp(-1, 1)
            fixed_target_zsa = self.fixed_encoder_target.zsa(fixed_target_zs, next_action)
            q_target = self.critic((self.q1_t, self.q2_t), next_state, next_action, fixed_target_zsa,
                                   fixed_target_zs).min(1, keepdim=True)[0]
            q_target = reward + not_done * 0.99 * q_target.clamp(self.min_target, self.max_target)
            self.max, self.min = max(self.max, float(q_target.max())), min(self.min, float(q_target.min()))
            fixed_zs = self.fixed_encoder.zs(state)
            fixed_zsa = self.fixed_encoder.zsa(fixed_zs, action)
        q = self.critic((self.q1, self.q2), state, action, fixed_zsa, fixed_zs)
        td_loss = (q - q_target).abs()
        critic_loss = torch.where(td_loss < 1, 0.5 * td_loss.pow(2), td_loss).sum(1).mean()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        self.priority = td_loss.max(1)[0].clamp(min=1).pow(0.4)
        if self.training_steps % 2 == 0:
            actor = self.actor(state, fixed_zs)
            fixed_zsa = self.fixed_encoder.zsa(fixed_zs, actor)
            actor_loss = -self.critic((self.q1, self.q2), state, actor, fixed_zsa, fixed_zs).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
        if self.training_steps % 3 == 0:
            self.actor_target.load_state_dict(self.actor.state_dict())
            self.q1_t.load_state_dict(self.q1.state_dict())
            self.q2_t.load_state_dict(self.q2.state_dict())
            self.fixed_encoder_target.load_state_dict(self.fixed_encoder.state_dict())
            self.fixed_encoder.load_state_dict(self.encoder.state_dict())
            self.max_target, self.min_target = self.max, self.min


def assert_same(agent: TD7Agent, ref: RefTD7) -> None:
    pairs = [(agent.encoder, ref.encoder), (agent.fixed_encoder, ref.fixed_encoder),
             (agent.target_encoder, ref.fixed_encoder_target), (agent.actor, ref.actor),
             (agent.actor_target, ref.actor_target)]
    for ours, theirs in pairs:
        for a, r in zip(ours.parameters(), theirs.parameters(), strict=True):
            torch.testing.assert_close(a, r, atol=1e-5, rtol=0)
    for ensemble, heads in ((agent.critic, (ref.q1, ref.q2)), (agent.critic_target, (ref.q1_t, ref.q2_t))):
        for member, head in enumerate(heads):
            for layer, linear in zip((ensemble.sa, ensemble.l1, ensemble.l2, ensemble.out), head, strict=True):
                torch.testing.assert_close(layer.weight[member].T, linear.weight, atol=1e-5, rtol=0)
                torch.testing.assert_close(layer.bias[member, 0], linear.bias, atol=1e-5, rtol=0)
    assert agent.target_max.item() == pytest.approx(ref.max_target, abs=1e-5)
    assert agent.target_min.item() == pytest.approx(ref.min_target, abs=1e-5)


@pytest.mark.parametrize("updates", [1, 4, 7])
def test_fast_td7_matches_the_reference(updates):
    agent = make_agent()
    ref = RefTD7(agent)
    assert_same(agent, ref)
    g = torch.Generator().manual_seed(8)
    for _ in range(updates):
        b = batch(g)
        agent.update(b)
        ref.train(b)
        torch.testing.assert_close(agent.priorities().values, ref.priority, atol=1e-5, rtol=0)
    assert_same(agent, ref)
    agent.update(b)  # the check can fail: one more update on one side only breaks it
    with pytest.raises(AssertionError):
        assert_same(agent, ref)


def test_state_dict_round_trip_continues_identically():
    agent = make_agent()
    g = torch.Generator().manual_seed(9)
    for _ in range(4):
        agent.update(batch(g))
    agent.assess_episode(-50.0, 7)
    twin = make_agent(seed=1)
    twin.load_state_dict(copy.deepcopy(agent.state_dict()))
    for _ in range(3):
        b = batch(g)
        agent.update(b)
        twin.update(b)
    for a, t in zip(agent.state_dict()["critic"].values(), twin.state_dict()["critic"].values(), strict=True):
        assert torch.equal(a, t)
    assert twin.checkpoint_score == agent.checkpoint_score == -50.0
    assert math.isinf(make_agent().checkpoint_score)


def test_evaluation_runs_the_checkpoint_and_exploration_the_current_policy():
    agent = make_agent()
    g = torch.Generator().manual_seed(10)
    obs = torch.randn(4, OBS)
    first = agent.act(obs).clone()
    for _ in range(6):
        agent.update(batch(g))
    assert torch.equal(agent.act(obs), first)  # no checkpoint yet: the initial policy
    assert agent.assess_episode(-10.0, 7)
    with torch.no_grad():
        expected = agent.actor(obs, agent.fixed_encoder.zs(obs))
    torch.testing.assert_close(agent.act(obs), expected)
    torch.testing.assert_close(agent.policy_network()(obs), expected)
    uncheckpointed = make_agent(policy_checkpoints=False)
    assert uncheckpointed.assess_episode(-1e9, 7) and uncheckpointed.policy_network().actor is uncheckpointed.actor
