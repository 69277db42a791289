"""TD7's networks (Fujimoto et al. 2023, sfujim/TD7 TD7.py): SALE's encoders, the actor and the critics that take
its embeddings, and the policy module that evaluation and export run.

    zs  = AvgL1Norm(f(s))                  the state embedding (f: linear, act, linear, act, linear)
    zsa = g([zs, a])                       the state-action embedding, trained to predict the next zs
    pi(s, zs)        = tanh(W3 act(W2 act(W1 [AvgL1Norm(W0 s), zs])))
    Q_i(s, a, zsa, zs) = V3 act(V2 act(V1 [AvgL1Norm(V0 [s, a]), zsa, zs]))

with AvgL1Norm(x) = x / max(mean_j |x_j|, 1e-8). The critics are an ensemble (weights with a leading member
dimension, as rl_cli/algorithms/networks.py's), each member initialised like independent ``nn.Linear``
layers. The output layers (zs, zsa, actions, Q-values) run in fp32 under bf16 autocast, as every network here does.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from rl_cli.algorithms.networks import EnsembleLinear, ensemble_linear, hidden_activation, in_fp32
from rl_cli.config.schema import Activation


def avg_l1_norm(x: Tensor, eps: float = 1e-8) -> Tensor:
    """x divided by the mean absolute value of its last dimension (at least eps): SALE's normalisation."""
    return x / x.abs().mean(dim=-1, keepdim=True).clamp(min=eps)


class Encoder(nn.Module):
    """SALE's state encoder s -> zs and state-action encoder (zs, a) -> zsa."""

    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden: int, activation: str | Activation):
        super().__init__()
        self.zs1, self.zs2, self.zs3 = nn.Linear(obs_dim, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, zs_dim)
        self.zsa1 = nn.Linear(zs_dim + act_dim, hidden)
        self.zsa2, self.zsa3 = nn.Linear(hidden, hidden), nn.Linear(hidden, zs_dim)
        self.act_fn = hidden_activation(activation)

    def zs(self, obs: Tensor) -> Tensor:
        x = self.act_fn(self.zs2(self.act_fn(self.zs1(obs))))
        return avg_l1_norm(in_fp32(self.zs3, x))

    def zsa(self, zs: Tensor, act: Tensor) -> Tensor:
        x = self.act_fn(self.zsa2(self.act_fn(self.zsa1(torch.cat([zs, act], dim=-1)))))
        return in_fp32(self.zsa3, x)


class SALEActor(nn.Module):
    """The deterministic policy pi(s, zs) in [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden: int, activation: str | Activation):
        super().__init__()
        self.l0, self.l1 = nn.Linear(obs_dim, hidden), nn.Linear(zs_dim + hidden, hidden)
        self.l2, self.l3 = nn.Linear(hidden, hidden), nn.Linear(hidden, act_dim)
        self.act_fn = hidden_activation(activation)

    def forward(self, obs: Tensor, zs: Tensor) -> Tensor:
        x = torch.cat([avg_l1_norm(self.l0(obs)), zs], dim=-1)
        return torch.tanh(in_fp32(self.l3, self.act_fn(self.l2(self.act_fn(self.l1(x))))))


class SALECritics(nn.Module):
    """n critics Q_i(s, a, zsa, zs) evaluated together: [n, B, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden: int, n_critics: int,
                 activation: str | Activation):
        super().__init__()
        self.n_critics = n_critics
        self.sa = EnsembleLinear(n_critics, obs_dim + act_dim, hidden)
        self.l1 = EnsembleLinear(n_critics, 2 * zs_dim + hidden, hidden)
        self.l2 = EnsembleLinear(n_critics, hidden, hidden)
        self.out = EnsembleLinear(n_critics, hidden, 1)
        self.act_fn = hidden_activation(activation)

    def forward(self, obs: Tensor, act: Tensor, zsa: Tensor, zs: Tensor, frozen: bool = False) -> Tensor:
        """Every Q_i; ``frozen``: the critics' parameters detached, so gradients reach the inputs only (the actor
        loss needs dQ/da and never the critics' own weight gradients)."""

        def layer(module: EnsembleLinear, x: Tensor) -> Tensor:
            if frozen:
                return ensemble_linear(module.bias.detach(), x, module.weight.detach())
            return module(x)

        n = self.n_critics
        x = avg_l1_norm(layer(self.sa, torch.cat([obs, act], dim=-1).expand(n, -1, -1)))
        x = torch.cat([x, torch.cat([zsa, zs], dim=-1).expand(n, -1, -1)], dim=-1)
        x = self.act_fn(layer(self.l2, self.act_fn(layer(self.l1, x))))
        return in_fp32(lambda hidden: layer(self.out, hidden), x)


class SALEPolicy(nn.Module):
    """pi(s, zs(s)) as one module: what rl-eval, rl-export and ``load_policy`` run (the encoder baked in)."""

    def __init__(self, encoder: Encoder, actor: SALEActor):
        super().__init__()
        self.encoder, self.actor = encoder, actor

    def forward(self, obs: Tensor) -> Tensor:
        return self.actor(obs, self.encoder.zs(obs))
