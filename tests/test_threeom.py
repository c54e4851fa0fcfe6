import warnings

import numpy as np
import pytest

from filterpy_noisecov import (
    CovarianceError,
    DivergenceError,
    DivergenceWarning,
    LinearModel,
    ModelError,
    NoiseStructure,
    ShortLogWarning,
    estimate,
    estimate_threeom,
    simulate,
)
from filterpy_noisecov.estimators.threeom import frozen_score

from .helpers import readonly_copy


def _time_varying_model(n_samples=60):
    F = np.stack([[[0.9, 0.1 * np.sin(0.2 * k)], [0.0, 0.7]] for k in range(n_samples)])
    H = np.stack([[[1.0, 0.2 * k / n_samples], [0.3, 1.0]] for k in range(n_samples)])
    G = np.stack([[[1.0, 0.0], [0.1 * np.cos(0.1 * k), 1.0]] for k in range(n_samples)])
    return LinearModel(F, H, G=G)


def _kalman_loglik(model, z, Q, R, x0, P0):
    """Exact Gaussian log-likelihood of a time-varying Kalman filter (reference)."""
    x, P, ll = x0.copy(), P0.copy(), 0.0
    for k in range(z.shape[0]):
        F, H, G, _, _ = model.at(k)
        S = H @ P @ H.T + R
        e = z[k] - H @ x
        ll -= 0.5 * (
            np.linalg.slogdet(S)[1] + e @ np.linalg.solve(S, e) + len(e) * np.log(2 * np.pi)
        )
        K = P @ H.T @ np.linalg.inv(S)
        x, P = x + K @ e, (np.eye(len(x)) - K @ H) @ P
        x, P = F @ x, F @ P @ F.T + G @ Q @ G.T
    return ll


@pytest.mark.parametrize("parametrisation", ["log", "linear"])
def test_frozen_recursion_equals_loglikelihood_sensitivities(parametrisation):
    """theta and P_theta = I frozen: the summed increments are the score, which must
    match central finite differences of the exact Kalman log-likelihood."""
    model = _time_varying_model()
    Q, R = np.diag([0.3, 0.2]), np.array([[0.5, 0.2], [0.2, 0.7]])  # off-diagonal R
    z = simulate(model, Q, R, 60, rng=1)
    structure = NoiseStructure(Q="diagonal", R="full")
    x0, P0 = np.array([0.5, -0.5]), np.eye(2)
    loglik, score = frozen_score(
        model, z, Q, R, x0=x0, P0=P0, structure=structure, parametrisation=parametrisation
    )
    assert np.isclose(loglik, _kalman_loglik(model, z, Q, R, x0, P0), rtol=1e-12)

    # coordinates: log-variances (diagonal Q), log-Cholesky of R; or the entries themselves
    def matrices(th):
        if parametrisation == "linear":
            return np.diag(th[:2]), np.array([[th[2], th[3]], [th[3], th[4]]])
        L = np.array([[np.exp(th[2] / 2), 0.0], [th[3], np.exp(th[4] / 2)]])
        return np.diag(np.exp(th[:2])), L @ L.T

    if parametrisation == "linear":
        theta = np.array([0.3, 0.2, 0.5, 0.2, 0.7])
    else:
        L = np.linalg.cholesky(R)
        theta = np.array(
            [np.log(0.3), np.log(0.2), 2 * np.log(L[0, 0]), L[1, 0], 2 * np.log(L[1, 1])]
        )
    assert np.allclose(matrices(theta)[1], R) and np.allclose(matrices(theta)[0], Q)

    def ll(th):
        Qm, Rm = matrices(th)
        return _kalman_loglik(model, z, Qm, Rm, x0, P0)

    h = 1e-5
    fd = np.array([(ll(theta + h * e) - ll(theta - h * e)) / (2 * h) for e in np.eye(5)])
    assert np.allclose(score, fd, rtol=1e-8, atol=1e-8 * np.abs(fd).max())


