"""3-OM and the plain augmented EKF with missing measurements: exact checks and the API.

A NaN (None, masked) sample skips the measurement update, a partly measured vector is
updated with its measured entries only. The checks here are exact (to rounding):

* gap-free logs take the unchanged path, and an all-True mask agrees with it;
* whole-step gaps equal the recursion of a time-varying model on the measured samples
  alone (the prediction over a gap composed into one step), on the scalar fast path
  and the general kernels;
* partly measured vectors equal an unvectorised reference recursion written from the
  documented equations on the observed sub-vectors and sub-blocks;
* with theta frozen, the increments are the gradient of the exact likelihood of the
  measured entries (central finite differences).

The Monte Carlo checks are in ``test_threeom_missing_mc.py``.
"""

import warnings
from dataclasses import replace

import numpy as np
import pytest

from filterpy_noisecov import (
    DataError,
    LinearModel,
    NoiseStructure,
    ShortLogWarning,
    estimate,
    estimate_threeom,
    simulate,
)
from filterpy_noisecov.estimators import _threeom_kernels as kernels
from filterpy_noisecov.estimators import _threeom_scalar as scalar
from filterpy_noisecov.estimators import threeom
from filterpy_noisecov.estimators._registry import Data, make_options

SEED = LinearModel([[0.9]], [[1.0]])
PAPER = {"Q0": 1.0, "R0": 0.5, "x0": [20.0], "P0": 1.0}


def _quiet(function, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShortLogWarning)
        return function(*args, **kwargs)


def _with_gaps(z, fraction, rng, keep_first=True):
    """A copy of ``z`` with whole samples missing at random (each run its own pattern)."""
    z = np.array(z, dtype=float, copy=True)
    missing = np.random.default_rng(rng).random(z.shape[:-1]) < fraction
    if keep_first:
        missing[..., 0] = False
    z[missing] = np.nan
    return z


def _close(a, b, rtol):
    a, b = np.asarray(a), np.asarray(b)
    scale = max(float(np.abs(b).max()), 1e-300)
    return a.shape == b.shape and float(np.abs(a - b).max()) <= rtol * scale


# ---------------------------------------------------------------------------------------------
# Gap-free logs: the unchanged path
# ---------------------------------------------------------------------------------------------


def test_gap_free_logs_take_the_unchanged_path(monkeypatch):
    """No NaN: the problem carries no mask, so every step runs the original update (the
    ``observed is None`` branch); with a NaN the mask is exactly the measured entries."""
    seen = []
    original = threeom.run_scalar

    def spy(problem, state, **kwargs):
        seen.append(problem.observed)
        return original(problem, state, **kwargs)

    monkeypatch.setattr(threeom, "run_scalar", spy)
    z = simulate(SEED, 0.5, 1.0, 60, x0=[20.0], n_runs=3, rng=1)
    estimate_threeom(SEED, z, **PAPER)
    gappy = _with_gaps(z, 0.2, 2)
    estimate_threeom(SEED, gappy, **PAPER)
    assert seen[0] is None
    assert np.array_equal(seen[1], ~np.isnan(gappy))


def _problem(model, z, variant="3-om", x0=None, **options):
    """The validated problem and start of ``estimate_threeom(model, z, **options)``."""
    opts = make_options("threeom", {"variant": variant, **options})
    batch = threeom._measurement_batch(model, z)
    problem, state, _ = threeom._set_up(model, Data(z, None, x0), opts, batch, variant)
    return problem, state


RUN_FIELDS = ("theta", "P_theta", "loglik", "innovation_covariance", "diverged_at")


