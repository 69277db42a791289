"""Flat parameter storage and Adam over it: one tensor per network instead of one per layer.

A network's parameters become views into one contiguous tensor and their gradients views into another, so zeroing
the gradients, the Adam step, gradient-norm clipping and the soft target update are each one kernel over all of a
network's parameters. Adam, weight decay and lerp are elementwise and the gradient norm is the norm of all
gradients together, so the results are exactly those of the per-parameter versions.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn


def flatten_parameters(module: nn.Module) -> Tensor:
    """Move the module's parameters into one flat tensor and return it; each parameter becomes a view into it.

    The returned tensor's ``.grad`` is a flat zero tensor and each parameter's ``.grad`` a view into it; backward
    accumulates into those views, so zero them (never set them to None) before each backward. Call this after the
    module has moved to its device: moving it again would copy the parameters out of the flat tensor.
    """
    params = list(module.parameters())
    first = params[0]
    flat = torch.empty(sum(p.numel() for p in params), dtype=first.dtype, device=first.device)
    grad = torch.zeros_like(flat)
    offset = 0
    for param in params:
        n = param.numel()
        flat[offset:offset + n].copy_(param.detach().reshape(-1))
        param.data = flat[offset:offset + n].view_as(param)
        param.grad = grad[offset:offset + n].view_as(param)
        offset += n
    flat.grad = grad
    return flat


@torch.no_grad()
def soft_update(target: Tensor, online: Tensor, tau: float) -> None:
    """theta' <- tau * theta + (1 - tau) * theta', on two flat parameter tensors."""
    target.lerp_(online, tau)


# gradient-norm rows: each is summed whole by one thread; their sums are few enough to add up serially
NORM_ROW = 1024


@torch.no_grad()
def grad_norm(grad: Tensor) -> Tensor:
    """The 2-norm of a flat gradient, with the same bits at any thread count.

    torch's norm of one long tensor splits it between the threads and adds their partial sums, so the result
    depends on the thread count. Here whole rows of NORM_ROW elements are summed (torch gives each output of a
    row-wise reduction to one thread) and the row sums, fewer than torch's parallel grain, are added serially.
    """
    whole = grad.numel() - grad.numel() % NORM_ROW
    squares = grad[:whole].view(-1, NORM_ROW).square().sum(dim=1)
    return torch.cat([squares, grad[whole:].square().sum().reshape(1)]).sum().sqrt()


@torch.no_grad()
def clip_grad_norm(grad: Tensor, max_norm: float) -> Tensor:
    """Scale ``grad`` in place so its norm is at most ``max_norm`` (torch.nn.utils.clip_grad_norm_'s rule)."""
    norm = grad_norm(grad)
    grad.mul_((max_norm / (norm + 1e-6)).clamp(max=1.0))
    return norm


# torch.optim.Adam's defaults, and the flags its state dict carries with fused=True
BETAS = (0.9, 0.999)
EPS = 1e-8
TORCH_GROUP_FLAGS = {"amsgrad": False, "maximize": False, "foreach": None, "capturable": False,
                     "differentiable": False, "fused": True, "decoupled_weight_decay": False}


class FlatAdam:
    """Adam (torch's fused CPU/GPU kernel) over a module's flattened parameters, with optional gradient clipping.

    It calls the kernel that ``torch.optim.Adam(fused=True)`` calls, with the same arguments, so the numbers are
    torch's to the bit (tests/test_optim.py checks it), and keeps torch's state-dict format, so checkpoints load
    either way. It does not go through ``torch.optim.Optimizer``: that class's first use imports torch._dynamo
    (and sympy), about two seconds of every rl-train, rl-eval and sweep job's start-up for an optimiser over one
    tensor.
    """

    def __init__(self, module: nn.Module, lr: float, weight_decay: float = 0.0,
                 grad_clip_norm: float | None = None):
        self.params = flatten_parameters(module)
        self.grad_clip_norm = grad_clip_norm
        self.hyper: dict[str, Any] = {"lr": float(lr), "betas": BETAS, "eps": EPS,
                                      "weight_decay": float(weight_decay)}
        self.state: dict[str, Tensor] = {}  # step, exp_avg, exp_avg_sq: made at the first step, as torch does

    def step(self, loss: Tensor) -> None:
        """Zero the gradients, backpropagate ``loss``, clip the gradient norm if set, apply Adam."""
        grad = self.params.grad
        grad.zero_()
        loss.backward()
        if self.grad_clip_norm is not None:
            clip_grad_norm(grad, self.grad_clip_norm)
        if not self.state:
            self.state = {"step": torch.zeros((), dtype=torch.float32, device=self.params.device),
                          "exp_avg": torch.zeros_like(self.params), "exp_avg_sq": torch.zeros_like(self.params)}
        state, hyper = self.state, self.hyper
        state["step"].add_(1)
        torch._fused_adam_([self.params], [grad], [state["exp_avg"]], [state["exp_avg_sq"]], [], [state["step"]],
                           amsgrad=False, lr=hyper["lr"], beta1=hyper["betas"][0], beta2=hyper["betas"][1],
                           weight_decay=hyper["weight_decay"], eps=hyper["eps"], maximize=False,
                           grad_scale=None, found_inf=None)

    def state_dict(self) -> dict[str, Any]:
        """torch.optim.Adam(fused=True)'s state dict for one parameter."""
        group = {**self.hyper, **TORCH_GROUP_FLAGS, "params": [0]}
        return {"state": {0: dict(self.state)} if self.state else {}, "param_groups": [group]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load this class's state, or a per-parameter torch.optim.Adam state (older checkpoints), flattened.

        As torch.optim does, the saved hyperparameters replace the constructor's and the moments take the
        parameters' dtype and device (the step count stays fp32).
        """
        if len(state["param_groups"][0]["params"]) > 1:
            state = _flatten_adam_state(state)
        group = state["param_groups"][0]
        self.hyper = {"lr": group["lr"], "betas": tuple(group["betas"]), "eps": group["eps"],
                      "weight_decay": group["weight_decay"]}
        saved = state["state"].get(0, {})
        device, dtype = self.params.device, self.params.dtype
        self.state = {key: value.to(device=device, dtype=torch.float32 if key == "step" else dtype).clone()
                      for key, value in saved.items()}
        if self.state and self.state["exp_avg"].shape != self.params.shape:
            raise ValueError(f"optimizer state for {self.state['exp_avg'].numel()} parameters, the network has "
                             f"{self.params.numel()}")


def _flatten_adam_state(state: dict[str, Any]) -> dict[str, Any]:
    """A per-parameter Adam state dict as the state of one flat parameter (same order as module.parameters())."""
    group = state["param_groups"][0]
    flat_group = [{**group, "params": [0]}]
    if not state["state"]:  # never stepped
        return {"state": {}, "param_groups": flat_group}
    per_param = [state["state"][i] for i in group["params"]]
    flat = {"step": per_param[0]["step"]}
    for key in ("exp_avg", "exp_avg_sq"):
        flat[key] = torch.cat([s[key].reshape(-1) for s in per_param])
    return {"state": {0: flat}, "param_groups": flat_group}