def test_plain_ekf_cannot_move_theta(seed_model):
    """The EKF learns nothing, and says so: its posterior variance stays at the prior."""
    z = simulate(seed_model, 0.5, 1.0, 401, x0=[20.0], P0=[[0.1]], n_runs=50, rng=2)
    with pytest.warns(ShortLogWarning, match=r"taught nothing about Q\[0,0\], R\[0,0\]"):
        est = estimate(seed_model, z, method="ekf", Q0=1.0, R0=0.5, x0=[20.0], P0=1.0)
    assert est.method == "ekf"
    with pytest.warns(ShortLogWarning, match="taught nothing"):
        start = estimate(seed_model, z[:, :2], method="ekf", Q0=1.0, R0=0.5, x0=[20.0], P0=1.0)
    assert np.array_equal(est.theta, start.theta)  # bit for bit: P_xtheta stays exactly 0
    assert np.allclose(est.Q, 1.0, rtol=4e-16, atol=0) and np.allclose(
        est.R, 0.5, rtol=4e-16, atol=0
    )


#: The start of slide 17 (SYSID 2009): Q0 = 1 in linear coordinates, R known, P_xtheta0 = 0.5.
SLIDE17_START = {
    "Q0": 1.0,
    "R0": 1.0,
    "x0": [20.0],
    "P0": 1.0,
    "parametrisation": "linear",
    "structure": NoiseStructure(R=[[1.0]]),
    "P_theta0": 1.0,
    "P_xtheta0": 0.5,
}


def test_plain_ekf_cross_covariance_decays(seed_model):
    """From P_xtheta0 != 0 the EKF moves theta a little, then freezes: the last
    half of the log changes theta by less than 1e-6 of the first half's motion."""
    z = simulate(seed_model, 0.5, 1.0, 401, x0=[20.0], rng=3)
    with pytest.warns(ShortLogWarning, match="too short to determine Q"):  # the EKF's own verdict
        est = estimate_threeom(
            seed_model, z, **SLIDE17_START, variant="ekf", return_trajectory=True
        )
    q = est.trajectory.theta[:, 0]
    early = abs(q[200] - q[0])
    late = abs(q[-1] - q[200])
    assert early > 1e-3 and late < 1e-6 * early


def test_theta_moves_with_three_om_from_same_start(seed_model):
    z = simulate(seed_model, 0.5, 1.0, 401, x0=[20.0], rng=3)
    est = estimate_threeom(seed_model, z, **SLIDE17_START)
    assert abs(est.Q[0, 0] - 0.5) < 0.3  # learns Q (an EKF stays near 1)


SEED_RUNS = 400


@pytest.fixture(scope="module")
def seed_runs():
    model = LinearModel([[0.9]], [[1.0]])
    return model, simulate(model, 0.5, 1.0, 401, x0=[20.0], P0=[[0.1]], n_runs=SEED_RUNS, rng=17)


def _mean_and_se(values):
    return values.mean(), values.std(ddof=1) / np.sqrt(values.size)


def test_seed_example_from_one_half(seed_runs):
    """Paper: 0.57 / 0.96. The target is 0.05; the test also bounds the Monte Carlo
    error (4 standard errors of a mean of 400 runs)."""
    model, z = seed_runs
    est = estimate(model, z, method="threeom", Q0=1.0, R0=0.5, x0=[20.0], P0=1.0)
    for values, paper in ((est.Q[:, 0, 0], 0.57), (est.R[:, 0, 0], 0.96)):
        mean, se = _mean_and_se(values)
        assert abs(mean - paper) < 0.05
        assert se < 0.01  # Monte Carlo precision well inside the target


