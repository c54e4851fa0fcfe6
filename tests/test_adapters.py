import copy

import control
import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise, Saver
from filterpy.kalman import KalmanFilter

from filterpy_noisecov import (
    BoundaryWarning,
    ConvergenceWarning,
    DataError,
    DimensionError,
    IdentifiabilityError,
    LinearModel,
    ModelError,
    TuningWarning,
    apply_tuning,
    cm_parameter_covariance,
    estimate,
    estimate_statespace,
    innovations,
    simulate,
    steady_state_gain,
    tune,
    tune_from_innovations,
)
from filterpy_noisecov.adapters.filterpy import as_measurement_log
from filterpy_noisecov.diagnostics import whiteness

from .helpers import expect_warnings


def snapshot(kf):
    return copy.deepcopy(kf.__dict__)


def assert_unchanged(kf, before):
    after = kf.__dict__
    assert set(after) == set(before)
    for key, old in before.items():
        new = after[key]
        if isinstance(old, np.ndarray):
            assert isinstance(new, np.ndarray) and new.dtype == old.dtype and new.shape == old.shape
            assert np.array_equal(new, old, equal_nan=old.dtype.kind == "f"), key
        elif key.startswith("_"):
            continue  # filterpy's lazy caches
        else:
            assert type(new) is type(old), key


def make_filter(F, H, Q, R, B=None):
    kf = KalmanFilter(dim_x=F.shape[0], dim_z=H.shape[0], dim_u=0 if B is None else B.shape[1])
    kf.F, kf.H, kf.Q, kf.R = F.copy(), H.copy(), Q.copy(), R.copy()
    if B is not None:
        kf.B = B.copy()
    return kf


@pytest.fixture(scope="module")
def two_state_logs():
    F = np.array([[0.8, 0.3], [-0.2, 0.6]])
    H = np.array([[1.0, 0.0], [0.5, 1.0]])
    Q = np.array([[0.4, 0.1], [0.1, 0.3]])
    R = np.array([[0.5, 0.2], [0.2, 0.8]])
    z = simulate(LinearModel(F, H), Q, R, 20_000, rng=12)
    return F, H, Q, R, z


def test_tune_round_trip_with_a_filterpy_filter(two_state_logs):
    F, H, Q, R, z = two_state_logs
    kf = make_filter(F, H, 10 * Q, R / 10)  # wrong by 10x both ways
    before = snapshot(kf)
    tuned, report = tune(kf, z)
    assert_unchanged(kf, before)  # the caller's filter is untouched
    # within 4 standard errors of the truth, parameter by parameter
    names = report.estimate.parameter_names
    truth = {
        "Q[0,0]": Q[0, 0],
        "Q[1,0]": Q[1, 0],
        "Q[1,1]": Q[1, 1],
        "R[0,0]": R[0, 0],
        "R[1,0]": R[1, 0],
        "R[1,1]": R[1, 1],
    }
    theta = np.asarray(report.estimate.theta)
    for name, value, se in zip(names, theta, report.standard_errors, strict=True):
        assert abs(value - truth[name]) < 4 * se, name
    assert report.iterations >= 2 and report.converged
    # the original filter's innovations are not white; the tuned filter's are
    assert report.before is not None and not report.before.white
    assert report.after is not None and report.after.white and report.after.nis_consistent
    # write-back: 2-D float, symmetric, PSD, the steady-state filter gain in K
    for M in (tuned.Q, tuned.R):
        assert M.dtype == np.float64 and M.ndim == 2 and np.array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() >= -1e-12
    assert np.allclose(tuned.K, steady_state_gain(LinearModel(F, H), tuned.Q, tuned.R).filter_gain)
    assert np.array_equal(tuned.M, kf.M)
    text = report.summary()
    assert "estimation pass" in text and "before:" in text and "NOT white" in text


def test_failed_tuning_leaves_the_filter_unchanged(two_state_logs):
    F, H, Q, R, z = two_state_logs
    kf = make_filter(F, H[:1], Q, R[:1, :1])  # one output: a full Q is not identifiable
    before = snapshot(kf)
    with pytest.raises(
        IdentifiabilityError,
        match=r"Fix \(each checked to be identifiable\): a diagonal Q \(q_structure='diagonal'\)"
        r".*q_structure='scale'",
    ):
        tune(kf, z[:, :1])
    assert_unchanged(kf, before)


