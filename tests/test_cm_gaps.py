"""The correlation method on logs with missing samples and on time-varying models.

Checked against the dense reference of ``tests/gap_reference.py`` (the expected lag sums
of the gapped filter, by unrolling it), against the gap-free design, and by seeded
Monte Carlo with tolerances from the standard errors.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import filterpy_noisecov.estimators._design_tv as design_tv
from filterpy_noisecov import (
    LinearModel,
    NoiseStructure,
    estimate,
    estimate_cm,
    innovations,
    simulate,
)
from filterpy_noisecov._autocovariance import AutocovarianceMap
from filterpy_noisecov._innovations import ObservedPattern, _stepped, gapped_innovations
from filterpy_noisecov.estimators import cm as cm_module
from filterpy_noisecov.exceptions import DataError, IdentifiabilityError

from . import gap_reference as ref

FOUR = LinearModel(
    [[0.9, 0.1, 0, 0], [0, 0.8, 0.1, 0], [0, 0, 0.7, 0.2], [0, 0, -0.1, 0.6]],
    [[1.0, 0, 0, 0], [0, 0, 1.0, 0]],
)
FOUR_GAIN = np.full((4, 2), 0.1)
TWO = LinearModel([[0.8, 0.2], [-0.1, 0.7]], [[1.0, 0.0], [0.3, 1.0]], G=[[1.0], [0.5]])
TWO_GAIN = np.array([[0.3, 0.1], [0.0, 0.2]])


def _bases(g: int, p: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric bases of a full Q (g x g) and a full R (p x p)."""

    def basis(size: int) -> np.ndarray:
        out = []
        for i in range(size):
            for j in range(i, size):
                b = np.zeros((size, size))
                b[i, j] = b[j, i] = 1.0
                out.append(b)
        return np.array(out)

    return basis(g), basis(p)


def _reference_columns(model, gain, mask, Qb, Rb, n_lags, burn_in):
    """The reference's sums of each basis matrix from a zero start (the convention of the
    time-varying design: the burn-in drops the unknown start's transient)."""
    cols = []
    for Qc, Rc in [(q, np.zeros_like(Rb[0])) for q in Qb] + [(np.zeros_like(Qb[0]), r) for r in Rb]:
        P0 = np.zeros((model.n_states, model.n_states))
        sums, _ = ref.masked_lag_sums(
            model, Qc, Rc, P0=P0, filter_gain=gain, mask=mask, n_lags=n_lags, burn_in=burn_in
        )
        cols.append(sums)
    return np.array(cols)


def _patterns(n_samples: int, p: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    rows = rng.random((n_samples, 1)) > 0.2
    burst = np.ones((n_samples, p), bool)
    burst[30:45] = False
    slow = np.ones((n_samples, p), bool)
    slow[:, -1] = np.arange(n_samples) % 3 == 0
    return {
        "rows": np.repeat(rows, p, axis=1),
        "entries": rng.random((n_samples, p)) > 0.25,
        "burst": burst,
        "multirate": slow,
        "none": np.ones((n_samples, p), bool),
    }


@pytest.mark.parametrize("kronecker", [True, False], ids=["blocked", "stepped"])
@pytest.mark.parametrize("kind", ["rows", "entries", "burst", "multirate", "none"])
def test_expected_lag_sums_equal_the_dense_reference(kind, kronecker, monkeypatch):
    if not kronecker:
        monkeypatch.setattr(design_tv, "KRONECKER_MAX_STATES", 0)
    rng = np.random.default_rng(7)
    mask = _patterns(90, 2, rng)[kind]
    Qb, Rb = _bases(1, 2)
    got = design_tv.expected_lag_sums(TWO, TWO_GAIN, mask, Qb, Rb, 3, 5)
    want = _reference_columns(TWO, TWO_GAIN, mask, Qb, Rb, 3, 5)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())


