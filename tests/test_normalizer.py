"""Observation normaliser statistics against numpy, frozen use, and the disabled identity."""

from __future__ import annotations

import numpy as np
import torch

from rl_cli.algorithms.normalizer import ObsNormalizer


def test_running_statistics_match_numpy_over_chunks():
    rng = np.random.default_rng(0)
    data = rng.normal(loc=[1.0, -3.0, 10.0], scale=[0.5, 2.0, 7.0], size=(1000, 3))
    norm = ObsNormalizer(3, enabled=True)
    for chunk in np.array_split(data, [1, 8, 300, 301, 999]):
        norm.update(torch.as_tensor(chunk))
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), rtol=1e-10)
    np.testing.assert_allclose(norm.var.numpy(), data.var(0), rtol=1e-10)
    assert norm.count.item() == 1000
    out = norm(torch.as_tensor(data, dtype=torch.float32))
    np.testing.assert_allclose(out.mean(0).numpy(), 0.0, atol=1e-5)
    np.testing.assert_allclose(out.std(0, unbiased=False).numpy(), 1.0, atol=1e-4)


def test_normalising_does_not_change_statistics_and_clips():
    norm = ObsNormalizer(2, enabled=True, clip=3.0)
    norm.update(torch.tensor([[0.0, 0.0], [2.0, 2.0]]))
    mean = norm.mean.clone()
    out = norm(torch.tensor([[100.0, -100.0]]))
    assert torch.equal(norm.mean, mean)
    assert out.tolist() == [[3.0, -3.0]]


def test_disabled_normaliser_is_identity_and_keeps_no_statistics():
    norm = ObsNormalizer(2, enabled=False)
    x = torch.tensor([[5.0, -7.0]])
    norm.update(x)
    assert norm.count.item() == 0
    assert torch.equal(norm(x), x)