def test_constant_velocity_tracker_var_is_recovered():
    """Q_discrete_white_noise: estimate the single var (q_structure='scale')."""
    dt, var, r = 0.5, 0.8, 4.0
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = np.array([[1.0, dt], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=8.0)  # 10x too large
    kf.R = np.array([[0.4]])  # 10x too small
    G = np.array([[dt**2 / 2], [dt]])
    zs = simulate(LinearModel(kf.F, kf.H, G=G), [[var]], [[r]], 20_000, rng=3)
    tuned, report = tune(kf, zs, q_structure="scale")
    var_hat = 8.0 * report.q_scale
    se_var = 8.0 * report.standard_errors[0]
    assert abs(var_hat - var) < 4 * se_var
    assert abs(tuned.R[0, 0] - r) < 4 * report.standard_errors[1]
    assert np.allclose(tuned.Q, Q_discrete_white_noise(dim=2, dt=dt, var=var_hat), rtol=1e-9)


def test_measurement_formats_and_saver(two_state_logs):
    F, H, Q, R, z = two_state_logs
    kf = make_filter(F, H, Q, R)
    columns = [row.reshape(2, 1) for row in z[:3000]]
    a = tune(kf, z[:3000]).estimate
    b = tune(kf, columns).estimate
    assert np.allclose(a.Q, b.Q) and np.allclose(a.R, b.R)

    columns[17] = None  # a missing step reads as NaN (the method decides), never as a number
    expected = z[:3000].copy()
    expected[17] = np.nan
    np.testing.assert_array_equal(as_measurement_log(columns, 2), expected)


def test_a_saver_starts_the_log_at_its_first_prior():
    """A Saver filled by running the filter leaves kf.x at the *final* state: tuning from
    kf.x biased var by 65 % (the issue); the Saver's x_prior[0] is the right start."""
    dt = 0.5
    F = np.array([[1.0, dt], [0.0, 1.0]])
    H = np.array([[1.0, 0.0]])
    G = np.array([[dt**2 / 2], [dt]])
    rng = np.random.default_rng(3)
    x0 = np.array([400.0, 30.0])  # a target far from the origin, moving fast
    zs = simulate(LinearModel(F, H, G=G), [[0.8]], [[4.0]], 3000, x0=x0, rng=rng)
    kf = make_filter(F, H, Q_discrete_white_noise(2, dt=dt, var=8.0), np.array([[0.4]]))
    kf.x = np.array([[400.0], [30.0]])
    start = copy.deepcopy(kf)
    saver = Saver(kf)
    for zk in zs:
        kf.predict()
        kf.update(zk)
        saver.save()
    assert abs(kf.x[0, 0] - 400.0) > 1000  # the filter has moved on
    from_saver = tune(kf, saver, q_structure="scale").estimate
    first_prior = copy.deepcopy(start)
    first_prior.x, first_prior.P = saver.x_prior[0], saver.P_prior[0]
    from_prior = tune(first_prior, zs, q_structure="scale").estimate
    assert np.allclose(from_saver.q_scale, from_prior.q_scale, rtol=1e-12)
    assert abs(8.0 * from_saver.q_scale - 0.8) < 4 * 8.0 * from_saver.standard_errors[0]
    final_state = copy.deepcopy(kf)  # what tune(kf, saver) used to start from: far off,
    with expect_warnings(ConvergenceWarning, TuningWarning):  # and now it is flagged
        wrong = tune(final_state, np.array(saver.z), q_structure="scale").estimate
    assert abs(8.0 * wrong.q_scale - 0.8) > 4 * 8.0 * wrong.standard_errors[0]
    bare = Saver(kf, ignore=("x_prior",))
    bare.save()
    with pytest.raises(DataError, match=r"a Saver without the filter's priors \(x_prior\)"):
        tune(kf, bare)


def test_tune_with_control_inputs():
    F = np.array([[0.9, 0.2], [0.0, 0.7]])
    H = np.array([[1.0, 0.0], [0.0, 1.0]])
    B = np.array([[0.0], [1.0]])
    Q, R = np.diag([0.2, 0.1]), np.diag([0.3, 0.4])
    u = np.random.default_rng(1).standard_normal((10_000, 1)) * 3
    z = simulate(LinearModel(F, H, B=B), Q, R, 10_000, inputs=u, rng=2)
    kf = make_filter(F, H, np.eye(2), np.eye(2), B=B)
    _, report = tune(kf, z, us=u, q_structure="diagonal", r_structure="diagonal")
    assert np.all(np.abs(np.diag(report.Q) - np.diag(Q)) < 4 * report.standard_errors[:2])
    with pytest.raises(
        DimensionError, match=r"kf.B is set \(1 control input\(s\)\) but us is None"
    ):
        tune(kf, z)


def test_threeom_method_in_tune(two_state_logs):
    F, H, _, _, z = two_state_logs
    kf = make_filter(F, H, np.eye(2), np.eye(2))
    _, report = tune(kf, z[:5000], method="threeom")
    assert report.estimate.method == "threeom" and report.Q.shape == (2, 2)
    assert report.after is not None and report.after.white
    # the truth has correlated Q and R: forcing both diagonal leaves coloured innovations,
    # and the tuned filter says so instead of passing for a good one
    with pytest.warns(TuningWarning, match=r"innovations on the log are not white"):
        tune(kf, z[:5000], method="threeom", q_structure="diagonal", r_structure="diagonal")


def test_logged_innovations_agree_with_the_rerun_path(two_state_logs):
    F, H, Q, R, z = two_state_logs
    model = LinearModel(F, H)
    kf = make_filter(F, H, Q, R)
    kf.K = steady_state_gain(model, Q, R).filter_gain
    ys = innovations(model, z, filter_gain=kf.K)  # what a Saver of update_steadystate holds
    _, from_logged = tune_from_innovations(kf, ys, burn_in=25)
    rerun = estimate(model, z, filter_gain=kf.K, burn_in=25)
    assert np.allclose(from_logged.estimate.Q, rerun.Q, rtol=1e-12)
    assert np.allclose(from_logged.estimate.R, rerun.R, rtol=1e-12)


def test_apply_tuning_in_place(two_state_logs):
    F, H, _, _, z = two_state_logs
    kf = make_filter(F, H, np.eye(2), np.eye(2))
    tuned, report = tune(kf, z[:4000])
    apply_tuning(kf, report)
    assert np.array_equal(kf.Q, tuned.Q) and np.array_equal(kf.R, tuned.R)
    small = make_filter(F[:1, :1], H[:1, :1], np.eye(1), np.eye(1))
    with pytest.raises(DimensionError, match="the report is for Q"):
        apply_tuning(small, report)


@pytest.mark.parametrize(
    ("change", "error", "message"),
    [
        (
            lambda kf: setattr(kf, "alpha", 1.02),
            ModelError,
            r"kf.alpha = 1.02 \(a fading-memory filter\)",
        ),
        (
            lambda kf: setattr(kf, "Q", 0.1),
            DimensionError,
            r"kf.Q has shape \(\).*filterpy adds a scalar Q",
        ),
        (
            lambda kf: setattr(kf, "R", np.eye(3)),
            DimensionError,
            r"kf.R has shape \(3, 3\) but should be \(2, 2\)",
        ),
        (lambda kf: setattr(kf, "M", np.ones((2, 2))), ModelError, "kf.M .* is nonzero"),
        (lambda kf: setattr(kf, "B", np.ones((3, 1))), DimensionError, r"kf.B has shape \(3, 1\)"),
    ],
)
def test_filter_errors(two_state_logs, change, error, message):
    F, H, Q, R, z = two_state_logs
    kf = make_filter(F, H, Q, R)
    change(kf)
    before = snapshot(kf)
    with pytest.raises(error, match=message):
        tune(kf, z[:1000])
    assert_unchanged(kf, before)


def test_measurement_errors(two_state_logs):
    F, H, Q, R, z = two_state_logs
    kf = make_filter(F, H, Q, R)
    with pytest.raises(
        DimensionError, match=r"zs has shape \(1000, 3\) but should be one log \(n_samples, 2\)"
    ):
        tune(kf, np.ones((1000, 3)))
    bad = z[:1000].copy()
    bad[5, 1] = np.inf  # NaN is a missing value, an infinity an error
    with pytest.raises(
        DataError, match=r"first at step 5\); values must be finite: mark a missing"
    ):
        tune(kf, bad)
    with pytest.raises(DimensionError, match=r"us was given but kf.B is None"):
        tune(kf, z[:1000], us=np.ones((1000, 1)))
    with pytest.raises(ModelError, match=r"method must be one of \("):
        tune(kf, z[:1000], method="bogus")
    with pytest.raises(DimensionError, match="max_iterations must be a positive integer, got 0"):
        tune(kf, z[:1000], max_iterations=0)
    kf.Q = np.zeros((2, 2))
    with pytest.raises(ModelError, match=r"q_structure='scale' needs a nonzero kf.Q"):
        tune(kf, z[:1000], q_structure="scale")


def test_cm_standard_errors_match_monte_carlo(two_state_logs):
    """Bartlett-formula standard errors vs the spread over 200 runs: within 25 %
    (the relative standard error of a 200-run standard deviation is 5 %)."""
    F, H, Q, R, _ = two_state_logs
    model = LinearModel(F, H)
    L = steady_state_gain(model, np.eye(2), np.eye(2)).filter_gain
    z = simulate(model, Q, R, 3000, n_runs=200, rng=8)
    batch = estimate(model, z, filter_gain=L, constraint="none")
    empirical = batch.theta.std(axis=0, ddof=1)
    predicted = np.mean(
        [
            np.sqrt(np.diag(cm_parameter_covariance(model, estimate(model, z[r], filter_gain=L))))
            for r in range(10)
        ],
        axis=0,
    )
    assert np.all(np.abs(predicted / empirical - 1) < 0.25)


# --- python-control --------------------------------------------------------------------


@pytest.fixture(scope="module")
def plant():
    """Two inputs: 'u' a known control, 'w' a disturbance; one output."""
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    B = np.array([[1.0, 0.0], [0.5, 1.0]])
    C = np.array([[1.0, 0.0], [0.0, 1.0]])
    sys = control.ss(A, B, C, 0, dt=0.1, inputs=["u", "w"], outputs=["y0", "y1"])
    truth = LinearModel(A, C, G=B[:, [1]], B=B[:, [0]])
    rng = np.random.default_rng(5)
    u = rng.standard_normal((20_000, 1))
    Q, R = np.array([[0.3]]), np.diag([0.5, 0.2])
    y = simulate(truth, Q, R, 20_000, inputs=u, rng=6)
    return sys, u, y, Q, R


def test_statespace_estimate_gains_and_labels(plant):
    sys, u, y, Q, R = plant
    A_before = sys.A.copy()
    est = estimate_statespace(sys, y, inputs=u, disturbance_inputs=["w"])
    assert np.array_equal(sys.A, A_before)
    assert est.disturbance_indices == (1,) and est.control_indices == (0,)
    theta = np.asarray(est.estimate.theta)
    se = est.report.standard_errors
    assert abs(theta[0] - Q[0, 0]) < 4 * se[0]
    assert np.all(np.abs(np.diag(est.R) - np.diag(R)) < 4 * se[[1, 3]])
    L_pred, P, _ = control.dlqe(sys.A, sys.B[:, [1]], sys.C, est.Q, est.R)
    assert np.allclose(est.predictor_gain, L_pred, rtol=1e-8, atol=1e-10)
    assert np.allclose(est.prior_covariance, P, rtol=1e-8, atol=1e-10)
    S = sys.C @ P @ sys.C.T + est.R
    assert np.allclose(est.filter_gain, P @ sys.C.T @ np.linalg.inv(S), rtol=1e-8)
    same = estimate_statespace(
        sys, y, inputs=np.hstack([u, np.zeros_like(u)]), disturbance_inputs=1
    )
    assert np.allclose(same.Q, est.Q) and np.allclose(same.R, est.R)


def test_estimator_iosystem_matches_our_filter(plant):
    sys, u, y, _, _ = plant
    est = estimate_statespace(sys, y, inputs=u, disturbance_inputs=["w"])
    estim = est.estimator()
    n = 300
    T = np.arange(n) * 0.1
    P0 = est.prior_covariance
    resp = control.input_output_response(estim, T, np.vstack([y[:n].T, u[:n].T]), [np.zeros(2), P0])
    x_pred = resp.outputs.T  # x[k|k-1]
    e = innovations(est.model, y[:n], filter_gain=est.filter_gain, inputs=u[:n])
    assert np.allclose(x_pred @ sys.C.T, y[:n] - e, rtol=1e-8, atol=1e-9)


def test_time_response_data_is_transposed(plant):
    sys, u, _, Q, _ = plant
    truth_sys = control.ss(sys.A, sys.B, sys.C, 0, dt=0.1)
    rng = np.random.default_rng(9)
    n = 5000
    w = rng.standard_normal(n) * np.sqrt(Q[0, 0])
    resp = control.forced_response(truth_sys, T=np.arange(n) * 0.1, U=np.vstack([u[:n, 0], w]))
    assert resp.outputs.shape == (2, n)
    # the response has no measurement noise at all: R's estimate is zero, a boundary answer
    with expect_warnings(BoundaryWarning):
        est = estimate_statespace(
            sys, resp, inputs=u[:n], disturbance_inputs=["w"], r_structure="diagonal", burn_in=10
        )
    assert est.Q.shape == (1, 1) and est.R.shape == (2, 2)
    assert est.estimate.on_boundary and np.all(np.linalg.eigvalsh(est.R) > 0)  # floored
    assert any("R was raised to R_FLOOR" in line for line in est.report.adjustments)


def test_continuous_system_needs_dt_and_uses_van_loan():
    from filterpy_noisecov.adapters.control import van_loan

    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    G = np.array([[0.0], [1.0]])
    sys = control.ss(A, G, [[1.0, 0.0]], 0)
    with pytest.raises(ModelError, match=r"continuous-time .* pass the sampling time"):
        estimate_statespace(sys, np.zeros((100, 1)))
    dt, qc = 0.05, 0.7
    # Van Loan against a fine Riemann sum of the integral
    t = np.linspace(0, dt, 4001)
    import scipy.linalg

    integrand = [scipy.linalg.expm(A * s) @ G @ G.T @ scipy.linalg.expm(A.T * s) for s in t]
    assert np.allclose(van_loan(A, G @ G.T, dt), np.trapezoid(integrand, t, axis=0), rtol=1e-6)
    Fd = scipy.linalg.expm(A * dt)
    truth = LinearModel(
        Fd, [[1.0, 0.0]], G=np.linalg.cholesky(van_loan(A, G @ G.T * qc, dt) + 1e-15 * np.eye(2))
    )
    y = simulate(truth, np.eye(2), [[0.01]], 40_000, rng=4)
    est = estimate_statespace(sys, y, dt=dt)
    se = est.report.standard_errors
    assert abs(est.Q[0, 0] - qc) < 4 * se[0]
    assert est.estimator() is not None


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        (
            {"disturbance_inputs": ["v"]},
            DimensionError,
            r"disturbance input 'v' is not an input of the system; its inputs are \['u', 'w'\]",
        ),
        ({"disturbance_inputs": [5]}, DimensionError, r"index 5 is out of range \(0..1\)"),
        ({"disturbance_inputs": [1, 1]}, DimensionError, "lists an input twice"),
        (
            {"disturbance_inputs": 3},
            DimensionError,
            "disturbance_inputs = 3 but the system has 2 inputs",
        ),
        ({"disturbance_inputs": 0}, ModelError, "no disturbance inputs were chosen"),
        ({"disturbance_inputs": "w"}, DimensionError, "must be an int, a slice or a list"),
        (
            {"disturbance_inputs": ["w"], "inputs": None},
            DimensionError,
            r"1 known input\(s\) .* but inputs is None",
        ),
        (
            {"disturbance_inputs": ["w"], "method": "magic"},
            ModelError,
            r"method must be one of \(",
        ),
    ],
)
def test_statespace_errors(plant, kwargs, error, message):
    sys, u, y, _, _ = plant
    args = {"inputs": u} | kwargs
    with pytest.raises(error, match=message):
        estimate_statespace(sys, y[:2000], **args)


