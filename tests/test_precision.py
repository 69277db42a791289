"""precision=bf16: the networks' matrix products run in bf16; targets, losses, the min over critics, gradients,
master weights and optimiser state stay fp32; fp32 (the default) runs no bf16 at all."""

from __future__ import annotations

import pytest
import torch

from rl_cli.algorithms.sac.agent import SACAgent
from rl_cli.algorithms.td3.agent import TD3Agent
from rl_cli.replay.buffer import Batch
from rl_cli.training import build as build_module
from rl_cli.training.build import build_agent

from .conftest import TINY, algo_options, compose_cfg, train_cli

OBS, ACT, B = 5, 2, 32


def agent_for(algo: str, precision: str, seed: int = 0) -> TD3Agent | SACAgent:
    torch.manual_seed(seed)
    cfg = compose_cfg([f"algo={algo}", f"precision={precision}", "network.hidden_sizes=[32,32]"])
    return build_agent(cfg, OBS, ACT, torch.device("cpu"))


def batch(seed: int = 1) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(obs=torch.randn(B, OBS, generator=g), act=torch.rand(B, ACT, generator=g) * 2 - 1,
                 rew=torch.randn(B, generator=g), next_obs=torch.randn(B, OBS, generator=g),
                 terminated=(torch.rand(B, generator=g) < 0.2).float())


def linear_output_dtypes(agent) -> tuple[list[torch.dtype], list[torch.dtype]]:
    """The dtypes of the hidden and of the output linear layers' results during what follows (forward hooks)."""
    hidden: list[torch.dtype] = []
    output: list[torch.dtype] = []
    hidden_layers, output_layers = linear_layers(agent)
    for layer in hidden_layers:
        layer.register_forward_hook(lambda _m, _i, out: hidden.append(out.dtype))
    for layer in output_layers:
        layer.register_forward_hook(lambda _m, _i, out: output.append(out.dtype))
    return hidden, output


def linear_layers(agent) -> tuple[list[torch.nn.Module], list[torch.nn.Module]]:
    """The trained networks' hidden linear layers and their output layers (actions, Q-values, embeddings)."""
    if hasattr(agent, "encoder"):  # TD7: SALE's encoder, actor and critics
        enc, actor, critic = agent.encoder, agent.actor, agent.critic
        return ([enc.zs1, enc.zs2, enc.zsa1, enc.zsa2, actor.l0, actor.l1, actor.l2, critic.sa, critic.l1, critic.l2],
                [enc.zs3, enc.zsa3, actor.l3, critic.out])
    return [*agent.actor.hidden, *agent.critic.layers[:-1]], [agent.actor.out, agent.critic.layers[-1]]


@pytest.mark.parametrize("algo", algo_options())
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_update_matmuls_follow_precision_and_everything_else_is_fp32(algo, precision):
    agent = agent_for(algo, precision)
    hidden, output = linear_output_dtypes(agent)
    for _ in range(2):  # TD3's actor step comes on the second update
        metrics = agent.update(batch())
    expected = torch.bfloat16 if precision == "bf16" else torch.float32
    assert hidden and set(hidden) == {expected}
    assert output and set(output) == {torch.float32}  # the output layers run in fp32 under bf16 too
    assert all(value.dtype == torch.float32 for value in metrics.values()), metrics
    for opt in [agent.actor_opt, agent.critic_opt, *([agent.encoder_opt] if hasattr(agent, "encoder_opt") else [])]:
        assert opt.params.dtype == torch.float32 and opt.params.grad.dtype == torch.float32
        state = opt.state_dict()["state"][0]
        assert state["exp_avg"].dtype == torch.float32 and state["exp_avg_sq"].dtype == torch.float32