@pytest.mark.parametrize("variant", ["3-om", "slide", "ekf"])
@pytest.mark.parametrize("runs", [1, 3, 20])
def test_an_all_true_mask_agrees_with_the_gap_free_path(variant, runs):
    """The masked update with every entry observed gives the gap-free numbers (1e-12), on
    the scalar fast path (floats, run arrays) and the general kernels, for one and two
    outputs."""
    two = LinearModel([[0.9, 0.1], [0.0, 0.7]], [[1.0, 0.0], [0.4, 1.0]])
    cases = [
        (SEED, simulate(SEED, 0.5, 1.0, 80, x0=[20.0], n_runs=runs, rng=3), PAPER),
        (
            two,
            simulate(two, np.diag([0.3, 0.2]), np.diag([0.5, 0.4]), 80, n_runs=runs, rng=4),
            {
                "Q0": np.eye(2),
                "R0": np.eye(2),
                "structure": NoiseStructure("diagonal", "full"),
                "P_theta0": 0.1 * np.eye(5),
            },
        ),
    ]
    for model, z, options in cases:
        problem, state = _problem(model, z, variant, **options)
        masked = replace(problem, observed=np.ones(problem.z.shape, dtype=bool))
        for run in (scalar.run_scalar, kernels.run_recursion):
            plain, full = run(problem, state), run(masked, state)
            if plain is None:  # not a scalar model: the general kernels only
                continue
            for name in RUN_FIELDS:
                assert _close(getattr(full, name), getattr(plain, name), 1e-12), (run, name)


# ---------------------------------------------------------------------------------------------
# Whole-step gaps: a time-varying model on the measured samples
# ---------------------------------------------------------------------------------------------


def _compressed(z_run):
    """The measured samples of a scalar log and the time-varying seed model between them:
    over a gap of g steps F^g and G^2 = sum F^2i (Q(theta) does not change in a gap)."""
    times = np.flatnonzero(~np.isnan(z_run[:, 0]))
    steps = np.diff(np.append(times, times[-1] + 1))
    F = 0.9**steps
    G = np.sqrt([sum(0.81**i for i in range(g)) for g in steps])
    model = LinearModel(F[:, None, None], np.ones((len(times), 1, 1)), G=G[:, None, None])
    return model, z_run[times]


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("variant", ["3-om", "ekf"])
@pytest.mark.parametrize("runs", [1, 3, 17])
def test_whole_step_gaps_equal_a_time_varying_model_on_the_measured_samples(
    monkeypatch, fast, variant, runs
):
    """Skipping the update of a missing sample is the same recursion as predicting over
    the gap in one step: every run of a batch with its own gaps (random and a burst)
    equals the time-varying model on its measured samples (general kernels), to 1e-10."""
    monkeypatch.setattr(threeom, "FAST_PATHS", fast)
    z = _with_gaps(simulate(SEED, 0.5, 1.0, 120, x0=[20.0], n_runs=runs, rng=5), 0.25, 6)
    z = z.reshape(runs, 120, 1)
    z[0, 40:90] = np.nan  # a burst of 50
    z[-1, -5:] = np.nan  # trailing gaps: predictions only
    options = {**PAPER, "variant": variant, "return_trajectory": True}
    est = _quiet(estimate_threeom, SEED, z if runs > 1 else z[0], **options)
    theta = np.atleast_2d(est.theta)
    P_theta = est.theta_covariance.reshape(runs, 2, 2)
    loglik = np.atleast_1d(est.log_likelihood)
    for r in range(runs):
        model, measured = _compressed(z[r])
        alone = _quiet(estimate_threeom, model, measured, **options)
        assert _close(theta[r], alone.theta, 1e-10)
        assert _close(P_theta[r], alone.theta_covariance, 1e-10)
        assert _close(loglik[r], alone.log_likelihood, 1e-10)
        # the trajectory stands still over a gap and is the other's at the measured samples
        path = est.trajectory.theta.reshape(runs, 120, 2)[r]
        times = np.flatnonzero(~np.isnan(z[r, :, 0]))
        assert _close(path[times], alone.trajectory.theta, 1e-10)
        held = np.maximum.accumulate(np.where(~np.isnan(z[r, :, 0]), np.arange(120), 0))
        assert np.array_equal(path, path[held])
    if variant == "ekf":
        assert np.array_equal(theta, np.broadcast_to(theta[0], theta.shape))


# ---------------------------------------------------------------------------------------------
# Partly measured vectors: an unvectorised reference on the observed sub-vectors
# ---------------------------------------------------------------------------------------------