def test_statespace_feedthrough_disturbance_is_refused():
    sys = control.ss([[0.5]], [[1.0, 1.0]], [[1.0]], [[0.0, 1.0]], dt=1)
    with pytest.raises(ModelError, match="feeds through D"):
        estimate_statespace(
            sys, np.zeros((100, 1)), disturbance_inputs=[1], inputs=np.zeros((100, 1))
        )
    with pytest.raises(ModelError, match=r"sys must be a control\.StateSpace"):
        estimate_statespace("not a system", np.zeros((100, 1)))


def test_whiteness_rejects_coloured_noise():
    rng = np.random.default_rng(0)
    e = rng.standard_normal((4000, 1))
    coloured = e + 0.3 * np.roll(e, 1, axis=0)
    assert whiteness(e).white and not whiteness(coloured).white


def test_more_adapter_error_paths(two_state_logs, plant, tmp_path):
    F, H, Q, R, z = two_state_logs
    kf = make_filter(F, H, Q, R)
    with pytest.raises(DataError, match="innovations are too few for n_lags"):
        tune_from_innovations(kf, z[:3], filter_gain=np.zeros((2, 2)))

    class NotAFilter:
        dim_x, dim_z = 2, 2

    incomplete = NotAFilter()
    incomplete.F = F
    with pytest.raises(DimensionError, match="the filter has no attribute H"):
        tune(incomplete, z)
    kf_b = make_filter(F, H, Q, R, B=np.ones((2, 1)))
    with pytest.raises(DimensionError, match="us has 10 steps but zs has 1000"):
        tune(kf_b, z[:1000], us=np.ones((10, 1)))
    sys = control.ss([[-1.0]], [[1.0]], [[1.0]], 0)
    with pytest.raises(ModelError, match="method='threeom' needs a discrete system"):
        estimate_statespace(sys, np.zeros((200, 1)), dt=0.1, method="threeom")