@pytest.mark.parametrize("path", ["forward", "forward_frozen", "q1_frozen"])
def test_bf16_q_values_keep_fp32_resolution(path):
    """Q near 350 (as on HalfCheetah): bf16 output layers gave ~30 distinct values for 8192 inputs (a step of 2);
    with the output layer in fp32 nearly every input gets its own value, within bf16's error of the fp32 one."""
    fp32, bf16 = agent_for("td3", "fp32"), agent_for("td3", "bf16")
    with torch.no_grad():
        fp32.critic.layers[-1].bias.fill_(350.0)
    bf16.critic.load_state_dict(fp32.critic.state_dict())
    g = torch.Generator().manual_seed(3)
    obs, act = torch.randn(8192, OBS, generator=g), torch.rand(8192, ACT, generator=g) * 2 - 1
    q32 = getattr(fp32.critic, path)(obs, act)
    with torch.no_grad(), bf16.matmuls():
        q16 = getattr(bf16.critic, path)(obs, act)
    assert q16.dtype == torch.float32
    assert q16.unique().numel() > 4000, q16.unique().numel()
    assert torch.allclose(q16, q32, atol=0.05)


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_bf16_targets_and_losses_are_fp32_on_the_networks_fp32_outputs(algo):
    """Inside the update's autocast: Q and actions come back fp32, and y, the min over critics and the critic
    loss are computed from them in fp32 (the same formula as outside, on the same values)."""
    agent = agent_for(algo, "bf16")
    data = batch()
    with agent.matmuls():
        q = agent.critic(data.obs, data.act)
        assert q.dtype == torch.float32
        if algo == "td3":
            y = agent.td_target(data.rew, data.next_obs, data.terminated)
            action = agent.actor_target(data.next_obs)
            assert action.dtype == torch.float32
        else:
            state = agent.generator.get_state()
            y = agent.td_target(data.rew, data.next_obs, data.terminated)
            agent.generator.set_state(state)
            action, log_prob = agent.actor.sample(data.next_obs, agent.generator)
            assert action.dtype == torch.float32 and log_prob.dtype == torch.float32
        loss, _ = agent.critic_loss(data.obs, data.act, y)
    assert y.dtype == torch.float32 and loss.dtype == torch.float32
    assert torch.equal(loss, (q - y).pow(2).mean(dim=(1, 2)).sum())
    if algo == "sac":
        with agent.matmuls():
            q_next = agent.critic_target(data.next_obs, action)
        assert q_next.dtype == torch.float32
        soft = q_next.amin(dim=0) - agent.alpha * log_prob
        expected = data.rew.unsqueeze(-1) + agent.gamma * (1 - data.terminated.unsqueeze(-1)) * soft
        assert torch.equal(y, expected)


def test_bf16_is_close_to_fp32_but_not_equal():
    """The same weights give Q values within bf16's rounding of fp32's, and not identical ones: bf16 really ran."""
    fp32, bf16 = agent_for("td3", "fp32"), agent_for("td3", "bf16")
    bf16.critic.load_state_dict(fp32.critic.state_dict())
    data = batch()
    q32 = fp32.critic(data.obs, data.act)
    with bf16.matmuls():
        q16 = bf16.critic(data.obs, data.act)
    assert not torch.equal(q32, q16)
    assert torch.allclose(q32, q16, rtol=0.05, atol=0.02)


def test_acting_stays_fp32_under_bf16():
    agent = agent_for("sac", "bf16")
    hidden, output = linear_output_dtypes(agent)
    agent.act(torch.randn(1, OBS))
    agent.explore(torch.randn(1, OBS).numpy(), step=0)
    assert hidden and output and set(hidden + output) == {torch.float32}


def test_bf16_on_a_cpu_without_bf16_units_says_so_in_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(build_module, "has_native_bf16", lambda device: False)
    # small networks: bf16 updates are emulated (slow) on CPUs like the one this pretends to be
    result = train_cli(*TINY, "precision=bf16", "total_steps=300", "network.hidden_sizes=[32,32]",
                       f"hydra.run.dir={tmp_path / 'run'}")
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stderr.splitlines() if "precision=bf16" in line]
    assert len(lines) == 1 and "emulated" in lines[0], result.stderr


def test_precision_must_be_fp32_or_bf16(tmp_path):
    result = train_cli(*TINY, "precision=fp16", f"hydra.run.dir={tmp_path / 'run'}")
    assert result.returncode != 0
    assert "precision" in result.stderr and "bf16" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
