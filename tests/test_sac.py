"""SAC's mathematics, term by term, and the fast agent against a plain reference SAC written the textbook way."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from torch import nn
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from rl_cli.algorithms.networks import CriticEnsemble, GaussianActor, squashed_gaussian_log_prob
from rl_cli.algorithms.normalizer import ObsNormalizer
from rl_cli.algorithms.sac.agent import SACAgent
from rl_cli.replay.buffer import Batch

from .test_equivalence import RefCritic

OBS, ACT, HIDDEN, B = 5, 2, [32, 32], 16


def make_agent(seed: int = 0, **kwargs) -> SACAgent:
    torch.manual_seed(seed)
    settings = {"gamma": 0.99, "tau": 0.05, "lr_actor": 1e-3, "lr_critic": 1e-3, "lr_alpha": 1e-3, "seed": 3,
                **kwargs}
    return SACAgent(GaussianActor(OBS, ACT, HIDDEN), CriticEnsemble(OBS, ACT, HIDDEN, 2), ObsNormalizer(OBS),
                    **settings)


def batch(seed: int = 1) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(B, OBS, generator=g), torch.rand(B, ACT, generator=g) * 2 - 1,
                 torch.randn(B, generator=g), torch.randn(B, OBS, generator=g),
                 (torch.rand(B, generator=g) < 0.3).float())


def test_log_prob_equals_torch_distributions_normal_with_tanh_transform():
    torch.manual_seed(0)
    mean, log_std = torch.randn(64, ACT) * 2, torch.rand(64, ACT) * 3 - 2
    eps = torch.randn(64, ACT)
    u = mean + log_std.exp() * eps
    tanh = TanhTransform(cache_size=1)
    reference = TransformedDistribution(Normal(mean, log_std.exp()), [tanh])
    expected = reference.log_prob(tanh(u)).sum(-1, keepdim=True)  # the cache keeps u exact: no atanh round trip
    torch.testing.assert_close(squashed_gaussian_log_prob(u, eps, log_std), expected, atol=1e-4, rtol=1e-5)


def test_log_prob_stays_finite_where_tanh_saturates():
    u = torch.tensor([[30.0, -30.0]])
    log_prob = squashed_gaussian_log_prob(u, torch.zeros_like(u), torch.zeros_like(u))
    assert torch.isfinite(log_prob).all()
    # log(1 - tanh(u)^2) -> 2 (log 2 - |u|) for large |u|: the correction grows linearly, it does not blow up
    expected = 2 * (-0.5 * math.log(2 * math.pi)) - 2 * 2 * (math.log(2) - 30.0)
    assert log_prob.item() == pytest.approx(expected, rel=1e-5)


def test_log_std_is_bounded_and_actions_are_squashed():
    actor = GaussianActor(OBS, ACT, HIDDEN, log_std_min=-5.0, log_std_max=2.0)
    with torch.no_grad():
        actor.out.weight.mul_(1e4)  # push the raw log-std far out
        _, log_std = actor(torch.randn(256, OBS))
        action, _ = actor.sample(torch.randn(256, OBS))
    assert log_std.min() >= -5.0 and log_std.max() <= 2.0 and log_std.min() < -4.9 and log_std.max() > 1.9
    assert action.abs().max() <= 1.0


def test_td_target_is_min_target_q_minus_alpha_log_prob():
    agent = make_agent(init_alpha=0.5)
    b = batch()
    state = agent.generator.get_state()
    y = agent.td_target(b.rew, b.next_obs, b.terminated)
    agent.generator.set_state(state)  # the same draw of a' ~ pi(.|s')
    with torch.no_grad():
        a2, log_prob = agent.actor.sample(b.next_obs, agent.generator)
        q = torch.minimum(*agent.critic_target(b.next_obs, a2))
        expected = b.rew[:, None] + 0.99 * (1 - b.terminated[:, None]) * (q - 0.5 * log_prob)
    torch.testing.assert_close(y, expected)
    ended = b.terminated == 1
    torch.testing.assert_close(y[ended], b.rew[ended, None])  # terminated: no bootstrap at all


def test_critic_loss_is_the_sum_of_both_critics_mse():
    agent = make_agent()
    b = batch()
    y = torch.randn(B, 1)
    loss, _ = agent.critic_loss(b.obs, b.act, y)
    q = agent.critic(b.obs, b.act)
    assert loss.item() == pytest.approx(((q[0] - y) ** 2).mean().item() + ((q[1] - y) ** 2).mean().item(), rel=1e-6)


def test_actor_loss_is_alpha_log_prob_minus_min_q_and_leaves_the_critics_alone():
    agent = make_agent(init_alpha=0.3)
    b = batch()
    state = agent.generator.get_state()
    loss, _ = agent.actor_loss(b.obs)
    agent.generator.set_state(state)
    with torch.no_grad():
        a, lp = agent.actor.sample(b.obs, agent.generator)
        expected = (0.3 * lp - torch.minimum(*agent.critic(b.obs, a))).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    agent.critic_opt.params.grad.zero_()
    loss.backward()
    assert agent.critic_opt.params.grad.abs().sum() == 0  # the critics' weights get no gradient
    assert agent.temperature.log_alpha.grad is None or agent.temperature.log_alpha.grad.abs().sum() == 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.actor.parameters())


@pytest.mark.parametrize("entropy_vs_target", ["below", "above"])
def test_temperature_rises_when_the_entropy_is_below_its_target(entropy_vs_target):
    agent = make_agent(target_entropy=-2.0)
    # entropy = -log pi: log pi = 3 means entropy -3 (below the target -2); log pi = 1, entropy -1 (above)
    log_prob = torch.full((B, 1), 3.0 if entropy_vs_target == "below" else 1.0)
    before = agent.temperature().item()
    agent.alpha_opt.step(agent.alpha_loss(log_prob))
    after = agent.temperature().item()
    assert (after > before) if entropy_vs_target == "below" else (after < before)


def test_fixed_alpha_stays_fixed_and_default_target_entropy_is_minus_act_dim():
    agent = make_agent(init_alpha=0.2, autotune=False)
    assert agent.target_entropy == -ACT
    for _ in range(3):
        metrics = agent.update(batch())
    assert agent.temperature().item() == pytest.approx(0.2) and "alpha_loss" not in metrics


def test_soft_update_of_the_critics_every_update():
    agent = make_agent()
    online0, target0 = agent.critic_opt.params.clone(), agent.critic_target_params.clone()
    agent.update(batch())
    expected = 0.95 * target0 + 0.05 * agent.critic_opt.params
    torch.testing.assert_close(agent.critic_target_params, expected)
    assert not torch.equal(agent.critic_opt.params, online0)


class RefSAC:
    """SAC the textbook way: separate critics, torch.optim.Adam, torch.distributions, parameter loops."""

    def __init__(self, agent: SACAgent):
        self.actor = copy.deepcopy(agent.actor)
        self.critics = [RefCritic(agent.critic, i) for i in range(2)]
        self.critics_t = [copy.deepcopy(c) for c in self.critics]
        self.log_alpha = nn.Parameter(torch.zeros(1))
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=1e-3, foreach=False)
        self.critic_opts = [torch.optim.Adam(c.parameters(), lr=1e-3, foreach=False) for c in self.critics]
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=1e-3, foreach=False)
        self.generator = torch.Generator().manual_seed(3)
        self.gamma, self.tau, self.target_entropy = agent.gamma, agent.tau, agent.target_entropy

    def sample(self, obs):
        mean, log_std = self.actor(obs)
        eps = torch.randn(mean.shape, generator=self.generator)
        u = mean + log_std.exp() * eps
        dist = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform(cache_size=1)])
        action = dist.transforms[0](u)
        return action, dist.log_prob(action).sum(-1, keepdim=True)

    def update(self, b: Batch):
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a2, lp2 = self.sample(b.next_obs)
            q_next = torch.min(self.critics_t[0](b.next_obs, a2), self.critics_t[1](b.next_obs, a2))
            y = b.rew[:, None] + self.gamma * (1 - b.terminated[:, None]) * (q_next - alpha * lp2)
        for critic, opt in zip(self.critics, self.critic_opts, strict=True):
            loss = ((critic(b.obs, b.act) - y) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        a, lp = self.sample(b.obs)
        q = torch.min(self.critics[0](b.obs, a), self.critics[1](b.obs, a))
        actor_loss = (alpha * lp - q).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        alpha_loss = -(self.log_alpha * (lp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        with torch.no_grad():
            for target, online in zip(self.critics_t, self.critics, strict=True):
                for pt, p in zip(target.parameters(), online.parameters(), strict=True):
                    pt.mul_(1 - self.tau).add_(self.tau * p)


def assert_same(agent: SACAgent, ref: RefSAC) -> None:
    for a, r in zip(agent.actor.parameters(), ref.actor.parameters(), strict=True):
        torch.testing.assert_close(a, r, atol=1e-5, rtol=0)
    torch.testing.assert_close(agent.temperature.log_alpha, ref.log_alpha, atol=1e-6, rtol=0)
    for member in range(2):
        for ensemble, refs in ((agent.critic, ref.critics), (agent.critic_target, ref.critics_t)):
            linears = [m for m in refs[member].net if isinstance(m, nn.Linear)]
            for layer, linear in zip(ensemble.layers, linears, strict=True):
                torch.testing.assert_close(layer.weight[member].T, linear.weight, atol=1e-5, rtol=0)
                torch.testing.assert_close(layer.bias[member, 0], linear.bias, atol=1e-5, rtol=0)


@pytest.mark.parametrize("updates", [1, 4])
def test_fast_sac_matches_the_reference(updates):
    agent = make_agent()
    ref = RefSAC(agent)
    assert_same(agent, ref)
    for i in range(updates):
        b = batch(seed=10 + i)
        agent.update(b)
        ref.update(b)
    assert_same(agent, ref)
    agent.update(batch(seed=99))  # the check can fail: one more update on one side breaks it
    with pytest.raises(AssertionError):
        assert_same(agent, ref)


def test_state_dict_round_trip_continues_identically():
    agent, other = make_agent(seed=0), make_agent(seed=5)
    agent.update(batch(1))
    other.load_state_dict(copy.deepcopy(agent.state_dict()))
    agent.update(batch(2))
    other.update(batch(2))
    assert torch.equal(agent.actor_opt.params, other.actor_opt.params)
    assert torch.equal(agent.temperature.log_alpha, other.temperature.log_alpha)