def test_expected_lag_sums_of_a_batch_equal_each_run():
    rng = np.random.default_rng(8)
    pats = _patterns(120, 2, rng)
    masks = np.stack([pats["rows"], pats["entries"], pats["none"]])
    Qb, Rb = _bases(1, 2)
    batch = design_tv.expected_lag_sums(TWO, TWO_GAIN, masks, Qb, Rb, 3, 4)
    for r in range(3):
        one = design_tv.expected_lag_sums(TWO, TWO_GAIN, masks[r], Qb, Rb, 3, 4)
        np.testing.assert_allclose(batch[r], one, rtol=1e-12, atol=1e-12)


def test_time_varying_model_and_gains_equal_the_dense_reference():
    rng = np.random.default_rng(9)
    N = 70
    F = 0.8 * np.eye(2) + 0.1 * rng.standard_normal((N, 2, 2))
    H = np.array([[1.0, 0.0], [0.0, 1.0]]) + 0.2 * rng.standard_normal((N, 2, 2))
    model = LinearModel(F, H)
    gains = 0.2 + 0.05 * rng.standard_normal((N, 2, 2))
    mask = rng.random((N, 2)) > 0.2
    Qb, Rb = _bases(2, 2)
    got = design_tv.expected_lag_sums(model, gains, mask, Qb, Rb, 3, 3)
    want = _reference_columns(model, gains, mask, Qb, Rb, 3, 3)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())


@pytest.mark.parametrize("kronecker", [True, False], ids=["blocked", "stepped"])
def test_gap_free_time_varying_design_tends_to_the_stationary_one(kronecker, monkeypatch):
    """With no gap the recursion settles at the steady state: per pair, the gap-free design
    up to the start's transient, which decays like ||Fbar^k||^2 (summed: ~1 / N)."""
    if not kronecker:
        monkeypatch.setattr(design_tv, "KRONECKER_MAX_STATES", 0)
    Qb, Rb = _bases(4, 2)
    lags, burn = 3, 10
    C_q, C_r = AutocovarianceMap(FOUR, FOUR_GAIN, lags)(Qb, Rb)
    stationary = np.concatenate([C_q, C_r])
    gaps = []
    for N in (400, 4000):
        ones = np.ones((N, 2), bool)
        sums = design_tv.expected_lag_sums(FOUR, FOUR_GAIN, ones, Qb, Rb, lags, burn)
        counts = (N - burn - np.arange(lags))[None, :, None, None]
        gaps.append(np.abs(sums / counts - stationary).max() / np.abs(stationary).max())
    assert gaps[0] < 1e-2
    assert gaps[1] < 0.11 * gaps[0]  # the transient's share falls like 1 / N


@pytest.mark.parametrize("kind", ["rows", "entries", "burst", "multirate"])
def test_gapped_filter_by_superposition_equals_the_recursion(kind):
    rng = np.random.default_rng(10)
    model = LinearModel(FOUR.F, FOUR.H, B=np.ones((4, 1)), D=[[0.5], [0.0]])
    z = rng.standard_normal((2, 300, 2))
    u = rng.standard_normal((2, 300, 1))
    mask = _patterns(300, 2, rng)[kind]
    z[:, ~mask] = np.nan
    z[1, 100:110] = np.nan
    pattern = ObservedPattern.of(z)
    x0 = rng.standard_normal((2, 4))
    fast = gapped_innovations(model, pattern, FOUR_GAIN, u, x0)
    slow = _stepped(model, pattern, FOUR_GAIN, u, x0)
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-11)
    assert np.all(fast[np.isnan(z)] == 0.0)


def test_the_filter_of_the_reference_gives_the_same_innovations():
    rng = np.random.default_rng(11)
    z = rng.standard_normal((200, 2))
    mask = _patterns(200, 2, rng)["entries"]
    zz = np.where(mask, z, np.nan)
    mine = gapped_innovations(
        TWO, ObservedPattern.of(zz), TWO_GAIN, np.zeros((200, 0)), np.zeros(2)
    )
    theirs = ref.run_masked_filter(TWO, z, filter_gain=TWO_GAIN, mask=mask)
    np.testing.assert_allclose(mine[mask], theirs[mask], atol=1e-12)


