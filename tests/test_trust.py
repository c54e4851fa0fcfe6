"""Regression tests for the cases where the library used to give a confident wrong answer
(every one of them was seen by trying it as a user would)."""

from __future__ import annotations

import copy
import json
import re
import warnings

import control
import numpy as np
import pytest
import scipy.linalg
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from filterpy_noisecov import (
    BoundaryWarning,
    ConvergenceWarning,
    DataError,
    DivergenceError,
    IdentifiabilityError,
    LinearModel,
    NoiseCovWarning,
    NoiseStructure,
    ShortLogWarning,
    estimate,
    estimate_statespace,
    simulate,
    steady_state_gain,
    tune,
)
from filterpy_noisecov.cli import main
from filterpy_noisecov.testing.internals import rank_test

from .helpers import expect_warnings


def _filter(F, H, Q, R):
    kf = KalmanFilter(dim_x=len(F), dim_z=len(H))
    kf.F, kf.H, kf.Q, kf.R = (np.array(a, dtype=float) for a in (F, H, Q, R))
    return kf


def _run_filterpy(kf, zs):
    f = copy.deepcopy(kf)
    for zk in zs:
        f.predict()
        f.update(zk)
    return f


# --- 1. tune could write back R = 0, and tuning that copy again failed ---------------------


def test_boundary_r_is_written_back_usable_and_re_tuning_is_a_fixed_point():
    """F = 0.9, H = 1, Q = 1, R = 0.01, N = 2000: about 13 of 30 seeds put R on the PSD
    boundary. Each says so, writes back a positive definite R, and re-tuning the copy
    works and moves the estimate by less than one standard error."""
    boundary = 0
    for seed in range(30):
        kf = _filter([[0.9]], [[1.0]], [[1.0]], [[0.01]])
        z = simulate(LinearModel(kf.F, kf.H), 1.0, 0.01, 2000, rng=seed)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            tuned, report = tune(kf, z)
            _, again = tune(tuned, z)
        assert all(issubclass(w.category, NoiseCovWarning) for w in caught)
        if report.estimate.on_boundary:
            boundary += 1
            assert any(issubclass(w.category, BoundaryWarning) for w in caught)
            assert any("R was raised to R_FLOOR" in a for a in report.adjustments)
            assert "ON THE BOUNDARY" in report.estimate.summary()
        assert tuned.R[0, 0] > 0
        delta = np.abs(np.asarray(again.estimate.theta) - np.asarray(report.estimate.theta))
        assert np.all(delta <= report.standard_errors)
        assert np.all(np.isfinite(_run_filterpy(tuned, z[:200]).x))
    assert 8 <= boundary <= 20  # the issue saw 13 of 30


# --- 2. a parameter with no effect was called identifiable ----------------------------------


