"""Maximum likelihood: the exact likelihood, its score, the optimiser and its reports."""

import warnings

import numpy as np
import pytest

from filterpy_noisecov import (
    DataError,
    LinearModel,
    MLEEstimate,
    ModelError,
    NoiseStructure,
    estimate,
    likelihood_ratio_test,
    log_likelihood,
    simulate,
)
from filterpy_noisecov._likelihood import (
    NoiseDerivatives,
    known_start,
    likelihood_pass,
    stationary_start,
)
from filterpy_noisecov.estimators.mle import _log_parametrisation
from filterpy_noisecov.examples import seed_example

from .helpers import readonly_copy

TRACKER = LinearModel(
    0.98 * np.array([[1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1], [0, 0, 0, 1]], dtype=float),
    [[1.0, 0, 0, 0], [0, 0, 1.0, 0]],
    G=[[0.5, 0], [1, 0], [0, 0.5], [0, 1]],
)


def _dense_loglik(model, Q, R, z, x0, P0):
    """Reference: the Gaussian log-density of the whole log from its dense covariance
    (observed entries only), built from the state covariances and transition powers."""
    N, p = z.shape
    n = model.n_states
    F, H, G = model.F, model.H, model.G
    P = [P0]
    for _ in range(N - 1):
        P.append(F @ P[-1] @ F.T + G @ Q @ G.T)
    mean = [H @ np.linalg.matrix_power(F, k) @ x0 for k in range(N)]
    cov = np.zeros((N * p, N * p))
    for k in range(N):
        for j in range(k + 1):
            block = H @ np.linalg.matrix_power(F, k - j) @ P[j] @ H.T
            if j == k:
                block = block + R
            cov[k * p : (k + 1) * p, j * p : (j + 1) * p] = block
            cov[j * p : (j + 1) * p, k * p : (k + 1) * p] = block.T
    del n
    flat = z.reshape(-1)
    seen = ~np.isnan(flat)
    d = flat[seen] - np.concatenate(mean)[seen]
    C = cov[np.ix_(seen, seen)]
    sign, logdet = np.linalg.slogdet(C)
    assert sign > 0
    return -0.5 * (logdet + d @ np.linalg.solve(C, d) + seen.sum() * np.log(2 * np.pi))


def _noise(model, Q, R, structure=None):
    """Q, R and their log-coordinate Jacobians, as the estimator passes them."""
    from filterpy_noisecov._model import resolve_noise_structure

    resolved = resolve_noise_structure(structure, model.n_noise, model.n_outputs)
    pq, pr = _log_parametrisation(resolved.Q, "Q"), _log_parametrisation(resolved.R, "R")
    Q, R = np.atleast_2d(np.asarray(Q, float)), np.atleast_2d(np.asarray(R, float))
    theta = np.concatenate([pq.initial(Q), pr.initial(R)])
    return pq, pr, theta


def _pass(model, theta, pq, pr, z, x0, P0=None, tolerance=1e-12, u=None):
    kq = pq.n_parameters
    Q, dQ = pq.evaluate(theta[None, :kq])
    R, dR = pr.evaluate(theta[None, kq:])
    k, g, p = theta.size, model.n_noise, model.n_outputs
    dQf = np.concatenate([dQ, np.zeros((1, k - kq, g, g))], axis=1)
    dRf = np.concatenate([np.zeros((1, kq, p, p)), dR], axis=1)
    noise = NoiseDerivatives(Q, R, dQf, dRf)
    x = np.asarray(x0, float)[None]
    start = stationary_start(model, x, noise) if P0 is None else known_start(x, P0, 1, k)
    u = np.zeros((1, z.shape[0], model.n_inputs)) if u is None else u[None]
    return likelihood_pass(model, z[None], u, start, noise, tolerance=tolerance)


