"""The TD3/DDPG update checked against hand computations on tiny fixed networks and batches."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

from rl_cli.algorithms.networks import Actor, CriticEnsemble, ensemble_linear
from rl_cli.algorithms.normalizer import ObsNormalizer
from rl_cli.algorithms.optim import flatten_parameters, soft_update
from rl_cli.algorithms.td3.agent import TD3Agent
from rl_cli.replay.buffer import Batch

OBS, ACT, HIDDEN, B = 3, 2, [5, 4], 6


def make_agent(n_critics=2, policy_delay=2, target_noise=0.2, target_noise_clip=0.5, gamma=0.9, tau=0.1,
               seed=0, reward_scale=1.0) -> TD3Agent:
    torch.manual_seed(seed)
    return TD3Agent(Actor(OBS, ACT, HIDDEN), CriticEnsemble(OBS, ACT, HIDDEN, n_critics), ObsNormalizer(OBS),
                    gamma=gamma, tau=tau, policy_delay=policy_delay, target_noise=target_noise,
                    target_noise_clip=target_noise_clip, lr_actor=1e-2, lr_critic=1e-2,
                    reward_scale=reward_scale, seed=seed)


def make_batch(seed=1, terminated=None) -> Batch:
    g = torch.Generator().manual_seed(seed)
    term = torch.tensor([0, 1, 0, 0, 1, 0], dtype=torch.float32) if terminated is None else terminated
    return Batch(torch.randn(B, OBS, generator=g), torch.rand(B, ACT, generator=g) * 2 - 1,
                 torch.randn(B, generator=g), torch.randn(B, OBS, generator=g), term)


def hand_critic(critic: CriticEnsemble, member: int, obs, act):
    x = torch.cat([obs, act], -1)
    layers = list(critic.layers)
    for i, layer in enumerate(layers):
        x = x @ layer.weight[member] + layer.bias[member, 0]
        if i < len(layers) - 1:
            x = F.relu(x)
    return x


def hand_actor(actor: Actor, obs):
    x = obs
    for layer in actor.hidden:
        x = F.relu(x @ layer.weight.T + layer.bias)
    return torch.tanh(x @ actor.out.weight.T + actor.out.bias)


def test_td3_target_equals_hand_computation():
    agent = make_agent()
    batch = make_batch()
    state = agent.generator.get_state()
    y = agent.td_target(batch.rew, batch.next_obs, batch.terminated)
    eps = torch.randn(B, ACT, generator=torch.Generator().set_state(state))
    with torch.no_grad():
        a_next = (hand_actor(agent.actor_target, batch.next_obs) + (0.2 * eps).clamp(-0.5, 0.5)).clamp(-1, 1)
        q1 = hand_critic(agent.critic_target, 0, batch.next_obs, a_next)
        q2 = hand_critic(agent.critic_target, 1, batch.next_obs, a_next)
        expected = batch.rew[:, None] + 0.9 * (1 - batch.terminated[:, None]) * torch.minimum(q1, q2)
    torch.testing.assert_close(y, expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("high_member", [0, 1])
def test_target_uses_minimum_of_target_critics(high_member):
    agent = make_agent(target_noise=0.0)
    with torch.no_grad():
        agent.critic_target.layers[-1].bias[high_member] += 100.0
    batch = make_batch(terminated=torch.zeros(B))
    y = agent.td_target(batch.rew, batch.next_obs, batch.terminated)
    low_member = 1 - high_member
    with torch.no_grad():
        q_low = hand_critic(agent.critic_target, low_member, batch.next_obs,
                            hand_actor(agent.actor_target, batch.next_obs))
    torch.testing.assert_close(y, batch.rew[:, None] + 0.9 * q_low)


def test_smoothing_noise_is_clipped_to_c_and_action_to_unit_box():
    agent = make_agent(target_noise=10.0, target_noise_clip=0.3)
    next_obs = torch.randn(4096, OBS)
    with torch.no_grad():
        plain = agent.actor_target(next_obs)
        smoothed = agent.target_action(next_obs)
    inside = (plain + 0.3 < 1) & (plain - 0.3 > -1)  # where the final clip cannot act
    diff = (smoothed - plain)[inside]
    assert diff.abs().max() <= 0.3 + 1e-6
    assert torch.isclose(diff.abs(), torch.tensor(0.3)).float().mean() > 0.9  # sigma >> c: nearly all clipped
    assert smoothed.abs().max() <= 1.0
    with torch.no_grad():
        agent.actor_target.out.bias.fill_(50.0)  # tanh saturates at 1; positive noise pushes past it
        saturated = agent.target_action(next_obs)
    assert saturated.max() == 1.0 and saturated.min() >= 1.0 - 0.3 - 1e-6
    assert 0.4 < (saturated == 1.0).float().mean() < 0.6  # the half with positive noise is clipped to 1


def _snapshot(module):
    return [p.detach().clone() for p in module.parameters()]


def _changed(before, module):
    return any(not torch.equal(b, p) for b, p in zip(before, module.parameters(), strict=False))


def test_actor_and_targets_change_exactly_every_dth_critic_update():
    d = 3
    agent = make_agent(policy_delay=d)
    batch = make_batch()
    for update in range(1, 3 * d + 2):
        actor, actor_t = _snapshot(agent.actor), _snapshot(agent.actor_target)
        critic, critic_t = _snapshot(agent.critic), _snapshot(agent.critic_target)
        metrics = agent.update(batch)
        due = update % d == 0
        assert _changed(critic, agent.critic)
        assert _changed(actor, agent.actor) == due
        assert _changed(actor_t, agent.actor_target) == due
        assert _changed(critic_t, agent.critic_target) == due
        assert ("actor_loss" in metrics) == due
    assert agent.updates == 3 * d + 1


def test_soft_update_formula():
    torch.manual_seed(0)
    online, target = Actor(OBS, ACT, HIDDEN), Actor(OBS, ACT, HIDDEN)
    before = _snapshot(target)
    soft_update(flatten_parameters(target), flatten_parameters(online), 0.25)
    for b, o, t in zip(before, online.parameters(), target.parameters(), strict=True):
        assert not torch.equal(t, b)
        torch.testing.assert_close(t, 0.25 * o + 0.75 * b)


def test_losses_match_their_definitions():
    agent = make_agent(policy_delay=1)
    batch = make_batch()
    state = agent.generator.get_state()
    y = agent.td_target(batch.rew, batch.next_obs, batch.terminated)
    with torch.no_grad():
        q = [hand_critic(agent.critic, i, batch.obs, batch.act) for i in range(2)]
        critic_loss = sum(((qi - y) ** 2).mean() for qi in q)
    actor_before = copy.deepcopy(agent.actor)
    agent.generator.set_state(state)
    metrics = agent.update(batch)
    torch.testing.assert_close(metrics["critic_loss"], critic_loss)
    # the actor step follows the critic step: -mean Q_1(s, mu(s)) with the stepped critic, pre-step actor
    with torch.no_grad():
        actor_loss = -hand_critic(agent.critic, 0, batch.obs, hand_actor(actor_before, batch.obs)).mean()
    torch.testing.assert_close(metrics["actor_loss"], actor_loss)


def test_actor_loss_is_minus_mean_q1_and_leaves_critics_alone():
    agent = make_agent(policy_delay=1)
    obs = make_batch().obs
    actions = agent.actor(obs)
    q1 = agent.critic.q1_frozen(obs, actions)
    with torch.no_grad():
        torch.testing.assert_close(q1, hand_critic(agent.critic, 0, obs, actions))
    (-q1.mean()).backward()
    # gradients are views into one flat zeroed tensor per network: the critic's stay zero
    assert not agent.critic_opt.params.grad.any()
    assert all(p.grad.any() for p in agent.actor.parameters())


def test_ddpg_has_one_critic_and_no_smoothing():
    agent = make_agent(n_critics=1, policy_delay=1, target_noise=0.0)
    assert agent.critic.layers[0].weight.shape[0] == 1
    next_obs = make_batch().next_obs
    state = agent.generator.get_state()
    with torch.no_grad():
        torch.testing.assert_close(agent.target_action(next_obs), agent.actor_target(next_obs))
    assert torch.equal(agent.generator.get_state(), state)  # no random draw: the knob is inert
    batch = make_batch()
    y = agent.td_target(batch.rew, batch.next_obs, batch.terminated)
    with torch.no_grad():
        q = hand_critic(agent.critic_target, 0, batch.next_obs, hand_actor(agent.actor_target, batch.next_obs))
    torch.testing.assert_close(y, batch.rew[:, None] + 0.9 * (1 - batch.terminated[:, None]) * q)


def test_terminated_stops_bootstrap_and_truncated_does_not():
    agent = make_agent(target_noise=0.0, reward_scale=2.0)
    batch = make_batch()
    done = agent.td_target(batch.rew, batch.next_obs, torch.ones(B))
    torch.testing.assert_close(done, 2.0 * batch.rew[:, None])
    alive = agent.td_target(batch.rew, batch.next_obs, torch.zeros(B))
    with torch.no_grad():
        a = hand_actor(agent.actor_target, batch.next_obs)
        q = torch.minimum(hand_critic(agent.critic_target, 0, batch.next_obs, a),
                          hand_critic(agent.critic_target, 1, batch.next_obs, a))
    torch.testing.assert_close(alive, 2.0 * batch.rew[:, None] + 0.9 * q)


def test_ensemble_members_initialise_like_independent_linears():
    torch.manual_seed(0)
    critic = CriticEnsemble(OBS, ACT, [64], n_critics=2)
    w = critic.layers[0].weight
    bound = 1 / (OBS + ACT) ** 0.5
    assert w.abs().max() <= bound and w.abs().max() > 0.9 * bound
    assert not torch.equal(w[0], w[1])


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize(("n", "batch", "width"), [(1, 6, 4), (2, 64, 32), (2, 256, 256), (3, 100, 256),
                                                   (10, 256, 64)])
def test_ensemble_output_layer_gradients_are_autograds_bits(n, batch, width, threads):
    """The critics' output layer computes its backward without batched products (networks._OutputLayer): its
    output and its bias, input and weight gradients must be autograd's for torch.baddbmm bit for bit, through a loss
    shaped like the critic loss (whose gradient reaches the layer expanded from a scalar)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        g = torch.Generator().manual_seed(n * batch + width)
        bias = torch.randn(n, 1, 1, generator=g)
        x = torch.randn(n, batch, width, generator=g).relu_()
        weight = torch.randn(n, width, 1, generator=g) / width ** 0.5
        y = torch.randn(batch, 1, generator=g)
        results = []
        for fn in (torch.baddbmm, ensemble_linear):
            leaves = [t.clone().requires_grad_(True) for t in (bias, x, weight)]
            q = fn(*leaves)
            (q - y).pow(2).mean(dim=(1, 2)).sum().backward()
            results.append([q.detach(), *(t.grad for t in leaves)])
    finally:
        torch.set_num_threads(previous)
    for name, expected, got in zip(("output", "bias grad", "input grad", "weight grad"), *results, strict=True):
        assert torch.equal(expected, got), name
