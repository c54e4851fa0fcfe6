"""Self-tests of the dense masked-autocovariance reference in ``gap_reference``."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov

from filterpy_noisecov import LinearModel, theoretical_autocovariance

from .gap_reference import (
    innovation_covariance,
    lag_counts,
    masked_autocovariance,
    masked_lag_design,
    masked_lag_products,
    masked_lag_sums,
    run_masked_filter,
    simulate_masked_innovations,
    unrolled_innovation_map,
)


def _scalar_problem():
    """1 state, 1 output, a suboptimal stable gain."""
    return LinearModel([[0.9]], [[1.0]]), np.array([[0.5]]), np.array([[1.0]]), np.array([[0.4]])


def _three_state_problem():
    """3 states, 2 outputs, 2 noise inputs, half the Kalman gain (suboptimal, stable)."""
    F = np.array([[0.9, 0.2, 0.0], [-0.1, 0.7, 0.3], [0.0, -0.2, 0.5]])
    H = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, -0.3]])
    G = np.array([[1.0, 0.0], [0.3, 1.0], [0.0, 0.5]])
    Q = np.array([[0.4, 0.1], [0.1, 0.3]])
    R = np.array([[0.5, 0.2], [0.2, 0.8]])
    P = solve_discrete_are(F.T, H.T, G @ Q @ G.T, R)
    L = 0.5 * P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    return LinearModel(F, H, G=G), Q, R, L


def _steady_error_covariance(model, Q, R, L):
    """Stationary Cov(eps) of the gap-free fixed-gain filter."""
    F, H, G = model.F, model.H, model.G
    Fbar = F @ (np.eye(model.n_states) - L @ H)
    assert np.max(np.abs(np.linalg.eigvals(Fbar))) < 1
    return solve_discrete_lyapunov(Fbar, G @ Q @ G.T + F @ L @ R @ L.T @ F.T)


def _time_varying_problem(N, rng):
    """3-state/2-output model with F_k, H_k, G_k and L_k all varying."""
    base, Q, R, L = _three_state_problem()
    k = np.arange(N)[:, None, None]
    F = base.F + 0.15 * np.sin(0.3 * k) * np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]])
    H = base.H + 0.4 * np.cos(0.2 * k) * np.array([[0, 1, 0], [0, 0, 1]])
    G = base.G * (1 + 0.3 * np.sin(0.5 * k))
    Lk = L * (1 + 0.5 * rng.random((N, 1, 1)))
    return LinearModel(F, H, G=G), Q, R, Lk


def _assert_mc_matches(e, mask, sums, n_lags, burn_in, n_se=4.0):
    """Mean of the realised masked lag products equals ``sums`` within ``n_se`` MC SEs."""
    prods = masked_lag_products(e, mask, n_lags, burn_in)
    mean = prods.mean(axis=0)
    se = prods.std(axis=0, ddof=1) / np.sqrt(len(prods))
    empty = lag_counts(mask, n_lags, burn_in) == 0
    assert np.all(mean[empty] == 0) and np.all(sums[empty] == 0)
    assert np.all(se[~empty] > 0)
    z = np.abs(mean - sums)[~empty] / se[~empty]
    assert z.max() < n_se, f"max |MC mean - reference| = {z.max():.2f} SE"


@pytest.mark.parametrize("problem", [_scalar_problem, _three_state_problem])
def test_gap_free_steady_state_matches_theory(problem):
    """No gaps, stationary start: C[j] is the closed-form population autocovariance."""
    model, Q, R, L = problem()
    P0 = _steady_error_covariance(model, Q, R, L)
    mask = np.ones((60, model.n_outputs), dtype=bool)
    n_lags = 6
    C = masked_autocovariance(
        model, Q, R, P0=P0, filter_gain=L, mask=mask, n_lags=n_lags, burn_in=3
    )
    want = theoretical_autocovariance(model, Q, R, filter_gain=L, n_lags=n_lags)
    np.testing.assert_allclose(C, want, rtol=1e-10, atol=0)
    # Stationary: every step has the same lag-j covariance, not just the average.
    cov = innovation_covariance(model, Q, R, P0=P0, filter_gain=L, mask=mask)
    for j in range(n_lags):
        for k in (0, 17, 60 - 1 - j):
            np.testing.assert_allclose(cov[k + j, :, k, :], want[j], rtol=1e-10, atol=1e-12)


def test_unrolled_map_reproduces_a_filter_run():
    """Pathwise: ``T (eps0, w, v)`` equals the innovations of the gapped filter, run directly."""
    rng = np.random.default_rng(1)
    N = 25
    model, _, _, L = _time_varying_problem(N, rng)
    n, g, p = model.n_states, model.n_noise, model.n_outputs
    mask = rng.random((N, p)) > 0.3
    mask[[4, 5, 11]] = False  # fully missing steps, two of them in a row
    eps0, w, v = rng.standard_normal(n), rng.standard_normal((N, g)), rng.standard_normal((N, p))
    x, z = np.empty((N, n)), np.empty((N, p))
    x[0] = eps0  # xhat[0] = 0
    for k in range(N):
        F, H, G, _, _ = model.at(k)
        z[k] = H @ x[k] + v[k]
        if k + 1 < N:
            x[k + 1] = F @ x[k] + G @ w[k]
    e = run_masked_filter(model, z, filter_gain=L, mask=mask)
    T0, Tw, Tv = unrolled_innovation_map(model, L, mask)
    assert T0.shape == (N * p, n) and Tw.shape == (N * p, N * g) and Tv.shape == (N * p, N * p)
    np.testing.assert_allclose(T0 @ eps0 + Tw @ w.ravel() + Tv @ v.ravel(), e.ravel(), atol=1e-12)
    assert np.all(Tw[:, -g:] == 0)  # w[N-1] only reaches x[N]
    # A masked measurement changes its own innovation only; an observed one is fed back.
    Tv_steps = Tv.reshape(N, p, N, p)
    for k, a in zip(*np.nonzero(~mask), strict=True):
        assert np.all(Tv_steps[k + 1 :, :, k, a] == 0)
    k, a = np.argwhere(mask)[0]
    assert np.any(Tv_steps[k + 1 :, :, k, a] != 0)


def test_counts():
    rng = np.random.default_rng(2)
    mask = rng.random((30, 3)) > 0.4
    counts = lag_counts(mask, 8, burn_in=4)
    m = mask.astype(int)
    for j in range(8):
        assert np.array_equal(counts[j], m[4 + j :].T @ m[4 : 30 - j])
    full = lag_counts(np.ones((10, 2), dtype=bool), 12, burn_in=3)
    assert np.array_equal(full[:, 0, 0], np.maximum(10 - 3 - np.arange(12), 0))
    model, Q, R, L = _scalar_problem()
    C = masked_autocovariance(
        model, Q, R, P0=[[1.0]], filter_gain=L, mask=np.ones((10, 1)), n_lags=12, burn_in=3
    )
    assert np.all(np.isfinite(C[:7])) and np.all(np.isnan(C[7:]))


@pytest.mark.parametrize("normalise", [False, True])
def test_design_is_linear_in_theta_and_p0(normalise):
    rng = np.random.default_rng(3)
    N, n_lags, burn_in = 30, 5, 2
    model, _, _, L = _time_varying_problem(N, rng)
    g, p = model.n_noise, model.n_outputs
    mask = rng.random((N, p)) > 0.25
    mask[7] = False

    def sym(k, d):
        A = rng.standard_normal((k, d, d))
        return A + A.transpose(0, 2, 1)

    Q_basis, R_basis = sym(3, g), sym(2, p)
    theta = rng.standard_normal(5)
    Q = np.tensordot(theta[:3], Q_basis, 1)
    R = np.tensordot(theta[3:], R_basis, 1)
    A = rng.standard_normal((3, 3))
    P0 = A @ A.T
    kw = {"filter_gain": L, "mask": mask, "n_lags": n_lags, "burn_in": burn_in}
    design, p0_part = masked_lag_design(model, Q_basis, R_basis, P0=P0, normalise=normalise, **kw)
    assert design.shape == (n_lags * p * p, 5) and p0_part.shape == (n_lags * p * p,)
    reference = masked_autocovariance if normalise else lambda *a, **k: masked_lag_sums(*a, **k)[0]
    direct = reference(model, Q, R, P0=P0, **kw)
    np.testing.assert_allclose(design @ theta + p0_part, direct.ravel(), rtol=1e-12, atol=1e-12)
    # Each column alone, and the P0 part alone.
    zQ, zR, zP = np.zeros((g, g)), np.zeros((p, p)), np.zeros((3, 3))
    np.testing.assert_allclose(design[:, 4], reference(model, zQ, R_basis[1], P0=zP, **kw).ravel())
    np.testing.assert_allclose(design[:, 0], reference(model, Q_basis[0], zR, P0=zP, **kw).ravel())
    np.testing.assert_allclose(p0_part, reference(model, zQ, zR, P0=P0, **kw).ravel())
    empty = np.empty((0, g, g))
    design_R, _ = masked_lag_design(model, empty, R_basis, P0=P0, **kw)
    assert design_R.shape == (n_lags * p * p, 2)


def _random_step_gaps(N, p, rng):
    mask = np.ones((N, p), dtype=bool)
    mask[rng.random(N) < 0.2] = False
    return mask


def _every_third(N, p, rng):
    mask = np.ones((N, p), dtype=bool)
    mask[np.arange(N) % 3 != 0, 1] = False
    return mask


@pytest.mark.parametrize("gaps", [_random_step_gaps, _every_third])
def test_monte_carlo_gapped(gaps):
    rng = np.random.default_rng(4)
    N, n_lags, burn_in = 40, 5, 2
    model, Q, R, L = _three_state_problem()
    mask = gaps(N, model.n_outputs, rng)
    assert (~mask).any()
    P0 = 2.0 * _steady_error_covariance(model, Q, R, L)  # not stationary even without gaps
    kw = {"P0": P0, "filter_gain": L, "mask": mask}
    sums, _ = masked_lag_sums(model, Q, R, n_lags=n_lags, burn_in=burn_in, **kw)
    e = simulate_masked_innovations(model, Q, R, n_runs=4000, rng=5, **kw)
    _assert_mc_matches(e, mask, sums, n_lags, burn_in)


def test_monte_carlo_time_varying():
    rng = np.random.default_rng(6)
    N, n_lags, burn_in = 40, 5, 1
    model, Q, R, L = _time_varying_problem(N, rng)
    mask = rng.random((N, model.n_outputs)) > 0.15
    kw = {"P0": np.diag([1.0, 0.5, 2.0]), "filter_gain": L, "mask": mask}
    sums, _ = masked_lag_sums(model, Q, R, n_lags=n_lags, burn_in=burn_in, **kw)
    e = simulate_masked_innovations(model, Q, R, n_runs=4000, rng=7, **kw)
    _assert_mc_matches(e, mask, sums, n_lags, burn_in)


def test_monte_carlo_unstable_fully_missing_steps():
    """Unstable F, open-loop steps: finite, correct, and the error grows across the gap."""
    F = np.array([[1.25, 0.3], [0.0, 0.8]])
    H = np.array([[1.0, 0.0]])
    model, Q, R, L = LinearModel(F, H), 0.3 * np.eye(2), np.array([[0.5]]), np.array([[0.7], [0.1]])
    assert np.max(np.abs(np.linalg.eigvals(F @ (np.eye(2) - L @ H)))) < 1
    N, n_lags = 14, 4
    mask = np.ones((N, 1), dtype=bool)
    mask[[5, 9, 10, 11]] = False
    kw = {"P0": np.eye(2), "filter_gain": L, "mask": mask}
    sums, counts = masked_lag_sums(model, Q, R, n_lags=n_lags, **kw)
    assert np.all(np.isfinite(sums))
    C = masked_autocovariance(model, Q, R, n_lags=n_lags, **kw)
    assert np.all(np.isfinite(C)) and np.all(counts > 0)
    var = np.einsum("kaka->ka", innovation_covariance(model, Q, R, **kw))[:, 0]
    # A step missing at k first shows at k + 1; then the error grows open-loop.
    assert var[12] > var[11] > var[10] > var[9] and var[6] > var[5]
    e = simulate_masked_innovations(model, Q, R, n_runs=4000, rng=8, **kw)
    _assert_mc_matches(e, mask, sums, n_lags, 0)


def test_bad_arguments():
    model, _, _, L = _scalar_problem()
    with pytest.raises(ValueError, match="mask entries"):
        lag_counts(np.full((5, 1), 2), 2)
    with pytest.raises(ValueError, match="filter_gain has shape"):
        unrolled_innovation_map(model, np.ones((3, 1, 1)), np.ones((5, 1)))
    tv = LinearModel(np.full((4, 1, 1), 0.9), [[1.0]])
    with pytest.raises(ValueError, match="has 4 steps"):
        unrolled_innovation_map(tv, L, np.ones((5, 1)))