def test_gap_free_logs_keep_the_gap_free_path(monkeypatch):
    """No NaN: the estimate never touches the gapped pass (so it is today's, bit for bit)."""

    def refuse(*args, **kwargs):
        raise AssertionError("the gapped pass ran on a gap-free log")

    monkeypatch.setattr(cm_module.GappedPass, "of", classmethod(refuse))
    z = simulate(FOUR, np.diag([0.1, 0.2, 0.3, 0.4]), np.eye(2), 100_000, rng=1)
    estimate_cm(FOUR, z, filter_gain=FOUR_GAIN, structure=NoiseStructure(Q="diagonal"))


def _monte_carlo(model, Q, R, gain, mask_of, n_runs, n_samples, rng, structure=None):
    """Batched CM estimates on logs with the given missing patterns; (theta, se)."""
    z = simulate(model, Q, R, n_samples, n_runs=n_runs, rng=rng)
    z = np.where(mask_of(np.random.default_rng(rng + 1), z.shape), z, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # short logs: a few warn; the statistics are the test
        est = estimate_cm(model, z, filter_gain=gain, constraint="none", structure=structure)
    return np.asarray(est.theta), np.asarray(est.standard_errors)


def _assert_unbiased_with_honest_errors(theta, se, truth):
    runs = theta.shape[0]
    spread = theta.std(axis=0, ddof=1)
    z_scores = (theta.mean(axis=0) - truth) / (spread / np.sqrt(runs))
    assert np.all(np.abs(z_scores) < 4), z_scores
    ratio = np.nanmean(se, axis=0) / spread
    assert np.all(np.abs(ratio - 1) < 0.25), ratio


SCALAR = LinearModel([[0.9]], [[1.0]])


@pytest.mark.parametrize(
    "name",
    ["missing 10 %", "missing 30 %", "bursts of 50"],
)
def test_scalar_monte_carlo(name):
    def mask_of(rng, shape):
        if name == "missing 10 %":
            return rng.random(shape) > 0.1
        if name == "missing 30 %":
            return rng.random(shape) > 0.3
        mask = np.ones(shape, bool)
        starts = rng.integers(100, shape[1] - 50, size=(shape[0], 3))
        for r in range(shape[0]):
            for s in starts[r]:
                mask[r, s : s + 50] = False
        return mask

    theta, se = _monte_carlo(SCALAR, 0.5, 1.0, [[0.2]], mask_of, 300, 2000, 21)
    _assert_unbiased_with_honest_errors(theta, se, np.array([0.5, 1.0]))


def test_multirate_two_sensor_monte_carlo():
    """Sensor 2 reports every 10th step, sensor 1 drops 10 % of its samples."""
    Q, R = np.array([[0.4]]), np.array([[0.5, 0.1], [0.1, 0.8]])

    def mask_of(rng, shape):
        mask = np.ones(shape, bool)
        mask[..., 0] = rng.random(shape[:-1]) > 0.1
        mask[..., 1] = np.arange(shape[1]) % 10 == 0
        return mask

    theta, se = _monte_carlo(TWO, Q, R, TWO_GAIN, mask_of, 300, 3000, 31)
    _assert_unbiased_with_honest_errors(theta, se, np.array([0.4, 0.5, 0.1, 0.8]))


def _time_varying_model(N: int) -> LinearModel:
    """F[0,0] and H[0,1] change periodically over the log."""
    k = np.arange(N)
    F = np.empty((N, 2, 2))
    F[:] = [[0.8, 0.2], [-0.1, 0.7]]
    F[:, 0, 0] = 0.7 + 0.2 * np.sin(2 * np.pi * k / 300)
    H = np.empty((N, 1, 2))
    H[:, 0, 0] = 1.0
    H[:, 0, 1] = 0.5 + 0.5 * np.cos(2 * np.pi * k / 200)
    return LinearModel(F, H, G=[[1.0], [0.3]])


def test_time_varying_model_monte_carlo():
    """A model whose F and H change over time (no gaps): CM is unbiased with honest errors,
    and agrees with 3-OM on the same runs within their combined standard errors."""
    model = _time_varying_model(1500)
    z = simulate(model, 0.5, 1.0, 1500, n_runs=300, rng=41)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate_cm(model, z, Q0=1.0, R0=1.0, constraint="none")
        three = estimate(model, z, method="threeom", Q0=1.0, R0=1.0)
    theta, se = np.asarray(est.theta), np.asarray(est.standard_errors)
    _assert_unbiased_with_honest_errors(theta, se, np.array([0.5, 1.0]))
    # Run by run the two differ by less than their combined standard error allows (the
    # difference of two estimates from the same data has at most that spread). 3-OM's
    # mean is not tested here: a recursive approximation, it is off by ~3 % on 1500 samples.
    diff = theta - np.asarray(three.entries)  # linear coordinates (3-OM's theta are logs)
    combined = np.sqrt(se**2 + np.asarray(three.standard_errors) ** 2)
    assert np.all(np.mean(np.abs(diff) < 2 * combined, axis=0) > 0.95)


def test_sensors_never_observed_together_cannot_give_their_cross_covariance():
    """Alternating sensors: the same-time covariance R[0,1] is invisible to every lag."""
    z = simulate(TWO, 0.4, [[0.5, 0.1], [0.1, 0.8]], 4000, rng=3)
    z[0::2, 1] = np.nan
    z[1::2, 0] = np.nan
    with pytest.raises(IdentifiabilityError, match=r"R\[0,1\]|R\[1,0\]"):
        estimate_cm(TWO, z, filter_gain=TWO_GAIN)
    est = estimate_cm(TWO, z, filter_gain=TWO_GAIN, structure=NoiseStructure(R="diagonal"))
    assert np.all(np.isfinite(est.standard_errors))


def test_bad_missing_data_gets_clear_errors():
    z = simulate(TWO, 0.4, np.eye(2), 500, rng=4)
    never = z.copy()
    never[:, 1] = np.nan
    with pytest.raises(DataError, match="output 1 of measurements has 0 observed samples"):
        estimate_cm(TWO, never, filter_gain=TWO_GAIN)
    with pytest.raises(DataError, match="no observed value"):
        estimate_cm(TWO, np.full_like(z, np.nan), filter_gain=TWO_GAIN)
    infinite = z.copy()
    infinite[3, 0] = np.inf
    with pytest.raises(DataError, match="infinite"):
        estimate_cm(TWO, infinite, filter_gain=TWO_GAIN)


def test_the_callers_log_is_not_modified():
    z = simulate(TWO, 0.4, np.eye(2), 800, rng=5)
    z[::7, 0] = np.nan
    before = z.copy()
    estimate_cm(TWO, z, filter_gain=TWO_GAIN)
    np.testing.assert_array_equal(z, before)


def test_masked_arrays_and_nan_give_the_same_estimate():
    z = simulate(TWO, 0.4, np.eye(2), 1500, rng=6)
    mask = np.zeros(z.shape, bool)
    mask[::5, 1] = True
    with_nan = np.where(mask, np.nan, z)
    a = estimate_cm(TWO, with_nan, filter_gain=TWO_GAIN)
    b = estimate_cm(TWO, np.ma.masked_array(z, mask), filter_gain=TWO_GAIN)
    np.testing.assert_array_equal(a.theta, b.theta)


def test_tune_from_innovations_of_a_filterpy_filter_that_skipped_updates():
    """A Saver of a fixed-gain filterpy filter run with update(None) on 10 % of the steps:
    the skipped steps' y = 0 are no innovations; the tuned Q, R equal CM on the
    measurements with the same gaps, and are within 4 standard errors of the truth."""
    from filterpy.common import Saver
    from filterpy.kalman import KalmanFilter

    from filterpy_noisecov import tune_from_innovations

    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 20_000, rng=12)
    skip = np.random.default_rng(13).random(20_000) < 0.1
    kf = KalmanFilter(dim_x=1, dim_z=1)
    kf.F, kf.H, kf.K = np.array([[0.9]]), np.array([[1.0]]), np.array([[0.3]])
    saver = Saver(kf)
    for k in range(z.shape[0]):
        kf.update_steadystate(None if skip[k] else z[k])
        saver.save()
        kf.predict_steadystate()
    _, report = tune_from_innovations(kf, saver)
    gapped = np.where(skip[:, None], np.nan, z)
    direct = estimate_cm(model, gapped, filter_gain=[[0.3]], burn_in=0, n_lags=2)
    est = report.estimate
    np.testing.assert_allclose(est.theta, direct.theta, rtol=1e-9)
    assert np.all(np.abs(np.asarray(est.theta) - [0.5, 1.0]) < 4 * np.asarray(est.standard_errors))


