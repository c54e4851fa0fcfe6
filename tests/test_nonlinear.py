"""Tuning filterpy's UnscentedKalmanFilter and ExtendedKalmanFilter: the passes against
filterpy itself, the vectorised passes against the plain ones, a linear model wrapped in
a UKF against the linear MLE, flat directions, structures, starts, and refusals."""

from __future__ import annotations

import copy
import warnings

import numpy as np
import pytest
from filterpy.kalman import JulierSigmaPoints, MerweScaledSigmaPoints, UnscentedKalmanFilter

from filterpy_noisecov import (
    FlatLikelihoodWarning,
    LinearModel,
    NoiseStructure,
    estimate_mle,
    estimate_nonlinear,
    log_likelihood,
    simulate,
    tune,
)
from filterpy_noisecov._nonlinear_pass import ObservedSteps
from filterpy_noisecov.adapters._nonlinear import read_nonlinear_filter
from filterpy_noisecov.examples import pendulum_fx, pendulum_hx, radar_hx, radar_jacobian
from filterpy_noisecov.exceptions import DimensionError, ModelError

from .nonlinear_systems import Pendulum, Radar

PENDULUM = Pendulum()
RADAR = Radar()


def _one(a: np.ndarray, m: int = 1) -> np.ndarray:
    return np.repeat(np.asarray(a, dtype=float)[None], m, axis=0)


def _run(nl, z, kf, Q, R, m=1, **kw):
    """One pass of ``m`` copies of ``(Q, R)`` over ``z`` from the filter's state."""
    x0 = np.asarray(kf.x, dtype=float).reshape(-1)
    return nl.run(
        _one(z, m), ObservedSteps.of(z), _one(x0, m), _one(kf.P, m), _one(Q, m), _one(R, m), **kw
    )


def _pendulum_log(n_steps: int, seed: int) -> np.ndarray:
    z, _ = PENDULUM.simulate(1, n_steps, np.random.default_rng(seed))
    return z[0]


def _radar_log(n_steps: int, seed: int) -> np.ndarray:
    z, _ = RADAR.simulate(1, n_steps, np.random.default_rng(seed))
    return z[0]


def test_plain_ukf_pass_is_filterpy_predict_update_loop() -> None:
    ukf = PENDULUM.filter()
    z = _pendulum_log(400, 1)
    z[[7, 100, 101]] = np.nan  # missing steps: update(None)
    reference = copy.deepcopy(ukf)
    total = 0.0
    for k in range(z.shape[0]):
        reference.predict()
        if np.isnan(z[k]).any():
            reference.update(None)
        else:
            reference.update(z[k])
            total += reference.log_likelihood
    nl = read_nonlinear_filter(ukf, HJacobian=None, Hx=None, vectorized=False)
    out = _run(nl, z, ukf, ukf.Q, ukf.R, predict_first=True)
    assert out.log_likelihood[0] == pytest.approx(total, rel=1e-10, abs=1e-10)
    assert np.allclose(out.states[0, -1], reference.x, rtol=1e-10, atol=1e-12)


