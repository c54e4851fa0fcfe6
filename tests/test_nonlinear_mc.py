"""Monte Carlo of nonlinear tuning: a pendulum UKF and a range-bearing EKF, each started
with Q and R 10x off, estimated on 24 seeded logs side by side (vectorised passes).

Tolerances from theory: with ``r`` runs the mean of an unbiased estimate lies within
``3 se / sqrt(r)`` of the truth; the sample standard deviation of ``r`` normal draws is
within ``1 +- 3 / sqrt(2 (r - 1))`` of the true one, so that bounds the ratio of the
spread to the mean reported standard error; a single run's Wald ``|z|`` exceeds 3 with
probability 0.27 % for a normal estimate, more for a variance's skewed one at this length
(so: at least 90 % of them below 3, none above 4.5). The tuned filters' state RMSE on
fresh logs is compared with the filter that knows the true Q and R (the optimum, flat to
second order around it).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from filterpy_noisecov import estimate_nonlinear
from filterpy_noisecov._nonlinear_pass import ObservedSteps
from filterpy_noisecov.adapters._nonlinear import read_nonlinear_filter
from filterpy_noisecov.examples import radar_hx, radar_jacobian

from .nonlinear_systems import Pendulum, Radar

RUNS = 24
N_STEPS = 1000


def _check_estimates(est: Any, truth: np.ndarray) -> None:
    entries = np.asarray(est.entries)
    se = np.asarray(est.standard_errors)
    assert entries.shape == (RUNS, truth.size) and np.all(np.isfinite(se))
    assert np.all(est.converged)
    mean_se = se.mean(axis=0)
    bias = entries.mean(axis=0) - truth
    assert np.all(np.abs(bias) < 3.0 * mean_se / np.sqrt(RUNS)), (bias, mean_se)
    ratio = entries.std(axis=0, ddof=1) / mean_se
    band = 3.0 / np.sqrt(2.0 * (RUNS - 1))
    assert np.all(np.abs(ratio - 1.0) < band), ratio
    z = np.abs(entries - truth) / se
    assert np.mean(z < 3.0) >= 0.9 and z.max() < 4.5, z.max(axis=0)


def _state_rmse(
    kf: Any,
    fns: dict[str, Any],
    z: np.ndarray,
    states: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    burn: int = 50,
) -> np.ndarray:
    """RMSE of each state component of the filters ``(Q[i], R[i])`` on the logs ``z``
    ``(L, N, p)`` against the true states (after a burn-in), ``(m, n)``."""
    nl = read_nonlinear_filter(kf, vectorized=True, **{"HJacobian": None, "Hx": None, **fns})
    m, L = Q.shape[0], z.shape[0]
    x0 = np.asarray(kf.x, dtype=float).reshape(-1)
    squares = []
    for log in range(L):
        out = nl.run(
            np.repeat(z[log][None], m, 0),
            ObservedSteps.of(z[log]),
            np.repeat(x0[None], m, 0),
            np.repeat(kf.P[None], m, 0),
            Q,
            R,
        )
        squares.append(((out.states[:, burn:] - states[log, burn:][None]) ** 2).mean(axis=1))
    return np.sqrt(np.mean(squares, axis=0))


def _check_rmse(
    kf: Any, fns: dict[str, Any], system: Any, est: Any, rng: np.random.Generator, q_of: Any
) -> None:
    z, states = system.simulate(3, 1500, rng)
    Q = np.stack([q_of(e) for e in np.asarray(est.entries)] + [system.Q, kf.Q])
    R = np.concatenate([np.asarray(est.R), system.R[None], kf.R[None]])
    rmse = _state_rmse(kf, fns, z, states, Q, R)
    tuned, best, guess = rmse[:RUNS], rmse[RUNS], rmse[RUNS + 1]
    assert np.all(tuned <= 1.05 * best), (tuned / best).max(axis=0)
    assert np.any(guess > 1.05 * best)  # the 10x-off filter was measurably worse


def test_pendulum_ukf_monte_carlo() -> None:
    system = Pendulum()
    rng = np.random.default_rng(2024)
    z, _ = system.simulate(RUNS, N_STEPS, rng)
    ukf = system.filter()  # Q 10x too large, R 10x too small
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # short-log notes of single runs are not the point
        est = estimate_nonlinear(ukf, z, q_structure="scale", vectorized=True, start="filter")
    truth = np.array([0.1, system.r])  # Q = 0.1 kf.Q, R
    _check_estimates(est, truth)
    _check_rmse(ukf, {}, system, est, rng, lambda e: e[0] * ukf.Q)


def test_radar_ekf_monte_carlo() -> None:
    system = Radar()
    rng = np.random.default_rng(2025)
    z, _ = system.simulate(RUNS, N_STEPS, rng)
    ekf = system.filter()  # Q 10x too small, R 10x too large
    fns = {"HJacobian": radar_jacobian, "Hx": radar_hx}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate_nonlinear(
            ekf,
            z,
            q_structure="scale",
            r_structure="diagonal",
            vectorized=True,
            start="filter",
            **fns,
        )
    truth = np.array([10.0, system.r_range, system.r_bearing])  # Q = 10 kf.Q
    _check_estimates(est, truth)
    _check_rmse(ekf, fns, system, est, rng, lambda e: e[0] * ekf.Q)
