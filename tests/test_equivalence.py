"""The fast agent (critic ensemble, batched matmuls, flat parameters with fused Adam and one-kernel lerp,
frozen-weight actor loss) against a plain reference TD3 written the textbook way: separate critic modules,
torch.optim.Adam, parameter loops."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from rl_cli.algorithms.networks import Actor, CriticEnsemble
from rl_cli.algorithms.normalizer import ObsNormalizer
from rl_cli.algorithms.td3.agent import TD3Agent
from rl_cli.replay.buffer import Batch

OBS, ACT, HIDDEN, B = 11, 3, [64, 64], 32


class RefCritic(nn.Module):
    def __init__(self, ensemble: CriticEnsemble, member: int):
        super().__init__()
        layers = []
        for i, layer in enumerate(ensemble.layers):
            linear = nn.Linear(*layer.weight.shape[1:])
            with torch.no_grad():
                linear.weight.copy_(layer.weight[member].T)
                linear.bias.copy_(layer.bias[member, 0])
            layers.append(linear)
            if i < len(ensemble.layers) - 1:
                layers.append(nn.ReLU())
        self.net = nn.Sequential(*layers)

    def forward(self, obs, act):
        return self.net(torch.cat([obs, act], -1))


class RefTD3:
    def __init__(self, agent: TD3Agent, n: int, seed: int):
        self.actor = copy.deepcopy(agent.actor)
        self.critics = [RefCritic(agent.critic, i) for i in range(n)]
        self.actor_t = copy.deepcopy(self.actor)
        self.critics_t = [copy.deepcopy(c) for c in self.critics]
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=1e-3, foreach=False)
        self.critic_opts = [torch.optim.Adam(c.parameters(), lr=1e-3, foreach=False) for c in self.critics]
        self.generator = torch.Generator().manual_seed(seed)
        self.d, self.noise, self.clip, self.gamma, self.tau = agent.policy_delay, agent.target_noise, \
            agent.target_noise_clip, agent.gamma, agent.tau
        self.it = 0

    def update(self, b: Batch):
        with torch.no_grad():
            a2 = self.actor_t(b.next_obs)
            if self.noise > 0:
                eps = torch.randn(a2.shape, generator=self.generator)
                a2 = (a2 + (eps * self.noise).clamp(-self.clip, self.clip)).clamp(-1, 1)
            q_next = torch.stack([c(b.next_obs, a2) for c in self.critics_t]).min(0).values
            y = b.rew[:, None] + self.gamma * (1 - b.terminated[:, None]) * q_next
        for critic, opt in zip(self.critics, self.critic_opts, strict=True):
            loss = ((critic(b.obs, b.act) - y) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        self.it += 1
        if self.it % self.d == 0:
            loss = -self.critics[0](b.obs, self.actor(b.obs)).mean()
            self.actor_opt.zero_grad()
            loss.backward()
            self.actor_opt.step()
            with torch.no_grad():
                pairs = [(self.actor_t, self.actor), *list(zip(self.critics_t, self.critics, strict=True))]
                for target, online in pairs:
                    for pt, p in zip(target.parameters(), online.parameters(), strict=True):
                        pt.mul_(1 - self.tau).add_(self.tau * p)


def assert_same(agent: TD3Agent, ref: RefTD3, n: int):
    for a, r in zip(agent.actor.parameters(), ref.actor.parameters(), strict=True):
        torch.testing.assert_close(a, r, atol=1e-5, rtol=0)
    for a, r in zip(agent.actor_target.parameters(), ref.actor_t.parameters(), strict=True):
        torch.testing.assert_close(a, r, atol=1e-5, rtol=0)
    for member in range(n):
        for ensemble, refs in ((agent.critic, ref.critics), (agent.critic_target, ref.critics_t)):
            linears = [m for m in refs[member].net if isinstance(m, nn.Linear)]
            for layer, linear in zip(ensemble.layers, linears, strict=True):
                torch.testing.assert_close(layer.weight[member].T, linear.weight, atol=1e-5, rtol=0)
                torch.testing.assert_close(layer.bias[member, 0], linear.bias, atol=1e-5, rtol=0)


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
@pytest.mark.parametrize("updates", [1, 3])
def test_fast_update_matches_reference(algo, updates):
    n, d, noise = (2, 2, 0.2) if algo == "td3" else (1, 1, 0.0)
    torch.manual_seed(0)
    agent = TD3Agent(Actor(OBS, ACT, HIDDEN), CriticEnsemble(OBS, ACT, HIDDEN, n), ObsNormalizer(OBS),
                     gamma=0.99, tau=0.05, policy_delay=d, target_noise=noise, target_noise_clip=0.5,
                     lr_actor=1e-3, lr_critic=1e-3, seed=7)
    ref = RefTD3(agent, n, seed=7)
    assert_same(agent, ref, n)
    g = torch.Generator().manual_seed(1)
    for _ in range(updates):
        batch = Batch(torch.randn(B, OBS, generator=g), torch.rand(B, ACT, generator=g) * 2 - 1,
                      torch.randn(B, generator=g), torch.randn(B, OBS, generator=g),
                      (torch.rand(B, generator=g) < 0.2).float())
        agent.update(batch)
        ref.update(batch)
    assert_same(agent, ref, n)
    # the check can fail: one more update on one side only breaks it
    agent.update(batch)
    with pytest.raises(AssertionError):
        assert_same(agent, ref, n)