def test_plain_ekf_pass_is_filterpy_update_predict_loop_with_partial_steps() -> None:
    ekf = RADAR.filter()
    z = _radar_log(300, 2)
    z[10] = np.nan  # a missing step
    z[20, 1] = np.nan  # only the range reported
    reference = copy.deepcopy(ekf)
    total = 0.0
    for k in range(z.shape[0]):
        seen = np.flatnonzero(~np.isnan(z[k]))
        if seen.size == 2:
            reference.update(
                z[k].reshape(2, 1), radar_jacobian, lambda x: radar_hx(x).reshape(2, 1)
            )
        elif seen.size:
            reference.update(
                z[k, seen].reshape(-1, 1),
                lambda x, s=seen: radar_jacobian(x)[s],
                lambda x, s=seen: radar_hx(x)[s].reshape(-1, 1),
                R=reference.R[np.ix_(seen, seen)],
            )
        else:
            reference.update(None, radar_jacobian, radar_hx)
        if seen.size:
            total += reference.log_likelihood
        reference.predict()
    nl = read_nonlinear_filter(ekf, HJacobian=radar_jacobian, Hx=radar_hx, vectorized=False)
    out = _run(nl, z, ekf, ekf.Q, ekf.R)
    assert out.log_likelihood[0] == pytest.approx(total, rel=1e-10)
    assert np.isnan(out.innovations[0, 10]).all() and np.isnan(out.innovations[0, 20, 1])


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_vectorised_pass_equals_plain_pass(kind: str) -> None:
    if kind == "ukf":
        kf, z, fns = PENDULUM.filter(), _pendulum_log(300, 3), {}
        z[[5, 6]] = np.nan
    else:
        kf, z = RADAR.filter(), _radar_log(300, 3)
        fns = {"HJacobian": radar_jacobian, "Hx": radar_hx}
        z[5] = np.nan
        z[9, 0] = np.nan
    plain = read_nonlinear_filter(kf, vectorized=False, **{"HJacobian": None, "Hx": None, **fns})
    fast = read_nonlinear_filter(kf, vectorized=True, **{"HJacobian": None, "Hx": None, **fns})
    scales = np.array([0.3, 1.0, 4.0])
    Q = kf.Q[None] * scales[:, None, None]
    R = kf.R[None] / scales[:, None, None]
    x0 = np.asarray(kf.x, dtype=float).reshape(-1)
    steps = ObservedSteps.of(z)
    args = (_one(z, 3), steps, _one(x0, 3), _one(kf.P, 3), Q, R)
    a, b = plain.run(*args, linearise=True), fast.run(*args, linearise=True)
    assert np.allclose(b.log_likelihood, a.log_likelihood, rtol=1e-10, atol=0)
    assert np.allclose(b.innovations, a.innovations, rtol=1e-8, atol=1e-10, equal_nan=True)
    assert np.allclose(b.linearisation.H, a.linearisation.H, rtol=1e-7, atol=1e-9)
    assert np.allclose(b.linearisation.F, a.linearisation.F, rtol=1e-7, atol=1e-9)


def _state(kf) -> dict:
    return {k: copy.deepcopy(v) for k, v in vars(kf).items() if not callable(v)}


def _same(a: dict, b: dict) -> bool:
    for key in a:
        x, y = a[key], b[key]
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not np.array_equal(np.asarray(x), np.asarray(y)):
                return False
        elif type(x).__module__ == "builtins" and x != y and x == x:
            return False
    return True


class _Boom(RuntimeError):
    pass


def test_caller_filter_is_never_modified_also_when_fx_raises_midway() -> None:
    ukf = PENDULUM.filter()
    z = _pendulum_log(200, 4)
    before = _state(ukf)
    calls = {"n": 0}

    def fx(x, dt):
        calls["n"] += 1
        if calls["n"] > 3000:  # well into the search
            raise _Boom("fx failed")
        return pendulum_fx(x, dt)

    ukf.fx = fx
    before = _state(ukf)
    with pytest.raises(_Boom):
        tune(ukf, z, q_structure="scale")
    assert calls["n"] > 3000 and _same(before, _state(ukf))
    calls["n"] = -(10**9)  # never raises now
    tuned, report = tune(ukf, z, q_structure="scale")
    assert _same(before, _state(ukf))
    assert tuned is not ukf and not np.array_equal(tuned.Q, ukf.Q)
    assert np.array_equal(tuned.x, ukf.x) and report.n_passes > 0


def test_linear_model_in_a_ukf_is_the_linear_mle() -> None:
    F = np.array([[0.95, 0.1], [0.0, 0.8]])
    H = np.array([[1.0, 0.0]])
    model = LinearModel(F, H)
    Q_true, R_true = np.diag([0.2, 0.1]), np.array([[0.5]])
    z = simulate(model, Q_true, R_true, 1500, rng=5)
    points = MerweScaledSigmaPoints(2, alpha=0.5, beta=2.0, kappa=1.0)
    ukf = UnscentedKalmanFilter(2, 1, 1.0, lambda x: x @ H.T, lambda x, dt: x @ F.T, points)
    ukf.x, ukf.P = np.zeros(2), np.eye(2)
    ukf.Q, ukf.R = 10 * Q_true, R_true / 10
    # the same likelihood at the same point: a UKF is exact on a linear model
    nl = read_nonlinear_filter(ukf, HJacobian=None, Hx=None, vectorized=True)
    out = _run(nl, z, ukf, Q_true, R_true)
    exact = log_likelihood(model, Q_true, R_true, z, x0=np.zeros(2), P0=np.eye(2))
    assert out.log_likelihood[0] == pytest.approx(exact, rel=1e-10)
    structure = NoiseStructure(Q="diagonal", R="full")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        linear = estimate_mle(
            model,
            z,
            x0=np.zeros(2),
            P0=np.eye(2),
            structure=structure,
            Q0=ukf.Q,
            R0=ukf.R,
            start="guess",
        )
        est = estimate_nonlinear(ukf, z, q_structure="diagonal", vectorized=True, tolerance=1e-8)
    se = np.asarray(linear.standard_errors)
    assert np.all(np.abs(np.asarray(est.entries) - linear.entries) < 0.01 * se)
    assert np.allclose(est.standard_errors, se, rtol=0.02)
    assert est.log_likelihood == pytest.approx(float(linear.log_likelihood), abs=1e-6)