def test_default_lags_reach_a_slow_sensors_own_autocovariance():
    from filterpy_noisecov.estimators._cm_gaps import pattern_lags

    every_step = np.ones((1000, 2), bool)
    assert pattern_lags(3, every_step) == 3
    slow = every_step.copy()
    slow[:, 1] = np.arange(1000) % 10 == 0  # pairs with itself only at lags 10, 20, ...
    assert pattern_lags(3, slow) == 11
    z = simulate(TWO, 0.4, [[0.5, 0.1], [0.1, 0.8]], 20_000, rng=14)
    z[~np.tile(slow, (20, 1))] = np.nan
    assert estimate_cm(TWO, z, filter_gain=TWO_GAIN).n_lags == 11


def _slow_precise_fix(n_samples: int, rng: int):
    """A 2-D tracker: a position sensor with dropouts and a 40x more precise fix that
    reports every 10th step (the case where the gap-free gain diverges through the gaps)."""
    dt = 0.1
    F = np.kron(np.eye(2), [[1.0, dt], [0.0, 1.0]])
    H = np.vstack([np.eye(4)[[0, 2]]] * 2)
    model = LinearModel(F, H, G=np.kron(np.eye(2), [[dt**2 / 2], [dt]]))
    z = simulate(model, 0.5 * np.eye(2), np.diag([2.0, 2.0, 0.05, 0.05]), n_samples, rng=rng)
    z[300:360, :2] = np.nan
    z[np.arange(n_samples) % 10 != 0, 2:] = np.nan
    return model, z


