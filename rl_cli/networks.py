"""Actor and critic-ensemble networks.

The critics are one module whose weights carry a leading ensemble dimension, so all n critics run as batched matrix
products and train with one optimiser step. Each member is initialised exactly like an independent ``nn.Linear``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rl_cli.schema import Activation

# In place where autograd allows it: the activation's input (a fresh linear output) is not needed for backward.
ACTIVATIONS = {
    Activation.relu: torch.relu_,
    Activation.tanh: torch.tanh,
    Activation.elu: F.elu,
    Activation.gelu: F.gelu,
    Activation.silu: F.silu,
    Activation.leaky_relu: F.leaky_relu,
}


def _activation(name: str | Activation):
    return ACTIVATIONS[Activation(name)]


class Actor(nn.Module):
    """Deterministic policy obs -> hidden... -> act -> tanh, output in [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int],
                 activation: str | Activation = Activation.relu, layer_norm: bool = False):
        super().__init__()
        sizes = [obs_dim, *hidden_sizes]
        self.hidden = nn.ModuleList(nn.Linear(i, o) for i, o in itertools.pairwise(sizes))
        self.norms = nn.ModuleList(nn.LayerNorm(o) for o in sizes[1:]) if layer_norm else None
        self.out = nn.Linear(sizes[-1], act_dim)
        self.act_fn = _activation(activation)

    def forward(self, obs: Tensor) -> Tensor:
        x = obs
        for i, layer in enumerate(self.hidden):
            x = layer(x)
            if self.norms is not None:
                x = self.norms[i](x)
            x = self.act_fn(x)
        return torch.tanh(self.out(x))


class EnsembleLinear(nn.Module):
    """n independent linear layers applied to n input batches: x [n, B, in] -> [n, B, out]."""

    def __init__(self, n: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(n, 1, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Linear's default: kaiming_uniform(a=sqrt(5)) == U(-1/sqrt(in), 1/sqrt(in)) for weight and bias.
        bound = 1.0 / math.sqrt(self.weight.shape[1])
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm with a separate affine transform per ensemble member."""

    def __init__(self, n: int, features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n, 1, features))
        self.bias = nn.Parameter(torch.zeros(n, 1, features))

    def forward(self, x: Tensor) -> Tensor:
        return F.layer_norm(x, x.shape[-1:]) * self.weight + self.bias


class CriticEnsemble(nn.Module):
    """n critics Q_i([obs, act]) -> hidden... -> 1, evaluated together: returns [n, B, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int], n_critics: int = 2,
                 activation: str | Activation = Activation.relu, layer_norm: bool = False):
        super().__init__()
        self.n_critics = n_critics
        sizes = [obs_dim + act_dim, *hidden_sizes, 1]
        self.layers = nn.ModuleList(EnsembleLinear(n_critics, i, o) for i, o in itertools.pairwise(sizes))
        self.norms = (nn.ModuleList(EnsembleLayerNorm(n_critics, o) for o in hidden_sizes)
                      if layer_norm else None)
        self.act_fn = _activation(activation)

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        x = torch.cat([obs, act], dim=-1).expand(self.n_critics, -1, -1)
        for i, layer in enumerate(self.layers[:-1]):
            x = layer(x)
            if self.norms is not None:
                x = self.norms[i](x)
            x = self.act_fn(x)
        return self.layers[-1](x)

    def q1_frozen(self, obs: Tensor, act: Tensor) -> Tensor:
        """Q_1(obs, act) with the critic's parameters detached: gradients flow to the action only.

        The actor loss needs dQ_1/da but never the critics' own weight gradients, so skipping them saves work.
        """
        x = torch.cat([obs, act], dim=-1)
        for i, layer in enumerate(self.layers):
            x = torch.addmm(layer.bias[0].detach(), x, layer.weight[0].detach())
            if i == len(self.layers) - 1:
                break
            if self.norms is not None:
                norm = self.norms[i]
                x = F.layer_norm(x, x.shape[-1:]) * norm.weight[0].detach() + norm.bias[0].detach()
            x = self.act_fn(x)
        return x