CASES = {
    "scalar": (LinearModel([[0.9]], [[1.0]]), 0.5, 1.0, None),
    "tracker, diagonal Q, full R": (
        TRACKER,
        np.diag([0.3, 0.2]),
        np.array([[1.0, 0.3], [0.3, 0.5]]),
        NoiseStructure(Q="diagonal"),
    ),
    "two states, full Q": (
        LinearModel([[0.8, 0.2], [-0.1, 0.7]], [[1.0, 0.0]]),
        np.array([[0.4, 0.1], [0.1, 0.3]]),
        0.8,
        None,
    ),
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("start", ["stationary", "known"])
def test_likelihood_equals_the_dense_gaussian_density_with_missing_entries(case, start):
    model, Q, R, structure = CASES[case]
    z = simulate(model, Q, R, 40, rng=3)
    z[5] = np.nan  # a missing sample
    z[11, 0] = np.nan  # a missing entry (or a missing sample when p = 1)
    x0 = np.full(model.n_states, 0.3)
    P0 = np.eye(model.n_states) * 2.0 if start == "known" else None
    pq, pr, theta = _noise(model, Q, R, structure)
    out = _pass(model, theta, pq, pr, z, x0, P0)
    if P0 is None:
        from scipy.linalg import solve_discrete_lyapunov

        P0 = solve_discrete_lyapunov(model.F, model.G @ np.atleast_2d(Q) @ model.G.T)
    expected = _dense_loglik(model, np.atleast_2d(Q), np.atleast_2d(R), z, x0, P0)
    assert out.log_likelihood[0] == pytest.approx(expected, rel=1e-11)
    assert out.n_observed[0] == np.count_nonzero(~np.isnan(z))


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("start", ["stationary", "known"])
def test_score_equals_central_differences(case, start):
    model, Q, R, structure = CASES[case]
    z = simulate(model, Q, R, 3000, rng=4)
    z[100:103] = np.nan  # a gap early on; the constant gain takes over after it
    x0 = np.zeros(model.n_states)
    P0 = np.eye(model.n_states) if start == "known" else None
    pq, pr, theta = _noise(model, Q, R, structure)
    theta = theta + 0.1  # away from the optimum, where the score is not ~0
    out = _pass(model, theta, pq, pr, z, x0, P0)
    assert out.steady_from < z.shape[0]  # the fast path was taken
    h = 1e-6
    numeric = np.empty(theta.size)
    for j in range(theta.size):
        up, down = theta.copy(), theta.copy()
        up[j] += h
        down[j] -= h
        numeric[j] = (
            _pass(model, up, pq, pr, z, x0, P0).log_likelihood[0]
            - _pass(model, down, pq, pr, z, x0, P0).log_likelihood[0]
        ) / (2 * h)
    np.testing.assert_allclose(out.score[0], numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())


@pytest.mark.parametrize("case", list(CASES))
def test_constant_gain_pass_equals_the_full_recursion(case):
    """The long-log route (filter + FFT) and the step-by-step one give the same numbers."""
    model, Q, R, structure = CASES[case]
    z = simulate(model, Q, R, 5000, rng=5)
    pq, pr, theta = _noise(model, Q, R, structure)
    fast = _pass(model, theta, pq, pr, z, np.zeros(model.n_states))
    slow = _pass(model, theta, pq, pr, z, np.zeros(model.n_states), tolerance=0.0)
    assert fast.steady_from < 200 and slow.steady_from == z.shape[0]
    assert fast.log_likelihood[0] == pytest.approx(slow.log_likelihood[0], rel=1e-10)
    np.testing.assert_allclose(fast.score[0], slow.score[0], rtol=1e-7, atol=1e-7)


def test_inputs_enter_the_likelihood():
    model = LinearModel(
        [[0.9, 0.1], [0.0, 0.8]], [[1.0, 0.0], [0.0, 1.0]], B=[[1.0], [0.5]], D=[[0.2], [0.0]]
    )
    u = np.random.default_rng(1).standard_normal((3000, 1))
    z = simulate(model, np.eye(2) * 0.3, np.eye(2) * 0.5, 3000, inputs=u, rng=6)
    pq, pr, theta = _noise(model, np.eye(2) * 0.3, np.eye(2) * 0.5)
    fast = _pass(model, theta, pq, pr, z, np.zeros(2), u=u)
    slow = _pass(model, theta, pq, pr, z, np.zeros(2), tolerance=0.0, u=u)
    assert fast.log_likelihood[0] == pytest.approx(slow.log_likelihood[0], rel=1e-10)
    np.testing.assert_allclose(fast.score[0], slow.score[0], rtol=1e-7, atol=1e-7)
    blind = log_likelihood(model, np.eye(2) * 0.3, np.eye(2) * 0.5, z, inputs=np.zeros_like(u))
    assert log_likelihood(model, np.eye(2) * 0.3, np.eye(2) * 0.5, z, inputs=u) > blind + 100


def test_seed_batch_is_unbiased_with_honest_standard_errors():
    """400 seed runs: means within 4 standard errors of the truth, and the reported standard
    errors within 25 % of the Monte Carlo spread."""
    ex = seed_example()
    z = simulate(ex.model, ex.Q, ex.R, 401, x0=ex.x0, P0=ex.P0, n_runs=400, rng=11)
    est = estimate(ex.model, z, method="mle", x0=ex.x0, P0=ex.P0)
    assert isinstance(est, MLEEstimate) and est.Q.shape == (400, 1, 1)
    assert np.all(est.converged)
    spread = est.entries.std(axis=0, ddof=1)
    truth = np.array([0.5, 1.0])
    assert np.all(np.abs(est.entries.mean(axis=0) - truth) < 4 * spread / np.sqrt(400))
    reported = np.sqrt(np.mean(est.standard_errors**2, axis=0))
    # the spread of a standard deviation from 400 runs is ~3.5 %: 25 % is far outside it
    assert np.all(np.abs(reported / spread - 1) < 0.25)


def test_batched_runs_equal_single_runs():
    ex = seed_example()
    z = simulate(ex.model, ex.Q, ex.R, 401, x0=ex.x0, P0=ex.P0, n_runs=6, rng=12)
    batch = estimate(ex.model, z, method="mle", x0=ex.x0, P0=ex.P0)
    for r in (0, 5):
        one = estimate(ex.model, z[r], method="mle", x0=ex.x0, P0=ex.P0)
        np.testing.assert_allclose(one.entries, batch.entries[r], rtol=1e-6)
        assert one.log_likelihood == pytest.approx(batch.log_likelihood[r], rel=1e-12)


def test_maximum_is_a_maximum_and_the_score_vanishes_there():
    model, Q, R, structure = CASES["tracker, diagonal Q, full R"]
    z = simulate(model, Q, R, 2000, rng=7)
    est = estimate(model, z, method="mle", structure=structure)
    assert est.converged
    base = est.log_likelihood
    for j in range(len(est.entries)):
        for sign in (-1, 1):
            moved = est.entries.copy()
            moved[j] += sign * 0.05 * est.standard_errors[j]
            Qm, Rm = est.structure.split(moved)
            assert log_likelihood(model, Qm, Rm, z) < base
    lower, upper = est.confidence_intervals(0.95)
    assert np.all(lower < est.entries) and np.all(est.entries < upper)


def test_a_zero_variance_is_reached_exactly_and_reported():
    """Series without measurement noise: R's maximum lies at zero in about half the logs
    (a variance on the boundary: its estimator is a 50:50 mixture of zero and a half-normal),
    exactly zero there, with a one-sided interval; the other half is within noise of zero."""
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 0.0, 2000, n_runs=200, rng=8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate(model, z, method="mle")
    zero = est.at_zero[:, 1]
    assert not est.at_zero[:, 0].any() and np.all(est.converged)
    assert 0.3 < zero.mean() < 0.7  # binomial(200, 1/2): 5.7 standard deviations either side
    assert np.all(est.R[zero, 0, 0] == 0.0) and np.all(est.on_boundary == zero)
    assert np.all(est.R[~zero, 0, 0] < 4 * est.standard_errors[~zero, 1])
    assert any("one-sided" in note for note in est.notes)
    lower, upper = est.confidence_intervals(0.95)
    assert np.all(lower[zero, 1] == 0.0) and np.all(upper[zero, 1] > 0.0)
    # Q is not tested for bias: with R on the boundary its estimator is not normal (the
    # runs whose unconstrained R would be negative move Q with it)
    assert np.all(np.abs(est.Q[:, 0, 0] - 0.5) < 5 * est.standard_errors[:, 0])


def test_likelihood_ratio_test_of_nested_structures():
    model = LinearModel([[0.8, 0.1], [0.0, 0.6]], np.eye(2))
    Q_full = np.array([[0.5, 0.3], [0.3, 0.4]])
    z = simulate(model, Q_full, np.eye(2), 4000, rng=9)
    diagonal = estimate(model, z, method="mle", structure=NoiseStructure(Q="diagonal"))
    full = estimate(model, z, method="mle")
    test = likelihood_ratio_test(diagonal, full)
    assert test.df == 1 and test.p_value < 1e-6  # the truth has a correlated Q
    assert full.aic < diagonal.aic
    with pytest.raises(ModelError, match="swap the arguments"):
        likelihood_ratio_test(full, diagonal)


def test_time_varying_model_with_constant_matrices_equals_the_time_invariant_one():
    model = LinearModel([[0.9]], [[1.0]])
    N = 300
    tv = LinearModel(np.full((N, 1, 1), 0.9), np.ones((N, 1, 1)))
    z = simulate(model, 0.5, 1.0, N, rng=10)
    a = estimate(model, z, method="mle", P0=1.0, Q0=1.0, R0=1.0)
    b = estimate(tv, z, method="mle", P0=1.0, Q0=1.0, R0=1.0)
    np.testing.assert_allclose(a.entries, b.entries, rtol=1e-6)


def test_missing_data_accepted_in_every_form_and_changes_nothing_when_absent():
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 1000, rng=13)
    gappy = z.copy()
    gappy[200:260] = np.nan
    a = estimate(model, gappy, method="mle", Q0=1.0, R0=1.0)
    masked = np.ma.masked_invalid(gappy)
    b = estimate(model, masked, method="mle", Q0=1.0, R0=1.0)
    listed = [None if np.isnan(v) else float(v) for v in gappy[:, 0]]
    c = estimate(model, listed, method="mle", Q0=1.0, R0=1.0)
    np.testing.assert_allclose(b.entries, a.entries, rtol=1e-12)
    np.testing.assert_allclose(c.entries, a.entries, rtol=1e-12)
    assert a.n_observed == 940
    with pytest.raises(ModelError, match=r"Q0=\.\.\., R0="):
        estimate(model, gappy, method="mle")