def test_flat_likelihood_names_the_direction() -> None:
    # two identical states seen through their sum: only Q[0,0] + Q[1,1] is visible
    points = MerweScaledSigmaPoints(2, alpha=0.5, beta=2.0, kappa=1.0)
    ukf = UnscentedKalmanFilter(
        2, 1, 1.0, lambda x: x[..., :1] + x[..., 1:], lambda x, dt: 0.9 * x, points
    )
    ukf.Q, ukf.R, ukf.P = np.diag([0.3, 0.1]), np.array([[1.0]]), np.eye(2)
    model = LinearModel(0.9 * np.eye(2), [[1.0, 1.0]])
    z = simulate(model, np.diag([0.2, 0.2]), [[1.0]], 2000, rng=6)
    with pytest.warns(FlatLikelihoodWarning, match=r"flat along 0.71\*Q\[1,1\] - 0.71\*Q\[0,0\]"):
        est = estimate_nonlinear(ukf, z, q_structure="diagonal", vectorized=True)
    report = est.identifiability
    assert not report.identifiable and report.null_space.shape == (3, 1)
    direction = report.null_space[:, 0] * np.sign(report.null_space[0, 0])
    assert np.allclose(direction, [2**-0.5, -(2**-0.5), 0.0], atol=1e-2)
    assert np.all(np.isnan(est.standard_errors))