def test_seed_example_from_two_two(seed_runs):
    model, z = seed_runs
    est = estimate(model, z, method="threeom", Q0=2.0, R0=2.0, x0=[20.0], P0=1.0)
    # without the quadratic term P_theta barely shrinks: the slide variant says it is unsure
    with pytest.warns(ShortLogWarning, match="in 400 of 400 runs"):
        slide = estimate(
            model, z, method="threeom", Q0=2.0, R0=2.0, x0=[20.0], P0=1.0, variant="slide"
        )
    q, r = est.Q[:, 0, 0].mean(), est.R[:, 0, 0].mean()
    assert abs(q - 0.5) < 0.1 and abs(r - 1.0) < 0.1
    # The slide-literal update learns only the steady-state gain: it stays far off.
    assert slide.Q[:, 0, 0].mean() > 1.0 and slide.R[:, 0, 0].mean() > 2.0
    assert not est.diverged.any() and not slide.diverged.any()


def test_consistency_as_n_grows():
    """Two states, diagonal Q and R: RMSE over 40 runs falls as N goes 500 -> 2000 -> 8000
    (expected halving per step; asserted: each step lower, and 8000 at most 0.7x of 500... ^2)."""
    model = LinearModel([[0.8, 0.2], [0.0, 0.6]], [[1.0, 0.0], [0.0, 1.0]])
    Q, R = np.diag([0.3, 0.2]), np.diag([0.5, 0.4])
    structure = NoiseStructure(Q="diagonal", R="diagonal")
    truth = np.log(np.array([0.3, 0.2, 0.5, 0.4]))
    rmse = []
    for n in (500, 2000, 8000):
        z = simulate(model, Q, R, n, n_runs=40, rng=n)
        est = estimate_threeom(model, z, Q0=np.eye(2), R0=np.eye(2), structure=structure)
        rmse.append(np.sqrt(((est.theta - truth) ** 2).mean(axis=0)))
    rmse = np.array(rmse)
    assert np.all(rmse[1] < rmse[0]) and np.all(rmse[2] < rmse[1])
    assert np.all(rmse[2] < 0.5 * rmse[0])  # 1/sqrt(N) predicts 0.25


def test_time_varying_model_is_estimated():
    n = 4000
    model = LinearModel.from_callables(
        lambda k: [[0.9, 0.1], [0.0, 0.5 + 0.3 * np.sin(2 * np.pi * k / 500)]],
        lambda k: [[1.0, 0.5 * np.cos(2 * np.pi * k / 300)]],
        n,
    )
    Q, R = np.diag([0.2, 0.4]), np.array([[0.5]])
    z = simulate(model, Q, R, n, n_runs=20, rng=5)
    # one of the 20 runs determines Q[1,1] only to 54 % (the limit is 50 %): it says so
    with pytest.warns(ShortLogWarning, match=r"Q\[1,1\] in 1 of 20 runs"):
        est = estimate_threeom(
            model, z, Q0=np.eye(2), R0=[[1.0]], structure=NoiseStructure(Q="diagonal")
        )
    q_mean = np.diagonal(est.Q, axis1=1, axis2=2).mean(axis=0)
    q_se = np.diagonal(est.Q, axis1=1, axis2=2).std(axis=0, ddof=1) / np.sqrt(20)
    assert np.all(np.abs(q_mean - np.diag(Q)) < 5 * q_se + 0.02)
    assert abs(est.R[:, 0, 0].mean() - 0.5) < 5 * est.R[:, 0, 0].std(ddof=1) / np.sqrt(20) + 0.02


def test_known_inputs_do_not_change_the_estimate():
    B = np.array([[1.0], [0.5]])
    forced = LinearModel([[0.8, 0.2], [0.0, 0.6]], np.eye(2), B=B)
    free = LinearModel(forced.F, forced.H)
    u = np.random.default_rng(0).standard_normal((800, 1)) * 5
    Q, R = np.diag([0.3, 0.2]), np.diag([0.5, 0.4])
    z_f = simulate(forced, Q, R, 800, inputs=u, rng=9)
    z_0 = simulate(free, Q, R, 800, rng=9)
    s = NoiseStructure(Q="diagonal", R="diagonal")
    a = estimate_threeom(forced, z_f, Q0=np.eye(2), R0=np.eye(2), inputs=u, structure=s)
    b = estimate_threeom(free, z_0, Q0=np.eye(2), R0=np.eye(2), structure=s)
    assert np.allclose(a.theta, b.theta, rtol=1e-8, atol=1e-10)