def test_inputs_are_not_mutated_also_on_failure():
    model = LinearModel([[0.9]], [[1.0]])
    z = readonly_copy(simulate(model, 0.5, 1.0, 500, rng=14))
    x0 = readonly_copy([0.0])
    estimate(model, z, method="mle", x0=x0)
    with pytest.raises(ModelError):
        estimate(model, z, method="mle", x0=x0, initialization="bogus")


def test_clear_errors():
    unstable = LinearModel([[1.0]], [[1.0]])
    z = np.cumsum(np.random.default_rng(0).standard_normal(200))
    with pytest.raises(ModelError, match="P0="):
        estimate(unstable, z, method="mle", Q0=1.0, R0=1.0)
    stable = LinearModel([[0.5]], [[1.0]])
    with pytest.raises(ModelError, match="drop one of them"):
        estimate(stable, z, method="mle", P0=1.0, initialization="stationary")
    with pytest.raises(ModelError, match="needs P0"):
        estimate(stable, z, method="mle", initialization="known", Q0=1.0, R0=1.0)
    with pytest.raises(ModelError, match="both Q0 and R0"):
        estimate(stable, z, method="mle", Q0=1.0)
    with pytest.raises(DataError, match="all missing"):
        estimate(stable, np.full(50, np.nan), method="mle", Q0=1.0, R0=1.0)
    with pytest.raises(DataError, match="infinite"):
        estimate(stable, np.r_[z[:10], np.inf], method="mle", Q0=1.0, R0=1.0)
