"""Running mean/variance observation normaliser (Chan et al.'s parallel update), saved in checkpoints.

The replay buffer keeps raw observations; the agent normalises with the current statistics when it acts and
learns. Statistics change only through ``update`` (called by the training loop), so evaluation uses them frozen.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class ObsNormalizer(nn.Module):
    def __init__(self, obs_dim: int, enabled: bool = False, clip: float = 10.0, eps: float = 1e-8):
        super().__init__()
        self.enabled, self.clip, self.eps = enabled, clip, eps
        self.register_buffer("mean", torch.zeros(obs_dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(obs_dim, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, obs: Tensor) -> None:
        """Fold a batch of raw observations [B, obs_dim] into the running statistics."""
        if not self.enabled:
            return
        x = obs.to(self.mean.device, torch.float64).reshape(-1, self.mean.shape[0])
        n = x.shape[0]
        batch_mean, batch_var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta.pow(2) * self.count * n / total
        self.mean.add_(delta * n / total)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def forward(self, obs: Tensor) -> Tensor:
        if not self.enabled:
            return obs
        std = torch.sqrt(self.var + self.eps)
        return ((obs - self.mean) / std).clamp(-self.clip, self.clip).to(obs.dtype)