def test_a_parameter_the_measurements_cannot_see_is_refused():
    """Constant-acceleration tracker, only Q[1,2] free (plus R): its design column is
    round-off (1e-15) and used to be scaled up to unit norm: 'identifiable, Q[1,2] = 38,
    standard error 1.6e-17'."""
    F = np.array([[1.0, 1.0, 0.5], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    H = np.array([[1.0, 0.0, 0.0]])
    Q = Q_discrete_white_noise(3, dt=1.0, var=0.1)
    model = LinearModel(F, H)
    z = simulate(model, Q, [[1.0]], 20_000, rng=0)
    pattern = Q.copy()
    pattern[1, 2] = pattern[2, 1] = np.nan
    with pytest.raises(IdentifiabilityError, match=r"Q\[2,1\] has no effect on the measurements"):
        estimate(model, z, Q0=Q, R0=[[1.0]], structure=NoiseStructure(Q=pattern))


def test_null_space_directions_are_distinct_and_orthonormal():
    """Two round-off columns and two equal columns: three distinct invisible directions,
    orthonormal, none written twice (the message used to repeat one direction)."""
    rng = np.random.default_rng(1)
    A = rng.standard_normal((20, 5))
    A[:, 1] = 1e-17
    A[:, 3] = 1e-16
    A[:, 4] = A[:, 0] * 2.0
    bounds = np.linalg.norm(A, axis=0) + 1.0
    report = rank_test(A, ("a", "b", "c", "d", "e"), 1e-9, bounds)
    assert report.rank == 2 and set(report.negligible) == {"b", "d"}
    N = report.null_space
    assert N.shape == (5, 3) and np.allclose(N.T @ N, np.eye(3), atol=1e-12)
    assert np.allclose(A @ N, 0.0, atol=1e-12)
    texts = report.describe_null_space()
    assert len(set(texts)) == 3


def test_rank_test_is_invariant_to_parameter_units():
    """Rescaling a parameter (a column) by 1e12 changes neither the rank nor the verdict."""
    rng = np.random.default_rng(2)
    A = rng.standard_normal((12, 3))
    for scale in (1e-12, 1.0, 1e12):
        B = A * np.array([1.0, scale, 1.0])
        report = rank_test(B, ("a", "b", "c"), 1e-9, np.linalg.norm(B, axis=0) * 3)
        assert report.identifiable and report.condition_number < 1e3


# --- 3. hints that did not help -----------------------------------------------------------


def _apply(hint, model, structure, n_lags):
    """The (model, structure, lags) a hint asks for."""
    if hint.kind == "more_lags":
        return model, structure, hint.n_lags
    if hint.kind == "diagonal":
        q = "diagonal" if "Q" in hint.symbol else "full"
        r = "diagonal" if "R" in hint.symbol else "full"
        return model, NoiseStructure(Q=q, R=r), n_lags
    if hint.kind == "drop_inputs":
        keep = [i for i in range(model.n_noise) if str(i) != hint.names[0]]
        thinner = LinearModel(model.F, model.H, G=model.G[:, keep])
        return thinner, structure, n_lags
    if hint.kind == "known":
        return model, NoiseStructure(Q=structure.Q, R=np.eye(model.n_outputs)), n_lags
    free = {
        "Q": np.full((model.n_noise,) * 2, np.nan),
        "R": np.full((model.n_outputs,) * 2, np.nan),
    }
    for name in hint.names:  # e.g. "Q[1,1]"
        i, j = (int(v) for v in name[2:-1].split(","))
        free[name[0]][i, j] = free[name[0]][j, i] = 0.3
    return model, NoiseStructure(Q=free["Q"], R=free["R"]), n_lags


def test_every_suggested_fix_is_identifiable_and_failing_ones_are_not_suggested():
    """AR(2) + noise with G = I: the old message suggested a diagonal Q, which fails the
    same way. Now every hint is checked, and applying it removes the error."""
    F = np.array([[1.2, -0.5], [1.0, 0.0]])
    H = np.array([[1.0, 0.0]])
    truth = LinearModel(F, H, G=[[1.0], [0.0]])
    z = simulate(truth, [[1.0]], [[0.5]], 5000, rng=0)
    model = LinearModel(F, H)
    for structure in (NoiseStructure(), NoiseStructure(Q="diagonal")):
        with pytest.raises(IdentifiabilityError) as info:
            estimate(model, z, Q0=np.eye(2), R0=[[1.0]], structure=structure)
        hints = info.value.hints
        assert hints, str(info.value)
        assert not any(h.kind == "diagonal" and "Q" in h.symbol for h in hints)
        for hint in hints:
            for dropped in hint.names if hint.kind == "drop_inputs" else (None,):
                one = hint if dropped is None else type(hint)("drop_inputs", "Q", (dropped,))
                m, s, lags = _apply(one, model, structure, None)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", NoiseCovWarning)
                    est = estimate(m, z, Q0=np.eye(m.n_noise), R0=[[1.0]], structure=s, n_lags=lags)
                assert est.identifiability.identifiable


# --- 4. a near-singular Q gave useless filters, silently -----------------------------------


KINCAR_DT = 0.1


def _kincar():
    """python-control's kinematic-car fusion example, linearised at 10 m/s: states (x, y,
    theta), two disturbance inputs (v, delta), four outputs (two position sensors)."""
    A = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    B = np.array([[0.1, 0.0], [0.0, 0.0], [0.0, 10.0 / 3.0 * KINCAR_DT]])
    C = np.vstack([np.eye(2, 3), np.eye(2, 3)])
    Q = np.diag([0.1, 0.01]) * KINCAR_DT
    R = np.diag([0.01, 1.0, 1.0, 0.01])
    return control.ss(A, B, C, 0, dt=KINCAR_DT), LinearModel(A, C, G=B), Q, R


def _prediction_mse(model, Q, R, predictor_gain):
    closed = model.F - predictor_gain @ model.H
    W = model.G @ Q @ model.G.T + predictor_gain @ R @ predictor_gain.T
    return np.trace(scipy.linalg.solve_discrete_lyapunov(closed, W))


@pytest.mark.parametrize("seed", [0, 2, 15, 18, 22])
def test_kincar_fusion_tuned_from_the_truth_is_near_optimal(seed):
    """Started from the true Q, R, 5 of 24 runs used to write back a singular Q whose filter
    had rho = 0.99999 and 950-2270x the optimal prediction error, with no warning. These
    seeds include the four that land on the boundary: every tuned filter is now within
    1.5x of the dlqe optimum, forgets its start within a tenth of the log, and the
    boundary ones say so."""
    sys, truth, Q, R = _kincar()
    z = simulate(truth, Q, R, 50_000, rng=seed)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = estimate_statespace(sys, z, Q0=Q, R0=R)
    kinds = {w.category for w in caught}
    assert kinds <= {BoundaryWarning, ShortLogWarning, ConvergenceWarning}, kinds
    if est.estimate.on_boundary:
        assert BoundaryWarning in kinds
    optimal = steady_state_gain(truth, Q, R).predictor_gain
    ratio = _prediction_mse(truth, Q, R, est.predictor_gain) / _prediction_mse(truth, Q, R, optimal)
    assert ratio < 1.5
    assert est.report.time_constant <= 50_000 / 10
    after = est.report.after
    assert after is not None and abs(after.nis_mean - 4.0) < 0.1


# --- 5. a 3-OM runaway blamed the model ----------------------------------------------------


def test_threeom_runaway_in_tune_is_reported_as_the_estimators_failure():
    rng = np.random.default_rng(0)
    level = 1000.0 + np.cumsum(rng.standard_normal(100) * 40.0)
    z = (level + rng.standard_normal(100) * 120.0)[:, None]  # a Nile-like series
    kf = _filter([[1.0]], [[1.0]], [[1.0]], [[1e4]])  # x = 0, P = 1: far from the data
    with pytest.raises(DivergenceError, match=r"3-OM .* diverged at sample 0: a runaway"):
        tune(kf, z, method="threeom")


# --- 6. short logs passed silently ----------------------------------------------------------


def test_a_short_log_warns_with_the_figures_and_a_too_short_one_is_refused():
    model = LinearModel([[1.0]], [[1.0]])
    z = simulate(model, 1400.0, 15000.0, 8, x0=[1100.0], rng=3)
    with expect_warnings(ShortLogWarning, BoundaryWarning) as caught:  # Q = 0 +- 2e4
        estimate(model, z, Q0=1.0, R0=1.0, x0=[1100.0])
    short = " ".join(str(w.message) for w in caught if w.category is ShortLogWarning)
    assert re.search(r"the standard error of R\[0,0\] is \d+ % of its size", short)
    assert "the default burn-in (0 samples, 10 % of the log) leaves 100 %" in short
    with pytest.raises(DataError, match=r"needs at least 4"):
        estimate(model, z[:3], Q0=1.0, R0=1.0, burn_in=0)
    with pytest.raises(DataError, match=r"3-OM needs at least as many scalar measurements"):
        estimate(model, z[:1], method="threeom", Q0=1.0, R0=1.0)


# --- 7. standard errors were hard to find -------------------------------------------------


def test_every_result_has_standard_errors_in_q_and_r_coordinates(tmp_path, capsys):
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 4000, n_runs=3, rng=5)
    results = {
        "cm": estimate(model, z[0], filter_gain=[[0.2]]),
        "threeom": estimate(model, z[0], method="threeom", Q0=1.0, R0=1.0),
        "cm batch": estimate(model, z, filter_gain=[[0.2]]),
        "threeom batch": estimate(model, z, method="threeom", Q0=1.0, R0=1.0),
    }
    with pytest.warns(ShortLogWarning, match="taught nothing"):
        results["ekf"] = estimate(model, z[0], method="ekf", Q0=1.0, R0=1.0)
    for name, est in results.items():
        lead = (3,) if "batch" in name else ()
        assert est.entry_names == ("Q[0,0]", "R[0,0]"), name
        assert est.standard_errors.shape == (*lead, 2), name
        assert est.parameter_covariance.shape == (*lead, 2, 2), name
        assert json.loads(json.dumps(est.to_dict()))["standard_errors"] is not None
    se = results["cm"].standard_errors
    assert 0.01 < se[0] < 0.05 and 0.01 < se[1] < 0.05  # ~0.1 at N = 401, scaled by 1/sqrt(10)
    text = results["threeom"].summary()
    assert "Q[0,0] = " in text and "log Q" not in text
    model_file = tmp_path / "m.json"
    model_file.write_text(json.dumps({"F": [[0.9]], "H": [[1.0]]}))
    np.save(tmp_path / "z.npy", z[0])
    assert main(["estimate", str(model_file), str(tmp_path / "z.npy"), "--method", "threeom"]) == 0
    out = capsys.readouterr().out
    assert "estimate (standard error)" in out and "log Q" not in out


# --- 8. smaller defects -----------------------------------------------------------------------


def test_q_structure_as_a_nan_pattern_is_accepted_by_tune():
    F = np.array([[0.8, 0.2], [0.0, 0.6]])
    H = np.eye(2)
    z = simulate(LinearModel(F, H), np.diag([0.3, 0.2]), np.diag([0.5, 0.4]), 20_000, rng=4)
    kf = _filter(F, H, np.eye(2), np.eye(2))
    pattern = np.array([[np.nan, 0.0], [0.0, np.nan]])
    _, report = tune(kf, z, q_structure=pattern, r_structure="diagonal")
    assert report.Q[0, 1] == 0.0 and report.estimate.entry_names[:2] == ("Q[0,0]", "Q[1,1]")


def test_cli_messages_only_suggest_what_the_cli_can_do(tmp_path, capsys):
    """An unidentifiable model file: the fixes name CLI options, not Python calls."""
    model_file = tmp_path / "m.json"
    model_file.write_text(json.dumps({"F": [[0.9, 0.1], [0.0, 0.5]], "H": [[1.0, 0.0]]}))
    z = simulate(LinearModel([[0.9, 0.1], [0.0, 0.5]], [[1.0, 0.0]]), np.eye(2), [[1.0]], 500)
    np.save(tmp_path / "z.npy", z)
    assert main(["estimate", str(model_file), str(tmp_path / "z.npy")]) == 2
    err = capsys.readouterr().err
    assert "--q-structure diagonal" in err and "NoiseStructure" not in err
    assert len(err.strip().splitlines()) == 1


def test_the_summary_and_json_say_where_the_gain_came_from(tmp_path, capsys):
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 5000, rng=1)
    assert estimate(model, z, Q0=1.0, R0=1.0).variant == "steady-state gain of Q0, R0"
    assert estimate(model, z, filter_gain=[[0.2]]).variant == "given filter gain"
    assert estimate(model, z, filter_gain=[[0.0]]).variant == "K = 0 predictor"
    model_file = tmp_path / "m.json"
    model_file.write_text(json.dumps({"F": [[0.9]], "H": [[1.0]]}))
    np.save(tmp_path / "z.npy", z)
    out = tmp_path / "e.json"
    assert main(["estimate", str(model_file), str(tmp_path / "z.npy"), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["options"]["gain"] == "steady-state gain of the previous estimate"
    assert data["variant"] == "steady-state gain of Q0, R0, refined"