def _reference_threeom(model, z, Q0, R0, x0, P0, P_theta0, structure):
    """3-OM as documented (threeom.py), one run, on the observed entries of each sample:
    rows of H, block of R and blocks of dR_j for the measured entries; nothing for a
    missing sample but the time update."""
    param_Q, param_R = threeom._parametrisations(model, structure, "log")
    theta = np.concatenate([param_Q.initial(Q0), param_R.initial(R0)])
    k, kq, n = theta.size, param_Q.n_parameters, model.n_states
    x, Px, Pxt, Pt = np.array(x0, float), np.array(P0, float), np.zeros((n, k)), P_theta0.copy()
    M = np.zeros((k, n, n))
    for step in range(z.shape[0]):
        F, H, G, _, _ = model.at(step)
        R, dR = (a[0] for a in param_R.evaluate(theta[None, kq:]))
        o = ~np.isnan(z[step])
        if o.any():
            Ho, Ro, dRo = H[o], R[np.ix_(o, o)], dR[:, o][:, :, o]
            e = z[step, o] - Ho @ x
            S = Ho @ Px @ Ho.T + Ro
            Si = np.linalg.inv(S)
            K = Px @ Ho.T @ Si
            A = np.eye(n) - K @ Ho
            N = np.zeros((k, *Ro.shape))
            N += np.einsum("ij,jab->iab", Pt[:, kq:], dRo)
            Gi = np.array([Ho @ M[i] @ Ho.T + N[i] for i in range(k)])
            C = Pxt.T @ Ho.T
            Sie = Si @ e
            dtheta = C @ Sie + 0.5 * np.array(
                [Sie @ Gi[i] @ Sie - np.trace(Si @ Gi[i]) for i in range(k)]
            )
            fisher = C @ Si @ C.T + 0.5 * np.array(
                [[np.trace(Si @ Gi[i] @ Si @ Gi[j]) for j in range(k)] for i in range(k)]
            )
            Pxt = np.stack(
                [A @ (Pxt[:, i] + M[i] @ Ho.T @ Sie) - K @ N[i] @ Sie for i in range(k)], axis=1
            )
            M = np.array([A @ M[i] @ A.T + K @ N[i] @ K.T for i in range(k)])
            x, Px = x + K @ e, A @ Px @ A.T + K @ Ro @ K.T
            theta, Pt = theta + dtheta, Pt - fisher
            Pt = 0.5 * (Pt + Pt.T)
        Q, dQ = (a[0] for a in param_Q.evaluate(theta[None, :kq]))
        x, Px, Pxt = F @ x, F @ Px @ F.T + G @ Q @ G.T, F @ Pxt
        M = np.array([F @ M[i] @ F.T for i in range(k)])
        M += np.array([G @ np.einsum("j,jab->ab", Pt[i, :kq], dQ) @ G.T for i in range(k)])
    return theta, Pt


def test_partly_measured_vectors_equal_the_reference_on_the_observed_entries():
    """Three outputs with a full R: random entries, whole samples and one output for a
    stretch missing, different in each run of the batch. The batched kernels equal the
    unvectorised reference on the observed sub-vectors (theta and P_theta, 1e-10)."""
    model = LinearModel([[0.8, 0.3], [-0.2, 0.6]], [[1.0, 0.0], [0.5, 1.0], [0.2, -0.4]])
    Q, R = np.diag([0.3, 0.2]), np.array([[0.5, 0.2, 0.1], [0.2, 0.7, 0.0], [0.1, 0.0, 0.6]])
    z = simulate(model, Q, R, 70, n_runs=2, rng=7).copy()
    z[np.random.default_rng(8).random(z.shape) < 0.25] = np.nan
    z[0, 10:14] = np.nan
    z[1, 30:50, 2] = np.nan
    structure = NoiseStructure(Q="diagonal", R="full")
    x0, P0, Pt0 = np.array([0.5, -0.5]), np.eye(2), 0.05 * np.eye(8)
    options = {"x0": x0, "P0": P0, "P_theta0": Pt0, "structure": structure}
    est = _quiet(estimate_threeom, model, z, Q0=np.eye(2), R0=np.eye(3), **options)
    for r in range(2):
        theta, Pt = _reference_threeom(model, z[r], np.eye(2), np.eye(3), x0, P0, Pt0, structure)
        assert _close(est.theta[r], theta, 1e-10)
        assert _close(est.theta_covariance[r], Pt, 1e-10)