def test_a_gain_unstable_on_the_gap_pattern_is_refused_clearly():
    from filterpy_noisecov import steady_state_gain
    from filterpy_noisecov.exceptions import UnstableFilterError

    model, z = _slow_precise_fix(2000, 15)
    gain = steady_state_gain(model, 5 * np.eye(2), np.diag([2, 2, 5e-4, 5e-4])).filter_gain
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(UnstableFilterError, match=r"not stable on this gap pattern.*'mle'"):
            estimate_cm(model, z, filter_gain=gain, structure=NoiseStructure(R="diagonal"))
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)]


def test_guesses_give_a_gain_per_reporting_share():
    """The same guesses: the gain of R0 scaled by how often each output reports is stable
    through the gaps, where the gap-free gain of the same R0 is not."""
    from filterpy_noisecov import steady_state_gain
    from filterpy_noisecov.exceptions import UnstableFilterError

    model, z = _slow_precise_fix(3000, 16)
    Q0, R0 = 5 * np.eye(2), np.diag([2, 2, 5e-4, 5e-4])
    structure = NoiseStructure(R="diagonal")
    with pytest.raises(UnstableFilterError):
        gain = steady_state_gain(model, Q0, R0).filter_gain
        estimate_cm(model, z, filter_gain=gain, structure=structure)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a short log for the fix: the point is stability
        est = estimate_cm(model, z, Q0=Q0, R0=R0, structure=structure)
    assert "reporting share" in est.variant
    assert np.all(np.isfinite(est.R)) and np.all(np.isfinite(est.standard_errors))


def test_known_inputs_with_gaps():
    """Inputs arrive as a read-only view: the gapped filter must not write into it."""
    model = LinearModel([[0.9]], [[1.0]], B=[[1.0]])
    u = np.ones((40_000, 1))
    z = simulate(model, 1.0, 1.0, 40_000, inputs=u, rng=0)
    z[::10] = np.nan
    est = estimate_cm(model, z, inputs=u, filter_gain=[[0.3]])
    assert np.all(np.abs(np.asarray(est.theta) - [1.0, 1.0]) < 4 * np.asarray(est.standard_errors))
    e = innovations(model, z, filter_gain=[[0.3]], inputs=u)
    assert np.isnan(e[::10]).all() and np.isfinite(e[1::10]).all()