def test_random_walk_tracks_a_drifting_r():
    """R jumps from 0.5 to 2 halfway; with Q_theta > 0 the final estimate follows."""
    rng = np.random.default_rng(4)
    n = 6000
    x, zs = 0.0, np.empty((n, 1))
    for k in range(n):
        r = 0.5 if k < n // 2 else 2.0
        zs[k] = x + np.sqrt(r) * rng.standard_normal()
        x = 0.9 * x + np.sqrt(0.5) * rng.standard_normal()
    model = LinearModel([[0.9]], [[1.0]])
    fixed = estimate_threeom(model, zs, Q0=0.5, R0=1.0)
    tracking = estimate_threeom(model, zs, Q0=0.5, R0=1.0, Q_theta=np.diag([0.0, 1e-3]))
    assert abs(tracking.R[0, 0] - 2.0) < abs(fixed.R[0, 0] - 2.0)
    assert abs(tracking.R[0, 0] - 2.0) < 0.6


def test_trajectory_and_batching(seed_runs):
    model, z = seed_runs
    batch = estimate_threeom(
        model, z[:3], Q0=1.0, R0=0.5, x0=[20.0], P0=1.0, return_trajectory=True
    )
    assert batch.trajectory.theta.shape == (3, 401, 2)
    assert batch.trajectory.P_theta.shape == (3, 401, 2, 2)
    assert np.array_equal(batch.trajectory.theta[:, -1], batch.theta)
    for r in range(3):
        single = estimate_threeom(model, z[r], Q0=1.0, R0=0.5, x0=[20.0], P0=1.0)
        assert np.allclose(single.theta, batch.theta[r], rtol=1e-12)
    assert batch.theta_standard_errors.shape == (3, 2)
    assert batch.standard_errors.shape == (3, 2) and batch.parameter_covariance.shape == (3, 2, 2)
    one = estimate_threeom(model, z[0], Q0=1.0, R0=0.5, x0=[20.0], P0=1.0)
    # delta method: log-variance parameters, so se(Q) = Q * se(log Q)
    assert np.allclose(one.standard_errors, one.entries * one.theta_standard_errors, rtol=1e-12)
    text = one.summary()
    assert "threeom" in text and "estimate (standard error)" in text
    assert f"Q[0,0] = {one.entries[0]:.6g} ({one.standard_errors[0]:.3g})" in text


def test_inputs_are_not_modified(seed_runs):
    model, z = seed_runs
    z_ro = readonly_copy(z[:5])
    Q0 = readonly_copy([[1.0]])
    before = z_ro.copy()
    estimate_threeom(model, z_ro, Q0=Q0, R0=0.5, x0=[20.0])
    assert np.array_equal(z_ro, before)


def test_divergence_is_flagged_not_hidden(seed_model):
    # Linear coordinates, a huge prior on theta and far-off guesses: some runs blow up.
    z = simulate(seed_model, 0.5, 1.0, 200, n_runs=50, rng=1) * 30
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = estimate_threeom(
            seed_model,
            z,
            Q0=0.01,
            R0=0.01,
            parametrisation="linear",
            P_theta0=np.eye(2) * 1e4,
            variant="slide",
        )
    assert est.diverged.any() and not est.diverged.all()
    assert any(issubclass(w.category, DivergenceWarning) for w in caught)
    assert np.all(np.isnan(est.Q[est.diverged])) and np.all(est.diverged_at[est.diverged] >= 0)
    # every run that was not flagged ended with usable (PSD) covariances
    assert np.all(est.Q[~est.diverged] >= 0) and np.all(est.R[~est.diverged] > 0)
    r = int(np.argmax(est.diverged))
    with pytest.raises(
        DivergenceError, match=r"diverged at sample \d+: (Q|R)\(theta\) lost positive"
    ):
        estimate_threeom(
            seed_model,
            z[r],
            Q0=0.01,
            R0=0.01,
            parametrisation="linear",
            P_theta0=np.eye(2) * 1e4,
            variant="slide",
        )


