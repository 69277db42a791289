"""Flat parameter storage and FlatAdam against torch.optim.Adam (fused and per-parameter) and clip_grad_norm_."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from rl_cli.algorithms.networks import Actor, CriticEnsemble
from rl_cli.algorithms.optim import FlatAdam, flatten_parameters


def _loss(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    return module(x).pow(2).mean() + module(x).sum() * 0.1


def test_flatten_keeps_values_and_makes_views():
    torch.manual_seed(0)
    critic = CriticEnsemble(5, 2, [16, 16], n_critics=2)
    before = [p.detach().clone() for p in critic.parameters()]
    flat = flatten_parameters(critic)
    assert flat.numel() == sum(p.numel() for p in critic.parameters())
    for b, p in zip(before, critic.parameters(), strict=True):
        assert torch.equal(b, p) and p.is_leaf and p.requires_grad
        assert p.untyped_storage().data_ptr() == flat.untyped_storage().data_ptr()
    flat.add_(1.0)  # a write to the flat tensor is a write to every parameter
    for b, p in zip(before, critic.parameters(), strict=True):
        torch.testing.assert_close(p.detach(), b + 1.0)


def test_backward_accumulates_into_the_flat_gradient():
    torch.manual_seed(0)
    actor = Actor(4, 2, [8])
    reference = copy.deepcopy(actor)
    flat = flatten_parameters(actor)
    x = torch.randn(6, 4)
    actor(x).sum().backward()
    reference(x).sum().backward()
    expected = torch.cat([p.grad.reshape(-1) for p in reference.parameters()])
    torch.testing.assert_close(flat.grad, expected)
    assert flat.grad.abs().sum() > 0


@pytest.mark.parametrize(("weight_decay", "clip"), [(0.0, None), (1e-2, None), (0.0, 0.05)])
def test_flat_adam_matches_per_parameter_adam(weight_decay, clip):
    torch.manual_seed(0)
    flat_net = Actor(4, 2, [16, 16])
    plain_net = copy.deepcopy(flat_net)
    flat_opt = FlatAdam(flat_net, lr=1e-2, weight_decay=weight_decay, grad_clip_norm=clip)
    plain_opt = torch.optim.Adam(plain_net.parameters(), lr=1e-2, weight_decay=weight_decay, foreach=False)
    g = torch.Generator().manual_seed(1)
    start = [p.detach().clone() for p in plain_net.parameters()]
    for _ in range(4):
        x = torch.randn(8, 4, generator=g)
        flat_opt.step(_loss(flat_net, x))
        plain_opt.zero_grad()
        _loss(plain_net, x).backward()
        if clip is not None:
            norm = nn.utils.clip_grad_norm_(plain_net.parameters(), clip)
            assert norm > clip  # the clip is active, so the test can tell clipping from none
        plain_opt.step()
    for f, p, s in zip(flat_net.parameters(), plain_net.parameters(), start, strict=True):
        assert not torch.equal(p, s)
        torch.testing.assert_close(f, p, atol=1e-6, rtol=0)


def test_flat_adam_loads_a_per_parameter_adam_state():
    """Checkpoints written before flattening hold torch.optim.Adam's per-parameter state; they resume exactly."""
    torch.manual_seed(0)
    plain_net = Actor(4, 2, [16])
    plain_opt = torch.optim.Adam(plain_net.parameters(), lr=1e-2)
    g = torch.Generator().manual_seed(1)
    batches = [torch.randn(8, 4, generator=g) for _ in range(3)]
    for x in batches[:2]:
        plain_opt.zero_grad()
        _loss(plain_net, x).backward()
        plain_opt.step()
    flat_net = copy.deepcopy(plain_net)
    flat_opt = FlatAdam(flat_net, lr=1e-2)
    flat_opt.load_state_dict(copy.deepcopy(plain_opt.state_dict()))
    plain_opt.zero_grad()
    _loss(plain_net, batches[2]).backward()
    plain_opt.step()
    flat_opt.step(_loss(flat_net, batches[2]))
    for f, p in zip(flat_net.parameters(), plain_net.parameters(), strict=True):
        torch.testing.assert_close(f, p, atol=1e-6, rtol=0)
    assert int(flat_opt.state_dict()["state"][0]["step"]) == 3


@pytest.mark.parametrize("weight_decay", [0.0, 1e-2])
def test_flat_adam_is_torchs_fused_adam_to_the_bit_and_state_dicts_load_both_ways(weight_decay):
    """FlatAdam calls fused Adam's kernel itself (not through torch.optim): every bit and its state dict must be
    torch's, so that a run's numbers and its checkpoints are those of torch.optim.Adam(fused=True)."""
    torch.manual_seed(0)
    flat_net = Actor(4, 2, [16, 16])
    torch_net = copy.deepcopy(flat_net)
    flat_opt = FlatAdam(flat_net, lr=3e-3, weight_decay=weight_decay)
    torch_params = flatten_parameters(torch_net)
    torch_opt = torch.optim.Adam([torch_params], lr=3e-3, weight_decay=weight_decay, fused=True)
    assert flat_opt.state_dict() == torch_opt.state_dict()  # before the first step: no state yet
    g = torch.Generator().manual_seed(1)
    batches = [torch.randn(8, 4, generator=g) for _ in range(6)]

    def torch_step(x: torch.Tensor) -> None:
        torch_params.grad.zero_()
        _loss(torch_net, x).backward()
        torch_opt.step()

    for x in batches[:3]:
        flat_opt.step(_loss(flat_net, x))
        torch_step(x)
    assert torch.equal(flat_opt.params, torch_params)
    ours, theirs = flat_opt.state_dict(), torch_opt.state_dict()
    assert ours["param_groups"] == theirs["param_groups"]
    assert ours["state"].keys() == theirs["state"].keys() == {0}
    assert all(torch.equal(ours["state"][0][k], theirs["state"][0][k]) for k in ("step", "exp_avg", "exp_avg_sq"))

    # torch's state into a fresh FlatAdam (the constructor's lr is replaced by the saved one, as torch does),
    # ours into a fresh torch Adam: both continue exactly
    resumed_net = copy.deepcopy(torch_net)
    resumed = FlatAdam(resumed_net, lr=1.0, weight_decay=weight_decay)
    resumed.load_state_dict(copy.deepcopy(theirs))
    other_net = copy.deepcopy(flat_net)
    other_params = flatten_parameters(other_net)
    other = torch.optim.Adam([other_params], lr=1.0, weight_decay=weight_decay, fused=True)
    other.load_state_dict(copy.deepcopy(ours))
    for x in batches[3:]:
        torch_step(x)
        resumed.step(_loss(resumed_net, x))
        other_params.grad.zero_()
        _loss(other_net, x).backward()
        other.step()
    assert torch.equal(resumed.params, torch_params) and torch.equal(other_params, torch_params)
    assert int(resumed.state_dict()["state"][0]["step"]) == 6


def test_flat_adam_refuses_a_state_for_another_network_size():
    small_net = Actor(4, 2, [8])
    small, large = FlatAdam(small_net, lr=1e-3), FlatAdam(Actor(4, 2, [16]), lr=1e-3)
    small.step(_loss(small_net, torch.randn(3, 4)))
    with pytest.raises(ValueError, match="optimizer state for 58 parameters"):
        large.load_state_dict(small.state_dict())
