"""Maximum likelihood on logs with missing samples: seeded Monte Carlo, tolerances from
the standard errors (the issue's patterns: 10 % and 30 % missing at random, bursts of 50
missing steps, a slow second sensor)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from filterpy_noisecov import LinearModel, estimate, simulate

SCALAR = LinearModel([[0.9]], [[1.0]])
TWO = LinearModel([[0.8, 0.2], [-0.1, 0.7]], [[1.0, 0.0], [0.3, 1.0]], G=[[1.0], [0.5]])


def _mask(name: str, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    if name == "missing 10 %":
        return rng.random(shape) > 0.1
    if name == "missing 30 %":
        return rng.random(shape) > 0.3
    if name == "bursts of 50":
        mask = np.ones(shape, bool)
        for r, s in enumerate(rng.integers(50, shape[1] - 100, size=shape[0])):
            mask[r, s : s + 50] = False
        return mask
    mask = np.ones(shape, bool)  # the second sensor every 5th step
    mask[..., 1] = np.arange(shape[1]) % 5 == 0
    return mask


@pytest.mark.parametrize("name", ["missing 10 %", "missing 30 %", "bursts of 50", "slow sensor"])
def test_mle_with_missing_samples_is_unbiased_with_honest_errors(name):
    if name == "slow sensor":
        model, Q, R = TWO, 0.4, np.array([[0.5, 0.1], [0.1, 0.8]])
        truth = np.array([0.4, 0.5, 0.1, 0.8])
    else:
        model, Q, R = SCALAR, 0.5, 1.0
        truth = np.array([0.5, 1.0])
    n_runs, n_samples = 200, 400
    z = simulate(model, Q, R, n_samples, n_runs=n_runs, rng=51)
    z = np.where(_mask(name, z.shape, np.random.default_rng(52)), z, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # short logs warn; the statistics are the test
        est = estimate(model, z, method="mle", Q0=Q, R0=R)
    theta, se = np.asarray(est.entries), np.asarray(est.standard_errors)
    ok = np.asarray(est.converged) & np.all(np.isfinite(se), axis=1)
    assert ok.mean() > 0.95
    theta, se = theta[ok], se[ok]
    spread = theta.std(axis=0, ddof=1)
    z_scores = (theta.mean(axis=0) - truth) / (spread / np.sqrt(theta.shape[0]))
    assert np.all(np.abs(z_scores) < 4), z_scores
    ratio = np.median(se, axis=0) / spread
    assert np.all(np.abs(ratio - 1) < 0.25), ratio