def test_divergence_check_catches_indefinite_p_theta():
    """A huge prior on theta in linear coordinates: the Fisher update makes P_theta
    indefinite (or Q, R lose definiteness) before any NaN appears; that is flagged."""
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 200, n_runs=20, rng=1) * 30
    with pytest.warns(DivergenceWarning, match="lost positive semidefiniteness"):
        est = estimate_threeom(
            model,
            z,
            Q0=0.01,
            R0=0.01,
            parametrisation="linear",
            P_theta0=np.eye(2) * 1e4,
            variant="slide",
        )
    assert est.diverged.any()


def test_finite_runaways_are_divergence():
    """The Nile-like trap: a level near 1000, the default prior x0 = 0, P0 = 1. The first
    innovation is ~800 standard deviations, the quadratic term throws R to 1e31: flagged
    as a runaway (no noise can be 1e6 times the data's mean square), not returned."""
    model = LinearModel([[1.0]], [[1.0]])
    rng = np.random.default_rng(0)
    level = 1000.0 + np.cumsum(rng.standard_normal(100) * 40.0)
    z = (level + rng.standard_normal(100) * 120.0)[:, None]
    with pytest.raises(DivergenceError, match=r"diverged at sample 0: a runaway: tr R\(theta\)"):
        estimate_threeom(model, z, Q0=1.0, R0=1e4)
    with pytest.raises(DivergenceError, match=r"standard deviations from the prior x0, P0"):
        estimate_threeom(model, z, Q0=1.0, R0=1.0)
    # with a prior that fits the data the same log is fine
    est = estimate_threeom(model, z, Q0=1600.0, R0=14400.0, x0=[z[0, 0]], P0=1e4)
    assert not est.diverged


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"variant": "fast"}, ModelError, "variant must be one of"),
        ({"parametrisation": "sqrt"}, ModelError, "parametrisation must be 'log' or 'linear'"),
        (
            {"P_xtheta0": [[5.0, 0.0]]},
            CovarianceError,
            "joint prior .* is not positive semidefinite",
        ),
        (
            {"structure": NoiseStructure(Q=-np.ones((1, 1, 1)))},
            ModelError,
            "log parametrisation needs",
        ),
        ({"R0": 0.0}, CovarianceError, "R0 must be positive definite"),
        (
            {"P_theta0": np.eye(3)},
            ValueError,
            r"P_theta0 has shape \(3, 3\) but should be \(2, 2\)",
        ),
    ],
)
def test_threeom_errors(seed_model, kwargs, error, message):
    z = simulate(seed_model, 0.5, 1.0, 50, rng=0)
    args = {"Q0": 1.0, "R0": 0.5} | kwargs
    with pytest.raises(error, match=message):
        estimate_threeom(seed_model, z, **args)


def test_dispatcher_refuses_foreign_options(seed_model):
    z = simulate(seed_model, 0.5, 1.0, 50, rng=0)
    with pytest.raises(
        ModelError, match=r"filter_gain \(for method=\['cm'\]\) do not apply to method='threeom'"
    ):
        estimate(seed_model, z, method="threeom", Q0=1.0, R0=1.0, filter_gain=[[0.2]])
    with pytest.raises(
        ModelError,
        match=r"P0 \(for method=\['threeom', 'ekf', 'mle'\]\) do not apply to method='cm'",
    ):
        estimate(seed_model, z, filter_gain=[[0.2]], P0=1.0)
    with pytest.raises(ModelError, match="needs initial guesses Q0 and R0"):
        estimate(seed_model, z, method="threeom")
