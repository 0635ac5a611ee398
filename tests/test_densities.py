"""The numpy log-densities used at collection agree with the torch formulas used in training."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution

from sb3_t4.densities import clipped_gaussian_log_prob, clipped_gaussian_log_prob_np, squashed_gaussian_log_prob_np


def test_squashed_gaussian_numpy_equals_sb3_distribution():
    rng = np.random.default_rng(0)
    n, d = 400, 3
    mean = rng.normal(0.0, 2.0, (n, d)).astype(np.float32)
    log_std = rng.uniform(-5.0, 2.0, (n, d)).astype(np.float32)
    actions = np.tanh(rng.normal(0.0, 3.0, (n, d))).astype(np.float32)
    actions[:20, 0] = 1.0  # saturated float32 actions: the inverse tanh clips them
    actions[20:40, 1] = -1.0
    dist = SquashedDiagGaussianDistribution(d).proba_distribution(th.as_tensor(mean), th.as_tensor(log_std))
    expected = dist.log_prob(th.as_tensor(actions)).numpy()
    got = squashed_gaussian_log_prob_np(actions, mean, log_std)
    assert got.shape == (n,)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=2e-3)  # float64 here, float32 in SB3
    assert np.all(np.isfinite(got))


@pytest.mark.parametrize("std", [0.05, 0.3, 1.7])
def test_clipped_gaussian_numpy_equals_torch_with_atoms_and_far_tails(std):
    rng = np.random.default_rng(1)
    n, d = 300, 2
    mean = rng.normal(0.0, 1.0, (n, d))
    mean[:10] = 3.0  # far beyond the bound: log P(N <= -1) deep in the tail (x < -30 for the small std)
    actions = np.clip(mean + rng.normal(0.0, std, (n, d)), -1.0, 1.0)
    actions[:10, 0] = -1.0
    actions[10:20, 1] = 1.0
    assert (np.abs(actions) == 1.0).any() and (np.abs(actions) < 1.0).any()
    expected = clipped_gaussian_log_prob(th.as_tensor(actions), th.as_tensor(mean), std).numpy()
    got = clipped_gaussian_log_prob_np(actions, mean, std)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9)


def test_clipped_gaussian_numpy_takes_per_dimension_std():
    actions = np.array([[0.2, 1.0], [-1.0, -0.5]])
    mean = np.array([[0.1, 0.9], [-0.8, 0.0]])
    std = np.array([[0.3, 0.2], [0.1, 0.5]])
    expected = clipped_gaussian_log_prob(th.as_tensor(actions), th.as_tensor(mean), th.as_tensor(std)).numpy()
    np.testing.assert_allclose(clipped_gaussian_log_prob_np(actions, mean, std), expected, rtol=1e-12)