def test_scale_structure_report_and_tuned_copy() -> None:
    ekf = RADAR.filter()
    z = _radar_log(800, 7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tuned, report = tune(
            ekf,
            z,
            HJacobian=radar_jacobian,
            Hx=radar_hx,
            q_structure="scale",
            r_structure="diagonal",
            vectorized=True,
        )
    est = report.estimate
    assert est.entry_names == ("Q:basis[0]", "R[0,0]", "R[1,1]")
    assert report.q_scale == pytest.approx(float(est.entries[0]))
    assert np.allclose(tuned.Q, report.q_scale * ekf.Q, rtol=1e-10)
    assert np.allclose(tuned.R, np.diag(est.entries[1:]), rtol=1e-12)
    assert tuned.Q.dtype == np.float64 and tuned.Q.shape == (4, 4)
    # the truth (Q = 10 kf.Q, R = diag) within 3.5 standard errors
    truth = np.array([10.0, RADAR.r_range, RADAR.r_bearing])
    assert np.all(np.abs(est.entries - truth) < 3.5 * est.standard_errors)
    assert report.n_passes == est.n_passes + 1 and est.n_passes < 20
    assert report.before.nis_mean < 1.0 < report.after.nis_mean < 3.0  # p = 2 when right
    assert "filter pass" in report.summary() and report.to_dict()["n_passes"] == report.n_passes


def test_starts_are_reported_and_cm_beats_the_guess() -> None:
    ukf = PENDULUM.filter()
    z = _pendulum_log(1000, 8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate_nonlinear(ukf, z, q_structure="scale", vectorized=True)  # auto
        from_cm = estimate_nonlinear(ukf, z, q_structure="scale", vectorized=True, start="cm")
    starts = dict(est.start_candidates)
    assert set(starts) == {"filter", "cm"} and starts["cm"] > starts["filter"]
    assert est.start == "cm" and est.start_log_likelihood == starts["cm"]
    assert from_cm.start == "cm" and dict(from_cm.start_candidates)["cm"] == starts["cm"]
    assert est.log_likelihood >= max(starts.values())
    assert np.allclose(est.entries, from_cm.entries, rtol=1e-3)


def test_plain_and_vectorised_tuning_agree_and_missing_steps_as_none() -> None:
    ukf = PENDULUM.filter()
    z = _pendulum_log(250, 9)
    z[[30, 31, 120]] = np.nan
    as_list = [None if np.isnan(row).all() else row for row in z]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fast = estimate_nonlinear(
            ukf, as_list, q_structure="scale", vectorized=True, start="filter"
        )
        plain = estimate_nonlinear(ukf, z, q_structure="scale", start="filter")
    assert np.allclose(plain.entries, fast.entries, rtol=1e-5)
    assert np.allclose(plain.standard_errors, fast.standard_errors, rtol=1e-3)
    assert plain.n_passes == plain.n_evaluations > fast.n_passes
    assert fast.n_observed == 247


def test_refusals_name_the_argument_and_the_fix() -> None:
    ukf, ekf = PENDULUM.filter(), RADAR.filter()
    z = _pendulum_log(50, 10)
    with pytest.raises(ModelError, match="HJacobian=<callable>"):
        tune(ekf, _radar_log(50, 10))
    with pytest.raises(ModelError, match="method='mle'"):
        tune(ukf, z, method="cm")
    with pytest.raises(ModelError, match="start must be"):
        tune(ukf, z, start="truth")
    with pytest.raises(DimensionError, match=r"\(n_samples, 1\)"):
        tune(ukf, np.zeros((50, 3)))
    julier = copy.deepcopy(ukf)
    julier.points_fn = JulierSigmaPoints(2, kappa=1.0)
    julier.Wm, julier.Wc = julier.points_fn.Wm, julier.points_fn.Wc
    with pytest.raises(ModelError, match="MerweScaledSigmaPoints"):
        tune(julier, z, vectorized=True)
    scalar_only = copy.deepcopy(ukf)
    scalar_only.hx = lambda x: np.array([x[0]])  # one state at a time
    with pytest.raises(DimensionError, match="hx is called on a batch"):
        tune(scalar_only, z, vectorized=True)
    with pytest.raises(ModelError, match="us is for an ExtendedKalmanFilter"):
        tune(ukf, z, us=np.zeros((50, 1)))
    with pytest.raises(ModelError, match="HJacobian and Hx are for an ExtendedKalmanFilter"):
        tune(ukf, z, HJacobian=radar_jacobian, Hx=radar_hx)
    assert pendulum_hx(np.zeros((3, 2))).shape == (3, 1)  # the test system itself is batched


def test_a_variance_driven_to_zero_is_reported_not_called_flat() -> None:
    silent = Pendulum(q=1e-12)  # no torque noise at all in the data
    z, _ = silent.simulate(1, 1000, np.random.default_rng(11))
    est = estimate_nonlinear(PENDULUM.filter(), z[0], q_structure="scale", vectorized=True)
    assert est.at_zero.tolist() == [True, False] and bool(est.on_boundary)
    assert float(est.entries[0]) < 1e-4 * 0.1 and est.identifiability.identifiable
    se = est.standard_errors
    assert np.isnan(se[0]) and abs(float(est.entries[1]) - silent.r) < 3 * se[1]
    assert any("went to (near) zero" in note for note in est.notes)


def test_ekf_controls_reach_predict_in_both_passes() -> None:
    ekf = RADAR.filter()
    ekf.B = np.kron(np.eye(2), np.array([[0.5], [1.0]]))  # commanded accelerations
    rng = np.random.default_rng(12)
    us = rng.normal(0.0, 0.2, (200, 2))
    z = _radar_log(200, 12)
    reference = copy.deepcopy(ekf)
    total = 0.0
    for k in range(z.shape[0]):
        reference.update(z[k].reshape(2, 1), radar_jacobian, lambda x: radar_hx(x).reshape(2, 1))
        total += reference.log_likelihood
        reference.predict(u=us[k].reshape(2, 1))
    fns = {"HJacobian": radar_jacobian, "Hx": radar_hx}
    for vectorized in (False, True):
        nl = read_nonlinear_filter(ekf, vectorized=vectorized, **fns)
        out = _run(nl, z, ekf, ekf.Q, ekf.R, u=us)
        assert out.log_likelihood[0] == pytest.approx(total, rel=1e-10)
    with pytest.raises(DimensionError, match=r"kf\.B is set but us is None"):
        tune(ekf, z, **fns)
