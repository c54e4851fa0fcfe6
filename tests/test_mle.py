"""Maximum likelihood: the exact likelihood, its score, the optimiser and its reports."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings

from filterpy_noisecov import (
    CovarianceError,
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
from filterpy_noisecov.examples import nile, seed_example
from filterpy_noisecov.testing import strategies as nst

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
    with pytest.raises(ModelError, match="initialization='diffuse'"):
        estimate(unstable, z, method="mle", initialization="stationary")
    hidden = LinearModel([[1.0, 0.0], [0.0, 0.5]], [[0.0, 1.0]])
    with pytest.raises(ModelError, match="every unstable mode of F to show"):
        log_likelihood(hidden, np.eye(2), 1.0, z)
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


#: Durbin & Koopman's local-level MLE on it (exact diffuse start): sigma2_eps = 15099,
#: sigma2_eta = 1469.1.
NILE = nile()
LOCAL_LEVEL = LinearModel([[1.0]], [[1.0]])
LOCAL_TREND = LinearModel([[1.0, 1.0], [0.0, 1.0]], [[1.0, 0.0]])


@pytest.mark.parametrize("model", [LOCAL_LEVEL, LOCAL_TREND], ids=["level", "trend"])
def test_diffuse_start_is_the_limit_of_a_wide_prior(model):
    """log L_diffuse = lim (log L(P0 = kappa I) + d/2 log kappa): the error falls like 1/kappa."""
    Q = np.diag([1469.1, 20.0][: model.n_noise])
    d = model.n_states
    exact = log_likelihood(model, Q, 15099.0, NILE)
    errors = [
        log_likelihood(model, Q, 15099.0, NILE, P0=kappa * np.eye(d))
        + 0.5 * d * np.log(kappa)
        - exact
        for kappa in (1e8, 1e10)
    ]
    assert abs(errors[1]) < 1e-3 and abs(errors[0] / errors[1] - 100) < 5


def test_diffuse_score_equals_central_differences():
    pq, pr, theta = _noise(
        LOCAL_TREND, np.diag([1469.1, 20.0]), 15099.0, NoiseStructure(Q="diagonal")
    )
    from filterpy_noisecov._likelihood import diffuse_start

    def run(th):
        kq = pq.n_parameters
        Q, dQ = pq.evaluate(th[None, :kq])
        R, dR = pr.evaluate(th[None, kq:])
        dQf = np.concatenate([dQ, np.zeros((1, 1, 2, 2))], axis=1)
        dRf = np.concatenate([np.zeros((1, 2, 1, 1)), dR], axis=1)
        noise = NoiseDerivatives(Q, R, dQf, dRf)
        start = diffuse_start(LOCAL_TREND, np.zeros((1, 2)), noise)
        return likelihood_pass(
            LOCAL_TREND, NILE[None, :, None], np.zeros((1, 100, 0)), start, noise
        )

    out = run(theta)
    h = 1e-6
    numeric = [
        (run(theta + h * e).log_likelihood[0] - run(theta - h * e).log_likelihood[0]) / (2 * h)
        for e in np.eye(3)
    ]
    np.testing.assert_allclose(out.score[0], numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())


def test_nile_local_level_reproduces_the_published_maximum():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Q's standard error is 87 % of it: a ShortLogWarning
        est = estimate(LOCAL_LEVEL, NILE, method="mle")
    assert est.options["initialization"] == "diffuse" and est.converged
    assert est.R[0, 0] == pytest.approx(15099.0, rel=2e-4)
    assert est.Q[0, 0] == pytest.approx(1469.1, rel=2e-4)


def test_tune_a_filterpy_filter_by_maximum_likelihood_without_touching_it():
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter

    from filterpy_noisecov import tune

    F = 0.99 * np.array([[1.0, 1.0], [0.0, 1.0]])
    true_Q = Q_discrete_white_noise(2, 1.0, 0.5)
    z = simulate(LinearModel(F, [[1.0, 0.0]]), true_Q, 1.0, 3000, rng=15)
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F, kf.H = F.copy(), np.array([[1.0, 0.0]])
    kf.Q, kf.R, kf.P = true_Q / 10, np.array([[10.0]]), np.eye(2) * 10
    before = {name: np.array(getattr(kf, name)) for name in ("F", "H", "Q", "R", "P", "x")}
    tuned, report = tune(kf, z, method="mle", q_structure="scale")
    for name, value in before.items():
        np.testing.assert_array_equal(getattr(kf, name), value)
    est = report.estimate
    assert isinstance(est, MLEEstimate) and est.options["initialization"] == "known"
    scale, r = est.entries  # Q = scale * kf.Q, and the truth is 10 * kf.Q
    assert abs(scale - 10) < 4 * est.standard_errors[0] and abs(r - 1) < 4 * est.standard_errors[1]
    np.testing.assert_allclose(tuned.Q, scale * kf.Q, rtol=1e-12)


def test_estimate_statespace_and_the_command_line_take_mle(tmp_path, capsys):
    import json

    import control

    from filterpy_noisecov import estimate_statespace
    from filterpy_noisecov.cli import main

    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 3000, rng=16)
    system = control.ss([[0.9]], [[1.0]], [[1.0]], [[0.0]], dt=1)
    result = estimate_statespace(system, z, method="mle")
    direct = estimate(model, z, method="mle")
    np.testing.assert_allclose(result.estimate.entries, direct.entries, rtol=1e-7)
    (tmp_path / "m.json").write_text(json.dumps({"F": [[0.9]], "H": [[1.0]]}))
    np.save(tmp_path / "z.npy", z)
    out = tmp_path / "est.json"
    argv = ["estimate", "--method", "mle", str(tmp_path / "m.json"), str(tmp_path / "z.npy")]
    assert main([*argv, "--json", str(out)]) == 0
    saved = json.loads(out.read_text())
    assert saved["method"] == "mle" and "log_likelihood" in saved
    np.testing.assert_allclose(saved["entries"], direct.entries, rtol=1e-3)
    assert "log-likelihood" in capsys.readouterr().out


@settings(max_examples=15, deadline=None)
@given(nst.problems(max_states=3, max_outputs=2, gains=("zero",)))
def test_property_fast_pass_and_score_on_random_stable_systems(problem):
    """On random stable systems: the constant-gain route equals the step-by-step recursion,
    and the score equals central differences of the log-likelihood."""
    model, structure = problem.model, problem.structure
    z = simulate(model, problem.Q, problem.R, 1500, rng=0)
    pq, pr, theta = _noise(model, problem.Q, problem.R, structure)
    x0 = np.zeros(model.n_states)
    fast = _pass(model, theta, pq, pr, z, x0)
    slow = _pass(model, theta, pq, pr, z, x0, tolerance=0.0)
    assert fast.log_likelihood[0] == pytest.approx(slow.log_likelihood[0], rel=1e-9)
    np.testing.assert_allclose(
        fast.score[0], slow.score[0], rtol=1e-6, atol=1e-6 * np.abs(slow.score).max()
    )
    h = 1e-5
    numeric = [
        (
            _pass(model, theta + h * e, pq, pr, z, x0).log_likelihood[0]
            - _pass(model, theta - h * e, pq, pr, z, x0).log_likelihood[0]
        )
        / (2 * h)
        for e in np.eye(theta.size)
    ]
    np.testing.assert_allclose(fast.score[0], numeric, rtol=1e-5, atol=1e-5 * np.abs(numeric).max())


def test_a_start_far_from_the_first_measurement_warns():
    """An offset the model cannot produce (a mean it has not got, or x0 far from the data):
    the likelihood absorbs the jump into Q, so the estimate must say so."""
    from filterpy_noisecov import StartWarning

    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 2000, rng=1)
    with pytest.warns(StartWarning, match="standard deviations from the start"):
        estimate(model, z + 1e4, method="mle")
    with pytest.warns(StartWarning):
        estimate(model, z + 1e3, method="mle", P0=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # near the start: nothing to say
        estimate(model, z + 1e3, method="mle", x0=[1e3], P0=1.0)
        estimate(LinearModel([[1.0]], [[1.0]]), np.cumsum(z) + 1e6, method="mle")  # diffuse


def test_standard_errors_count_only_the_measured_samples():
    """Half a long log missing: the same estimate and standard errors as the observed half
    alone (the expected information, which counts every sample, is not used then)."""
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 24000, rng=3)
    half = estimate(model, z[12000:], method="mle")
    gappy = z.copy()
    gappy[:12000] = np.nan
    est = estimate(model, gappy, method="mle", Q0=0.5, R0=1.0)
    assert est.options["information"] == "observed"
    # the same maximum, to the search's tolerance (a gain below 1e-12 per value: ~1e-6)
    np.testing.assert_allclose(est.entries, half.entries, rtol=1e-5)
    np.testing.assert_allclose(est.standard_errors, half.standard_errors, rtol=0.02)


@pytest.mark.parametrize("unit", [2.0**-200, 2.0**200])
def test_data_far_from_unity_give_the_same_answer_in_their_units(unit):
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 3000, rng=17)
    plain = estimate(model, z, method="mle")
    scaled = estimate(model, z * unit, method="mle")
    np.testing.assert_allclose(scaled.entries, plain.entries * unit**2, rtol=1e-9)
    np.testing.assert_allclose(scaled.standard_errors, plain.standard_errors * unit**2, rtol=1e-6)
    n = 3000
    assert scaled.log_likelihood == pytest.approx(
        plain.log_likelihood - n * np.log(unit), rel=1e-12
    )
    direct = log_likelihood(model, plain.Q * unit**2, plain.R * unit**2, z * unit)
    assert direct == pytest.approx(scaled.log_likelihood, rel=1e-9)


def test_a_diffuse_level_does_not_lose_digits_at_a_large_offset():
    walk = LinearModel([[1.0]], [[1.0]])
    z = simulate(walk, 0.1, 1.0, 300, rng=2)
    base = log_likelihood(walk, 0.1, 1.0, z)
    for offset in (1e5, 1e7):
        assert log_likelihood(walk, 0.1, 1.0, z + offset) == pytest.approx(base, abs=1e-6)
    np.testing.assert_allclose(
        estimate(walk, z + 1e7, method="mle").entries,
        estimate(walk, z, method="mle").entries,
        rtol=1e-5,
    )


def test_a_fully_known_Q_starts_from_cm_and_estimates_R():
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 3000, rng=1)
    est = estimate(model, z, method="mle", structure=NoiseStructure(Q=[[0.5]]))
    assert est.entry_names == ("R[0,0]",)
    assert abs(est.entries[0] - 1.0) < 4 * est.standard_errors[0]


def test_intervals_of_a_variance_never_reach_below_zero_nor_explode():
    model = LinearModel([[0.9, 0.0], [0.0, 0.8]], np.eye(2))
    z = simulate(model, np.diag([0.5, 0.4]), np.diag([1.0, 1e-6]), 2000, rng=8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate(model, z, method="mle", structure=NoiseStructure(Q="diagonal"))
    lower, upper = est.confidence_intervals(0.95)
    assert np.all(lower[est.variances] >= 0.0)
    finite = np.isfinite(est.standard_errors)
    assert np.all(upper[finite] <= est.entries[finite] + 10 * est.standard_errors[finite])


def test_numeric_options_are_checked():
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 500, rng=1)
    estimate(model, z, method="mle", max_iterations=np.int64(5))
    for bad in (
        dict(max_iterations=True),
        dict(max_iterations=2.5),
        dict(tolerance=0.0),
        dict(riccati_tolerance=-1.0),
        dict(riccati_tolerance="a"),
    ):
        with pytest.raises(ModelError, match=next(iter(bad))):
            estimate(model, z, method="mle", **bad)
    with pytest.raises(CovarianceError, match="undefined"):
        log_likelihood(model, 0.0, 0.0, z)


def test_an_output_never_observed_twice_in_a_row_raises_no_numpy_warning():
    import warnings

    model = LinearModel([[0.9]], [[1.0], [1.0]])
    z = simulate(model, [[0.5]], np.eye(2), 400, rng=0)
    z[1::2, 1] = np.nan
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        estimate(model, z, method="mle", Q0=[[1.0]], R0=np.eye(2))
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)]