def test_logged_innovations_from_a_saver(two_state_logs):
    F, H, Q, R, z = two_state_logs
    model = LinearModel(F, H)
    kf = make_filter(F, H, Q, R)
    kf.K = steady_state_gain(model, Q, R).filter_gain
    saver = Saver(kf)
    for zk in z[:3000]:  # a real filterpy run with the fixed gain, recorded by a Saver
        kf.update_steadystate(zk)
        saver.save()
        kf.predict_steadystate()
    kf2 = make_filter(F, H, Q, R)
    kf2.K = kf.K.copy()
    _, report = tune_from_innovations(kf2, saver)
    direct = estimate(model, z[:3000], filter_gain=kf.K, burn_in=0)
    assert np.allclose(report.estimate.Q, direct.Q, rtol=1e-10)


def test_tuning_figure_is_written(two_state_logs, tmp_path):
    F, H, Q, R, z = two_state_logs
    _, report = tune(make_filter(F, H, 10 * Q, R / 10), z[:5000])
    path = tmp_path / "acf.png"
    report.plot_autocorrelation(str(path))
    assert path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size > 5000
    assert report.to_dict()["after"]["white"] in (True, False)


def test_refinement_survives_a_first_pass_that_projects_q_to_zero():
    """A far-off filter's first CM pass can give a negative Q scale (PSD: zero), whose
    gain would be open loop on this unstable tracker; the refined answer is still
    within 4 standard errors of the truth."""
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = np.array([[1.0, 0.1], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.Q = Q_discrete_white_noise(dim=2, dt=0.1, var=20.0)  # truth var 2
    kf.R = np.array([[0.05]])  # truth 0.5
    zs = simulate(LinearModel(kf.F, kf.H, G=[[0.005], [0.1]]), [[2.0]], [[0.5]], 20_000, rng=4)
    _, report = tune(kf, zs, q_structure="scale")
    assert report.estimate.method == "cm" and report.iterations > 1
    assert abs(20.0 * report.q_scale - 2.0) < 4 * 20.0 * report.standard_errors[0]
    assert abs(report.R[0, 0] - 0.5) < 4 * report.standard_errors[1]
