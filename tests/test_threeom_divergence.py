"""Diverged runs of a 3-OM batch: flagged, never an exception, and frozen at their last good
values while the other runs go on exactly as without them (general kernels and scalar paths).
"""

import warnings

import numpy as np
import pytest

from filterpy_noisecov import DivergenceWarning, LinearModel, estimate_threeom, simulate
from filterpy_noisecov.estimators import _threeom_kernels as kernels
from filterpy_noisecov.estimators import _threeom_scalar as scalar
from filterpy_noisecov.estimators import threeom
from filterpy_noisecov.estimators._registry import Data, make_options
from filterpy_noisecov.examples import seed_example

from .helpers import far_off_logs

WALK = LinearModel([[1.0]], [[1.0]])
FAR_START = {"Q0": 1600.0, "R0": 14400.0, "P0": 1e4, "x0": [5.0]}
RUN_FIELDS = (
    "theta",
    "theta_covariance",
    "Q",
    "R",
    "entries",
    "parameter_covariance",
    "log_likelihood",
    "innovation_covariance",
    "diverged_at",
)


def _quiet(model, z, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return estimate_threeom(model, z, **kwargs)


def _same_runs(est, rows, alone):
    """The estimate's ``rows`` equal the estimate ``alone`` bit for bit."""
    for name in RUN_FIELDS:
        got, want = np.asarray(getattr(est, name))[rows], np.asarray(getattr(alone, name))
        assert np.array_equal(got, want, equal_nan=True), name
    assert np.array_equal(est.trajectory.theta[rows], alone.trajectory.theta, equal_nan=True)
    assert np.array_equal(est.trajectory.P_theta[rows], alone.trajectory.P_theta, equal_nan=True)


def test_linear_coordinates_flag_a_run_instead_of_stopping_lapack():
    """The seed example in linear coordinates: runs that diverge used to go on to NaN and
    stop the SVD of the safeguard for the whole batch (LinAlgError); now they are flagged
    and the others are what they are without them."""
    ex = seed_example()
    z = simulate(ex.model, ex.Q, ex.R, ex.n_samples, x0=ex.x0, P0=ex.P0, n_runs=40, rng=0)
    kwargs = {"Q0": [[1.0]], "R0": [[0.5]], "parametrisation": "linear", "x0": ex.x0}
    with pytest.warns(DivergenceWarning, match=r"diverged in \d+ of 40 run\(s\) \(first reason"):
        est = estimate_threeom(ex.model, z, return_trajectory=True, **kwargs)
    bad = est.diverged
    assert bad.any() and not bad.all()
    assert np.all(est.diverged_at[bad] >= 0) and np.all(est.diverged_at[~bad] == -1)
    assert np.all(np.isnan(est.Q[bad])) and np.all(np.isnan(est.R[bad]))
    assert np.all(np.isfinite(est.theta)) and np.all(np.isfinite(est.theta_covariance))
    healthy = _quiet(ex.model, z[~bad], return_trajectory=True, **kwargs)
    _same_runs(est, ~bad, healthy)


def test_safeguard_leaves_a_non_finite_run_to_the_divergence_test():
    """A NaN (or inf) run in the linear safeguard keeps its values; the others are
    safeguarded as if alone, and LAPACK never sees the NaN."""
    r = np.random.default_rng(0)
    A = r.standard_normal((5, 3, 3))
    Px = A @ np.swapaxes(A, 1, 2) + np.eye(3)
    Pt = A[:, :2, :2] @ np.swapaxes(A[:, :2, :2], 1, 2)
    Pxt = 2.0 * r.standard_normal((5, 3, 2))
    Px[1, 0, 0], Pt[3, 1, 1], Pxt[4, 2, 0] = np.nan, np.inf, np.nan
    with np.errstate(all="ignore"):
        Pt_new, Pxt_new = kernels._safeguard(Px, Pxt, Pt)
    good = [0, 2]
    Pt_good, Pxt_good = kernels._safeguard(Px[good], Pxt[good], Pt[good])
    assert np.array_equal(Pt_new[good], Pt_good) and np.array_equal(Pxt_new[good], Pxt_good)
    for run in (1, 3, 4):
        assert np.array_equal(Pt_new[run], Pt[run], equal_nan=True)
        assert np.array_equal(Pxt_new[run], Pxt[run], equal_nan=True)


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("rows", [slice(None), [0, 1, 2, 23]])  # run arrays, lockstep floats
def test_diverged_runs_stay_at_their_values_from_before_the_divergence(monkeypatch, fast, rows):
    monkeypatch.setattr(threeom, "FAST_PATHS", fast)
    z = far_off_logs()[rows]
    est = _quiet(WALK, z, return_trajectory=True, **FAR_START)
    bad = est.diverged
    assert bad[-1] and not bad.all() and 0 < est.diverged_at[-1] < 20
    for r in np.nonzero(bad)[0]:
        at = int(est.diverged_at[r])
        # the state recorded before the step that diverged (no random walk: P_theta too)
        assert np.array_equal(est.theta[r], est.trajectory.theta[r, at - 1])
        assert np.array_equal(est.theta_covariance[r], est.trajectory.P_theta[r, at - 1])
        assert np.all(np.isnan(est.trajectory.theta[r, at + 1 :]))
        # that run alone on the log up to that step
        alone = _quiet(WALK, z[r : r + 1, :at], **FAR_START)
        assert not alone.diverged[0]
        np.testing.assert_allclose(est.theta[r], alone.theta[0], rtol=1e-12)
        np.testing.assert_allclose(est.theta_covariance[r], alone.theta_covariance[0], rtol=1e-12)
    _same_runs(est, ~bad, _quiet(WALK, z[~bad], return_trajectory=True, **FAR_START))


@pytest.mark.parametrize("fast", [True, False])
def test_one_diverged_run_stays_at_its_values_from_before_the_divergence(monkeypatch, fast):
    """A single log raises DivergenceError; its recursion (the one-run float loop of the
    scalar path, or the kernels) still stops at the last good state."""
    z = far_off_logs()[-1:]
    start = {name: value for name, value in FAR_START.items() if name != "x0"}
    options = make_options("threeom", start)
    batch = threeom._measurement_batch(WALK, z)
    data = Data(z, None, FAR_START["x0"])
    problem, state, _ = threeom._set_up(WALK, data, options, batch, "3-om")
    run = scalar.run_scalar if fast else kernels.run_recursion
    out = run(problem, state, keep_trajectory=True)
    assert out is not None
    at = int(out.diverged_at[0])
    assert at > 0
    assert np.array_equal(out.theta[0], out.trajectory_theta[0, at - 1])
    assert np.array_equal(out.P_theta[0], out.trajectory_P[0, at - 1])
    assert np.all(np.isnan(out.trajectory_theta[0, at + 1 :]))