def test_a_sensor_that_comes_online_late():
    """A leading gap: the default burn-in counts from the first observation (the start-up
    transient decays only while the filter corrects)."""
    cv = LinearModel([[1.0, 1.0], [0.0, 1.0]], [[1.0, 0.0]], G=[[0.5], [1.0]])
    z = simulate(cv, 0.01, 1.0, 3000, n_runs=200, x0=[100.0, 1.0], rng=0)
    z[:, :20] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate_cm(cv, z, Q0=0.01, R0=1.0, constraint="none")
    assert est.burn_in > 20
    theta = np.asarray(est.theta)
    z_scores = (theta.mean(axis=0) - [0.01, 1.0]) / (theta.std(axis=0) / np.sqrt(200))
    assert np.all(np.abs(z_scores) < 4), z_scores


def test_data_bunched_in_time_get_no_collapsed_standard_errors():
    """Batches hold equal numbers of observations, and too few observed batches give no
    standard errors (NaN) rather than tiny ones."""
    z = simulate(TWO, 1.0, np.diag([1.0, 0.5]), 4000, n_runs=100, rng=7)
    z[:, :3000] = np.nan  # only the last 1000 samples observed
    z[:, 3000:3500, 1] = np.nan  # and the second output only in the last 500
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = estimate_cm(
            TWO,
            z,
            Q0=1.0,
            R0=np.diag([1.0, 0.5]),
            constraint="none",
            structure=NoiseStructure(R="diagonal"),
        )
    theta, se = np.asarray(est.theta), np.asarray(est.standard_errors)
    ratio = np.nanmean(se, axis=0) / theta.std(axis=0, ddof=1)
    assert np.all(np.abs(ratio - 1) < 0.3), ratio
    z[:, :3990] = np.nan  # 10 samples: no batch means
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        short = estimate_cm(TWO, z[:2], filter_gain=TWO_GAIN, n_lags=2, burn_in=0)
    assert np.all(np.isnan(short.standard_errors))
    assert any("too short for batch-means standard errors" in n for n in short.notes)


def test_identifiability_with_gaps_does_not_depend_on_units():
    g = 1e-5
    model = LinearModel([[0.9]], [[1.0]], G=[[g]])
    z = simulate(model, 1 / g**2, 1.0, 20_000, rng=0)
    z[::10] = np.nan
    est = estimate_cm(model, z, Q0=1 / g**2, R0=1.0)
    assert abs(float(est.Q[0, 0]) * g * g - 1.0) < 4 * float(est.standard_errors[0]) * g * g


def test_time_varying_model_checks():
    from filterpy_noisecov.exceptions import UnstableFilterError

    N = 500
    model = LinearModel(np.full((N - 1, 1, 1), 0.9), [[1.0]])
    z = np.random.default_rng(0).standard_normal((N, 1))
    with pytest.raises(DataError, match="the time-varying model has 499 steps but"):
        estimate_cm(model, z, Q0=1.0, R0=1.0)
    unstable = LinearModel(np.full((N, 1, 1), 1.1), [[1.0]])
    with pytest.raises(UnstableFilterError, match="first step's F - F L H unstable"):
        estimate_cm(unstable, z, filter_gain=0.0)


def test_sample_autocovariance_of_no_observed_innovation():
    from filterpy_noisecov import sample_autocovariance

    with pytest.raises(DataError, match="innovations has no observed value"):
        sample_autocovariance(np.full((20, 1), np.nan), 2)


def test_batched_lag_sums_add_up_to_the_whole_log_whatever_the_batches():
    from filterpy_noisecov._autocovariance import masked_lag_sums

    rng = np.random.default_rng(21)
    e = rng.standard_normal((2, 3000, 2))
    observed = np.ones(e.shape, bool)
    observed[:, :2500, 1] = False  # the second output bunched at the end: balanced batches
    observed[:, :3, 0] = False
    e = np.where(observed, e, 0.0)
    one = masked_lag_sums(e, observed, 3, 5, 1)
    many = masked_lag_sums(e, observed, 3, 5, 20)
    np.testing.assert_allclose(many.sums, one.sums, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(many.counts, one.counts)