def _kalman_loglik(model, z, Q, R, x0, P0):
    """Exact Gaussian log-likelihood of the measured entries (reference)."""
    x, P, ll = x0.copy(), P0.copy(), 0.0
    for k in range(z.shape[0]):
        F, H, G, _, _ = model.at(k)
        o = ~np.isnan(z[k])
        if o.any():
            Ho, Ro = H[o], R[np.ix_(o, o)]
            S = Ho @ P @ Ho.T + Ro
            e = z[k, o] - Ho @ x
            ll -= 0.5 * (np.linalg.slogdet(S)[1] + e @ np.linalg.solve(S, e))
            ll -= 0.5 * o.sum() * np.log(2 * np.pi)
            K = P @ Ho.T @ np.linalg.inv(S)
            x, P = x + K @ e, (np.eye(len(x)) - K @ Ho) @ P
        x, P = F @ x, F @ P @ F.T + G @ Q @ G.T
    return ll


def test_frozen_score_is_the_gradient_of_the_likelihood_of_the_measured_entries():
    """theta frozen, P_theta = I: the summed increments with gaps (whole and partial) are
    the gradient of the exact likelihood of the measured entries (central differences)."""
    model = LinearModel([[0.8, 0.3], [-0.2, 0.6]], [[1.0, 0.0], [0.5, 1.0], [0.2, -0.4]])
    Q, R = np.diag([0.3, 0.2]), np.array([[0.5, 0.2, 0.1], [0.2, 0.7, 0.0], [0.1, 0.0, 0.6]])
    z = simulate(model, Q, R, 80, rng=1).copy()
    z[np.random.default_rng(0).random(z.shape) < 0.3] = np.nan
    z[10:15] = np.nan
    x0, P0 = np.array([0.5, -0.5]), np.eye(2)
    structure = NoiseStructure(Q="diagonal", R="full")
    loglik, score = threeom.frozen_score(
        model, z, Q, R, x0=x0, P0=P0, structure=structure, parametrisation="linear"
    )
    assert np.isclose(loglik, _kalman_loglik(model, z, Q, R, x0, P0), rtol=1e-12)

    def matrices(t):
        rows = [[t[2], t[3], t[4]], [t[3], t[5], t[6]], [t[4], t[6], t[7]]]
        return np.diag(t[:2]), np.array(rows)

    theta = np.array([0.3, 0.2, 0.5, 0.2, 0.1, 0.7, 0.0, 0.6])
    assert all(np.array_equal(a, b) for a, b in zip(matrices(theta), (Q, R), strict=True))
    h = 1e-6
    fd = np.array(
        [
            (
                _kalman_loglik(model, z, *matrices(theta + h * e), x0, P0)
                - _kalman_loglik(model, z, *matrices(theta - h * e), x0, P0)
            )
            / (2 * h)
            for e in np.eye(8)
        ]
    )
    assert np.allclose(score, fd, rtol=1e-6, atol=1e-7 * np.abs(fd).max())


# ---------------------------------------------------------------------------------------------
# Inputs: NaN, None, masked; errors; notes
# ---------------------------------------------------------------------------------------------


def test_nan_none_and_masked_entries_give_identical_results():
    """The same gaps written as NaN, None or numpy masked entries: the same estimate, bit
    for bit (a single log and a batch)."""
    z = _with_gaps(simulate(SEED, 0.5, 1.0, 150, x0=[20.0], n_runs=4, rng=9), 0.2, 10)
    for log in (z[0], z):
        missing = np.isnan(log)
        as_none = np.where(missing, None, log).tolist()
        masked = np.ma.masked_array(np.where(missing, 123.0, log), mask=missing)
        results = [_quiet(estimate_threeom, SEED, data, **PAPER) for data in (log, as_none, masked)]
        for other in results[1:]:
            for name in ("Q", "R", "theta", "theta_covariance", "log_likelihood", "entries"):
                assert np.array_equal(getattr(other, name), getattr(results[0], name)), name
            assert other.notes == results[0].notes


