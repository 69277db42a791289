"""Actor and critic-ensemble networks.

Under bf16 autocast (precision.py) the hidden layers' matrix products run in bf16 and the output layers in fp32,
so every network returns float32 actions and Q-values computed from fp32 weights: what follows them (tanh,
log-probabilities, targets, losses) is fp32 too. In fp32 none of this changes an operation.

The critics are one module whose weights carry a leading ensemble dimension, so all n critics run as batched matrix
products and train with one optimiser step. Each member is initialised exactly like an independent ``nn.Linear``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rl_cli.config.schema import Activation

# In place where autograd allows it: the activation's input (a fresh linear output) is not needed for backward.
ACTIVATIONS = {
    Activation.relu: torch.relu_,
    Activation.tanh: torch.tanh,
    Activation.elu: F.elu,
    Activation.gelu: F.gelu,
    Activation.silu: F.silu,
    Activation.leaky_relu: F.leaky_relu,
}


def in_fp32(layer, *inputs: Tensor) -> Tensor:
    """``layer(*inputs)`` in fp32 even under bf16 autocast: the output layers, whose results are the actions and
    Q-values. They are tiny, and in bf16 a Q of ~350 has a step of 2 (8 significant bits): noise in every target."""
    device = inputs[0].device.type
    if not torch.is_autocast_enabled(device):
        return layer(*inputs)
    with torch.autocast(device, enabled=False):
        return layer(*(x.float() for x in inputs))


# torch splits an elementwise op over more elements than its grain (32768) between threads, and a chunk's unaligned
# tail takes the scalar path of exp, whose last bits differ from the vectorised one's: ELU over a [2, 256, 256] critic
# batch gave other gradients at 3 threads than at 1. Applied in pieces below the grain, each runs whole on one thread
# (pieces start at multiples of the vector width), so the bits are threads=1's at any count.
PIECE = 16384


def in_pieces(fn: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    """An elementwise function applied to a large tensor piece by piece, with the same bits at any thread count."""

    def apply(x: Tensor) -> Tensor:
        if x.numel() <= PIECE:
            return fn(x)
        return torch.cat([fn(piece) for piece in x.reshape(-1).split(PIECE)]).view_as(x)

    return apply


def hidden_activation(name: str | Activation) -> Callable[[Tensor], Tensor]:
    """The hidden layers' activation; ReLU is exact on either path and stays in place."""
    fn = ACTIVATIONS[Activation(name)]
    return fn if Activation(name) == Activation.relu else in_pieces(fn)


class LayerNorm(nn.Module):
    """nn.LayerNorm (same parameters and state dict) whose gradients have the same bits at any thread count.

    torch's fused CPU kernel sums the weight and bias gradients over the batch in one partial sum per thread;
    normalising without the affine part and then scaling and shifting leaves those sums to autograd's ordinary
    reductions, which give each output element to one thread.
    """

    def __init__(self, features: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(features))
        self.bias = nn.Parameter(torch.zeros(features))

    def forward(self, x: Tensor) -> Tensor:
        return F.layer_norm(x, x.shape[-1:], eps=self.eps) * self.weight + self.bias


def hidden_features(x: Tensor, hidden: nn.ModuleList, norms: nn.ModuleList | None, act_fn) -> Tensor:
    """The hidden layers of a policy network: linear, optional LayerNorm, activation, layer after layer."""
    for i, layer in enumerate(hidden):
        x = layer(x)
        if norms is not None:
            x = norms[i](x)
        x = act_fn(x)
    return x


class Actor(nn.Module):
    """Deterministic policy obs -> hidden... -> act -> tanh, output in [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int],
                 activation: str | Activation = Activation.relu, layer_norm: bool = False):
        super().__init__()
        sizes = [obs_dim, *hidden_sizes]
        self.hidden = nn.ModuleList(nn.Linear(i, o) for i, o in itertools.pairwise(sizes))
        self.norms = nn.ModuleList(LayerNorm(o) for o in sizes[1:]) if layer_norm else None
        self.out = nn.Linear(sizes[-1], act_dim)
        self.act_fn = hidden_activation(activation)

    def forward(self, obs: Tensor) -> Tensor:
        return torch.tanh(in_fp32(self.out, hidden_features(obs, self.hidden, self.norms, self.act_fn)))


class GaussianActor(nn.Module):
    """Stochastic policy: obs -> hidden... -> (mean, log_std) of a Gaussian over pre-squash actions u.

    The log-std is bounded smoothly: log_std = min + (max - min) * (tanh(x) + 1) / 2, so the std can neither
    collapse nor explode. Actions are a = tanh(u); ``sample`` returns a and log pi(a|s) with the tanh correction.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int],
                 activation: str | Activation = Activation.relu, layer_norm: bool = False,
                 log_std_min: float = -5.0, log_std_max: float = 2.0):
        super().__init__()
        sizes = [obs_dim, *hidden_sizes]
        self.hidden = nn.ModuleList(nn.Linear(i, o) for i, o in itertools.pairwise(sizes))
        self.norms = nn.ModuleList(LayerNorm(o) for o in sizes[1:]) if layer_norm else None
        self.out = nn.Linear(sizes[-1], 2 * act_dim)
        self.act_fn = hidden_activation(activation)
        self.act_dim = act_dim
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """(mean, log_std) of u, each [B, act_dim]."""
        x = hidden_features(obs, self.hidden, self.norms, self.act_fn)
        mean, raw = in_fp32(self.out, x).split(self.act_dim, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(raw) + 1.0)
        return mean, log_std

    def sample(self, obs: Tensor, generator: torch.Generator | None = None,
               with_log_prob: bool = True) -> tuple[Tensor, Tensor | None]:
        """a ~ pi(.|s) by reparameterisation (a = tanh(mean + std * eps)) and log pi(a|s), shape [B, 1].

        ``with_log_prob=False`` (collecting, once per env step) skips the log-probability: the same draw, less work.
        """
        mean, log_std = self(obs)
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        u = mean + log_std.exp() * eps
        return torch.tanh(u), squashed_gaussian_log_prob(u, eps, log_std) if with_log_prob else None

    def deterministic(self, obs: Tensor) -> Tensor:
        """tanh(mean): the policy's mode, for evaluation."""
        return torch.tanh(self(obs)[0])


LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def squashed_gaussian_log_prob(u: Tensor, eps: Tensor, log_std: Tensor) -> Tensor:
    """log pi(tanh(u)) for u = mean + exp(log_std) * eps, summed over action dimensions, shape [B, 1].

    Gaussian part: -eps^2 / 2 - log_std - log(sqrt(2 pi)). Change of variables a = tanh(u) subtracts
    log(1 - tanh(u)^2) = 2 * (log 2 - u - softplus(-2u)), a form that stays finite where tanh(u) rounds to +-1.
    """
    gaussian = -0.5 * eps.pow(2) - log_std - LOG_SQRT_2PI
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return (gaussian - log_det).sum(dim=-1, keepdim=True)


class _OutputLayer(torch.autograd.Function):
    """bias + x @ weight for an ensemble's output layer (weight [n, in, 1]): the forward is the same ``baddbmm``, the
    backward avoids batched products. MKL's batched products with one output column (or a contraction of one) took
    5-10x longer than the same products as n plain ones (benchmarks/JOURNAL.md, "The critics' output layer"), which
    give the same bits (tests/test_agent_math.py compares the gradients with autograd's for baddbmm). The forward
    stays batched: no faster form gave the same bits."""

    @staticmethod
    def forward(ctx, bias: Tensor, x: Tensor, weight: Tensor) -> Tensor:
        ctx.save_for_backward(x, weight)
        return torch.baddbmm(bias, x, weight)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        x, weight = ctx.saved_tensors
        need_bias, need_x, need_weight = ctx.needs_input_grad
        # what autograd gives baddbmm: the bias gradient summed over the batch, dx = g W^T, dW = x^T g; with one
        # output column dx is an outer product (one rounding per element, as in the batched product)
        grad_bias = grad.sum(dim=1, keepdim=True) if need_bias else None
        grad_x = grad * weight.transpose(1, 2) if need_x else None
        grad_weight = None
        if need_weight:
            grad_weight = weight.new_empty(weight.shape)
            for member, (xi, g) in enumerate(zip(x, grad, strict=True)):
                torch.mm(xi.t(), g, out=grad_weight[member])
        return grad_bias, grad_x, grad_weight


def ensemble_linear(bias: Tensor, x: Tensor, weight: Tensor) -> Tensor:
    """bias + x @ weight per member, [n, B, out]: by ``_OutputLayer`` when there is one output column."""
    if weight.shape[-1] == 1:
        return _OutputLayer.apply(bias, x, weight)
    return torch.baddbmm(bias, x, weight)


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
        return ensemble_linear(self.bias, x, self.weight)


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
        self.act_fn = hidden_activation(activation)

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        x = torch.cat([obs, act], dim=-1).expand(self.n_critics, -1, -1)
        *hidden, out = self.layers  # unpacked: slicing a ModuleList builds a new one on every call
        for i, layer in enumerate(hidden):
            x = layer(x)
            if self.norms is not None:
                x = self.norms[i](x)
            x = self.act_fn(x)
        return in_fp32(out, x)

    def forward_frozen(self, obs: Tensor, act: Tensor) -> Tensor:
        """All critics Q_i(obs, act), [n, B, 1], with their parameters detached: gradients reach the action only."""
        x = torch.cat([obs, act], dim=-1).expand(self.n_critics, -1, -1)
        *hidden, out = self.layers
        for i, layer in enumerate(hidden):
            x = torch.baddbmm(layer.bias.detach(), x, layer.weight.detach())
            if self.norms is not None:
                norm = self.norms[i]
                x = F.layer_norm(x, x.shape[-1:]) * norm.weight.detach() + norm.bias.detach()
            x = self.act_fn(x)
        return in_fp32(ensemble_linear, out.bias.detach(), x, out.weight.detach())

    def q1_frozen(self, obs: Tensor, act: Tensor) -> Tensor:
        """Q_1(obs, act) with the critic's parameters detached: gradients flow to the action only.

        The actor loss needs dQ_1/da but never the critics' own weight gradients, so skipping them saves work.
        """
        x = torch.cat([obs, act], dim=-1)
        *hidden, out = self.layers
        for i, layer in enumerate(hidden):
            x = torch.addmm(layer.bias[0].detach(), x, layer.weight[0].detach())
            if self.norms is not None:
                norm = self.norms[i]
                x = F.layer_norm(x, x.shape[-1:]) * norm.weight[0].detach() + norm.bias[0].detach()
            x = self.act_fn(x)
        return in_fp32(torch.addmm, out.bias[0].detach(), x, out.weight[0].detach())


class GaussianMode(nn.Module):
    """A Gaussian policy's deterministic action tanh(mean) as a module of its own: what SAC evaluates and exports."""

    def __init__(self, actor: GaussianActor):
        super().__init__()
        self.actor = actor

    def forward(self, obs: Tensor) -> Tensor:
        return self.actor.deterministic(obs)
