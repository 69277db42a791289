"""Exploration noise: Gaussian scale, OU mean reversion and per-env reset, sigma schedule."""

from __future__ import annotations

import numpy as np
import pytest

from rl_cli.algorithms.noise import GaussianNoise, LinearSchedule, NoNoise, OrnsteinUhlenbeckNoise


def test_gaussian_noise_has_sigma_std_and_zero_mean():
    noise = GaussianNoise(num_envs=4, act_dim=3, seed=0, sigma=0.3)
    samples = np.stack([noise.sample(0) for _ in range(5000)])
    assert samples.shape == (5000, 4, 3) and samples.dtype == np.float32
    assert abs(samples.mean()) < 0.01
    assert samples.std() == pytest.approx(0.3, rel=0.02)


def test_ou_reverts_to_zero_without_noise():
    noise = OrnsteinUhlenbeckNoise(num_envs=2, act_dim=1, seed=0, sigma=0.0, theta=0.15, dt=1.0)
    noise.state[:] = 1.0
    values = [noise.sample(0)[0, 0] for _ in range(10)]
    np.testing.assert_allclose(values, 0.85 ** np.arange(1, 11), rtol=1e-6)


def test_ou_stationary_variance_and_autocorrelation():
    theta, sigma, dt = 0.15, 0.2, 1.0
    noise = OrnsteinUhlenbeckNoise(num_envs=64, act_dim=1, seed=1, sigma=sigma, theta=theta, dt=dt)
    for _ in range(200):  # burn in
        noise.sample(0)
    xs = np.stack([noise.sample(0)[:, 0] for _ in range(2000)])
    a = 1 - theta * dt
    assert xs.var() == pytest.approx(sigma**2 * dt / (1 - a**2), rel=0.05)
    lag1 = np.mean(xs[1:] * xs[:-1]) / xs.var()
    assert lag1 == pytest.approx(a, abs=0.02)


def test_ou_reset_clears_only_masked_envs():
    noise = OrnsteinUhlenbeckNoise(num_envs=3, act_dim=2, seed=2)
    for _ in range(5):
        noise.sample(0)
    before = noise.state.copy()
    noise.reset(np.array([False, True, False]))
    assert np.all(noise.state[1] == 0.0)
    np.testing.assert_array_equal(noise.state[[0, 2]], before[[0, 2]])
    noise.reset()
    assert np.all(noise.state == 0.0)


def test_linear_sigma_decay():
    schedule = LinearSchedule(0.5, 0.1, 100)
    assert schedule(0) == 0.5
    assert schedule(50) == pytest.approx(0.3)
    assert schedule(100) == pytest.approx(0.1)
    assert schedule(10_000) == pytest.approx(0.1)
    assert LinearSchedule(0.2)(10_000) == 0.2
    noise = GaussianNoise(1, 1, seed=0, sigma=0.5, sigma_final=0.0, decay_steps=10)
    assert np.all(noise.sample(10) == 0.0)


def test_noise_state_round_trip_continues_the_sequence():
    a = OrnsteinUhlenbeckNoise(num_envs=2, act_dim=2, seed=3)
    for _ in range(7):
        a.sample(0)
    b = OrnsteinUhlenbeckNoise(num_envs=2, act_dim=2, seed=99)
    b.load_state_dict(a.state_dict())
    np.testing.assert_array_equal(a.sample(0), b.sample(0))


def test_no_noise_is_zero():
    assert np.all(NoNoise(2, 3, seed=0).sample(0) == 0.0)