def test_the_caller_arrays_are_never_modified():
    """Neither on success nor when refused: the NaN log, a masked log (data and mask)."""
    z = _with_gaps(simulate(SEED, 0.5, 1.0, 100, x0=[20.0], rng=11), 0.3, 12)
    keep = z.copy()
    masked = np.ma.masked_invalid(z.copy())
    keep_data, keep_mask = masked.data.copy(), masked.mask.copy()
    _quiet(estimate_threeom, SEED, z, **PAPER)
    _quiet(estimate_threeom, SEED, masked, **PAPER)
    assert np.array_equal(z, keep, equal_nan=True)
    assert np.array_equal(masked.data, keep_data, equal_nan=True)
    assert np.array_equal(masked.mask, keep_mask)
    empty = np.full((100, 1), np.nan)
    with pytest.raises(DataError):
        estimate_threeom(SEED, empty, **PAPER)
    assert np.isnan(empty).all()
    infinite = z.copy()
    infinite[5] = np.inf
    keep_inf = infinite.copy()
    with pytest.raises(DataError, match="infinite"):
        estimate_threeom(SEED, infinite, **PAPER)
    assert np.array_equal(infinite, keep_inf, equal_nan=True)


def test_nothing_or_too_little_measured_is_refused():
    z = simulate(SEED, 0.5, 1.0, 50, x0=[20.0], n_runs=3, rng=13)
    with pytest.raises(DataError, match=r"measurements are all missing.*0 of 50 samples observed"):
        estimate_threeom(SEED, np.full((50, 1), np.nan), **PAPER)
    batch = z.copy()
    batch[1] = np.nan
    with pytest.raises(DataError, match=r"all missing.* in run 1: 0 of 50 .*drop that run"):
        estimate_threeom(SEED, batch, **PAPER)
    one = np.full((50, 1), np.nan)
    one[7] = 20.0
    with pytest.raises(DataError, match=r"measurements have 1 observed value\(s\) in 1 of 50"):
        estimate_threeom(SEED, one, **PAPER)
    batch = z.copy()
    batch[2, 1:] = np.nan
    with pytest.raises(DataError, match=r"in run 2 have 1 observed value.*for 2 parameters"):
        estimate(SEED, batch, method="ekf", **PAPER)
    with pytest.raises(DataError, match="infinite"):
        estimate_threeom(SEED, np.where(np.arange(50)[:, None] == 3, -np.inf, z[0]), **PAPER)


def test_a_dead_sensor_with_gaps_is_refused():
    """An output whose measured values never change, gaps or not."""
    model = LinearModel([[0.9]], [[1.0], [1.0]])
    z = simulate(model, 0.5, np.eye(2), 60, x0=[20.0], rng=14).copy()
    z[:, 1] = 3.0
    z[::4, 1] = np.nan
    with pytest.raises(DataError, match=r"output 1 of measurements is constant \(3\) over all"):
        estimate_threeom(model, z, Q0=1.0, R0=np.eye(2), x0=[20.0])


def test_notes_count_the_measured_samples():
    """n_samples stays the length of the log; the notes say how much of it was measured."""
    z = simulate(SEED, 0.5, 1.0, 50, x0=[20.0], n_runs=2, rng=15).copy()
    assert not any("missing" in n for n in _quiet(estimate_threeom, SEED, z, **PAPER).notes)
    z[0, [3, 9, 20]] = np.nan
    z[1, 30:40] = np.nan
    one = _quiet(estimate_threeom, SEED, z[0], **PAPER)
    assert one.n_samples == 50
    assert one.notes[-1].startswith("missing measurements: 47 of 50 samples observed;")
    both = _quiet(estimate_threeom, SEED, z, **PAPER)
    assert "40 to 47 of 50 samples observed per run" in both.notes[-1]
    assert "missing measurements" in both.summary()
    model = LinearModel([[0.9]], [[1.0], [1.0]])
    two = simulate(model, 0.5, np.eye(2), 50, x0=[20.0], rng=16).copy()
    two[np.arange(50) % 10 != 0, 1] = np.nan
    two[7] = np.nan
    est = _quiet(estimate_threeom, model, two, Q0=1.0, R0=np.eye(2), x0=[20.0])
    assert "49 of 50 samples observed (54 of 100 values; 44 partly observed)" in est.notes[-1]


def test_the_plain_ekf_runs_through_gaps_and_still_learns_nothing():
    """Whole and partial gaps, fast path and kernels: no NaN anywhere, and theta and
    P_theta stay at their start bit for bit (P_xtheta stays 0), as documented."""
    z = _with_gaps(simulate(SEED, 0.5, 1.0, 401, x0=[20.0], n_runs=30, rng=17), 0.3, 18)
    z[:, 100:150] = np.nan
    model = LinearModel([[0.9]], [[1.0], [1.0]])
    two = simulate(model, 0.5, np.diag([1.0, 0.25]), 401, x0=[20.0], n_runs=5, rng=19).copy()
    two[:, np.arange(401) % 10 != 0, 1] = np.nan
    cases = ((SEED, z, PAPER), (model, two, {**PAPER, "R0": np.diag([0.5, 0.5])}))
    for m, data, options in cases:
        with pytest.warns(ShortLogWarning, match="taught nothing"):
            est = estimate(m, data, method="ekf", **options)
        param_Q, param_R = threeom._parametrisations(m, None, "log")
        R0 = np.atleast_2d(options["R0"])
        start = np.concatenate([param_Q.initial(np.atleast_2d(options["Q0"])), param_R.initial(R0)])
        assert np.array_equal(est.theta, np.broadcast_to(start, est.theta.shape))
        assert np.array_equal(
            est.theta_covariance, np.broadcast_to(np.eye(start.size), est.theta_covariance.shape)
        )
        for name in ("Q", "R", "log_likelihood", "innovation_covariance", "parameter_covariance"):
            assert np.isfinite(getattr(est, name)).all(), name
        assert not est.diverged.any()


def test_time_varying_models_and_linear_coordinates_take_gaps():
    """The general kernels with a time-varying model, and the linear safeguard, on a log
    with whole and partial gaps: finite estimates near the truth of a long log."""
    n = 800
    model = LinearModel.from_callables(
        lambda k: [[0.9, 0.1], [0.0, 0.5 + 0.3 * np.sin(2 * np.pi * k / 500)]],
        lambda k: [[1.0, 0.5 * np.cos(2 * np.pi * k / 300)], [0.0, 1.0]],
        n,
    )
    Q, R = np.diag([0.2, 0.4]), np.diag([0.5, 0.3])
    z = _with_gaps(simulate(model, Q, R, n, n_runs=4, rng=20), 0.1, 21)
    z[:, 200:260, 1] = np.nan
    structure = NoiseStructure(Q="diagonal", R="diagonal")
    for parametrisation in ("log", "linear"):
        est = _quiet(
            estimate_threeom,
            model,
            z,
            Q0=np.eye(2),
            R0=np.eye(2),
            structure=structure,
            parametrisation=parametrisation,
            P_theta0=0.1 * np.eye(4),
        )
        assert not est.diverged.any()
        truth = np.array([0.2, 0.4, 0.5, 0.3])
        assert np.all(np.abs(est.entries.mean(axis=0) - truth) < 0.15)


def test_the_divergence_hint_reads_only_the_measured_entries():
    """The far-off-start hint of a diverged single log: nothing when the first sample is
    missing, its measured entries when it is partly measured."""
    model = LinearModel([[0.9]], [[1.0], [1.0]])
    z = simulate(model, 0.5, np.eye(2), 20, x0=[20.0], rng=22).copy()
    z[0] = [np.nan, 1e4]
    problem, state = _problem(model, z, Q0=1.0, R0=np.eye(2))
    hint = threeom._prior_advice(problem, state.x[0], np.eye(1), np.eye(2))
    assert "standard deviations from the prior" in hint
    z[0, 1] = np.nan
    problem, state = _problem(model, z, Q0=1.0, R0=np.eye(2))
    assert threeom._prior_advice(problem, state.x[0], np.eye(1), np.eye(2)) == ""
