"""Innovation diagnostics on logs with missing values.

Whiteness uses the observed pairs only (counts per lag and per entry pair), the NIS the
observed scalars only, and the tuning diagnostics of a log with gaps run the exact
time-varying Kalman filter of the given Q, R (predict-only through a missing step, an
update with the observed entries of a partial one) and test its standardised
innovations. Without a missing value everything is what it was.
"""

import numpy as np
import pytest
import scipy.stats
from filterpy.kalman import KalmanFilter

from filterpy_noisecov import LinearModel, diagnostics, simulate, steady_state_gain
from filterpy_noisecov._arguments import closed_loop_matrix
from filterpy_noisecov._autocovariance import lagged_products
from filterpy_noisecov._gain import burn_in_for
from filterpy_noisecov._innovations import filtered_innovations
from filterpy_noisecov._tuning import TEST_LEVEL, _nis_upper, diagnose, standardised_innovations
from filterpy_noisecov.diagnostics import _whiteness_with_gaps, whiteness
from filterpy_noisecov.exceptions import DataError

MIX = np.array([[1.0, 0.0], [0.6, 0.8]])  # e = w @ MIX: covariance MIX^T MIX
S_MIX = MIX.T @ MIX
TWO = LinearModel([[0.95, 0.1], [0.0, 0.8]], [[1.0, 0.0], [0.3, 1.0]])
Q_TWO = np.array([[0.2, 0.05], [0.05, 0.3]])
R_TWO = np.array([[0.5, 0.1], [0.1, 0.4]])


def todays_whiteness(e, S=None, n_lags=None, burn_in=0):
    """The gap-free computation as it was before gaps were supported (the reference)."""
    e = np.asarray(e, dtype=np.float64)[burn_in:]
    n, p = e.shape
    lags = min(20, n // 10) if n_lags is None else n_lags
    C = lagged_products(e, lags + 1)
    C0_inv = np.linalg.inv(C[0])
    scale = np.sqrt(np.diag(C[0]))
    rho = C[1:] / np.outer(scale, scale)
    band = 1.96 / np.sqrt(n)
    terms = np.einsum("jba,bc,jcd,da->j", C[1:], C0_inv, C[1:], C0_inv)
    stat = float(n**2 * np.sum(terms / (n - np.arange(1, lags + 1))))
    out = {
        "n_samples": n,
        "autocorrelation": rho,
        "band": float(band),
        "fraction_outside": float(np.mean(np.abs(rho) > band)),
        "portmanteau": stat,
        "dof": p * p * lags,
        "p_value": float(scipy.stats.chi2.sf(stat, p * p * lags)),
        "nis_mean": None,
        "nis_interval": None,
    }
    if S is not None:
        out["nis_mean"] = float(np.einsum("ka,ab,kb->k", e, np.linalg.inv(S), e).mean())
        lo, hi = scipy.stats.chi2.ppf([0.025, 0.975], n * p) / n
        out["nis_interval"] = (float(lo), float(hi))
    return out


@pytest.mark.parametrize("p", [1, 2])
def test_without_gaps_the_report_is_todays_bit_for_bit(p):
    e = np.random.default_rng(p).standard_normal((700, p)) @ MIX[:p, :p]
    for kwargs in ({}, {"n_lags": 7, "burn_in": 30}):
        S = S_MIX[:p, :p]
        report = whiteness(e, S, **kwargs)
        expected = todays_whiteness(e, S, **kwargs)
        for name, value in expected.items():
            got = getattr(report, name)
            if isinstance(value, np.ndarray):
                assert np.array_equal(got, value), name
            else:
                assert got == value, name
        n, lags = report.n_samples, report.dof // (p * p)
        assert report.n_observed == n and report.n_observed_values == n * p
        assert not report.has_gaps and "observed" not in report.summary()
        np.testing.assert_array_equal(report.pair_counts[:, 0, 0], n - np.arange(lags + 1))
    gain = steady_state_gain(TWO, Q_TWO, R_TWO)
    z = simulate(TWO, Q_TWO, R_TWO, 600, rng=3)
    e2 = filtered_innovations(TWO, z, gain.filter_gain, np.zeros((600, 0)), np.zeros(2))
    burn = burn_in_for(closed_loop_matrix(TWO, gain.filter_gain), 600)
    direct = whiteness(e2, gain.innovation_covariance, burn_in=burn)
    report = diagnose(TWO, z, gain, inputs=None, x0=None)
    assert report.portmanteau == direct.portmanteau and report.nis_mean == direct.nis_mean


def with_gaps(e, fraction, rng):
    e = e.copy()
    e[rng.random(e.shape) < fraction] = np.nan
    return e


@pytest.mark.parametrize("p", [1, 2])
def test_white_noise_with_gaps_passes_at_the_level_of_the_test(p):
    """300 seeded white logs, 20 % of the entries missing: the 5 % tests reject about 5 % of
    them (4 binomial standard deviations), and about 5 % of the autocorrelations fall
    outside their own bands."""
    rng = np.random.default_rng(10 + p)
    reps, n = 300, 600
    rejected = inconsistent = 0
    outside = []
    for _ in range(reps):
        e = with_gaps(rng.standard_normal((n, p)) @ MIX[:p, :p], 0.2, rng)
        report = whiteness(e, MIX[:p, :p].T @ MIX[:p, :p], n_lags=10)
        assert report.has_gaps and report.dof == 10 * p * p
        rejected += not report.white
        inconsistent += not report.nis_consistent
        outside.append(report.fraction_outside)
    spread = 4 * np.sqrt(0.05 * 0.95 / reps)
    assert abs(rejected / reps - 0.05) < spread
    assert abs(inconsistent / reps - 0.05) < spread
    assert abs(np.mean(outside) - 0.05) < 4 * np.sqrt(0.05 * 0.95 / (reps * 10 * p * p))


def test_a_coloured_sequence_with_gaps_fails():
    rng = np.random.default_rng(4)
    w = rng.standard_normal(2000)
    x = np.empty(2000)
    x[0] = w[0]
    for k in range(1, 2000):
        x[k] = 0.3 * x[k - 1] + w[k]
    report = whiteness(with_gaps(x[:, None], 0.2, rng))
    # lag 1 alone: about n_1 rho_1^2 = 0.64 * 2000 * 0.09 = 115 on top of the 20 dof
    assert not report.white and report.p_value < 1e-6


def brute_force(e, lags, S):
    """Counts, pairwise autocovariances, the gap statistic and the NIS by explicit loops."""
    n, p = e.shape
    m = ~np.isnan(e)
    counts = np.zeros((lags + 1, p, p))
    sums = np.zeros((lags + 1, p, p))
    for j in range(lags + 1):
        for k in range(n - j):
            for a in range(p):
                for b in range(p):
                    if m[k + j, a] and m[k, b]:
                        counts[j, a, b] += 1
                        sums[j, a, b] += e[k + j, a] * e[k, b]
    C = sums / counts
    stat = 0.0
    for j in range(1, lags + 1):
        V = np.zeros((p * p, p * p))
        for ab in range(p * p):
            a, b = divmod(ab, p)
            for cd in range(p * p):
                c, d = divmod(cd, p)
                both = sum(
                    m[k + j, a] and m[k, b] and m[k + j, c] and m[k, d] for k in range(n - j)
                )
                V[ab, cd] = both * C[0, a, c] * C[0, b, d] / (counts[j, a, b] * counts[j, c, d])
        c_j = C[j].reshape(-1)
        stat += float(c_j @ np.linalg.solve(V, c_j))
    nis = 0.0
    for k in range(n):
        o = m[k]
        if o.any():
            nis += float(e[k, o] @ np.linalg.solve(S[np.ix_(o, o)], e[k, o]))
    return counts, C, stat, p * nis / m.sum()


def test_the_counts_autocorrelation_and_statistic_are_those_of_the_observed_pairs():
    rng = np.random.default_rng(5)
    e = with_gaps(rng.standard_normal((150, 2)) @ MIX, 0.25, rng)
    e[40:43] = np.nan  # whole steps too
    report = whiteness(e, S_MIX, n_lags=4)
    counts, C, stat, nis = brute_force(e, 4, S_MIX)
    np.testing.assert_array_equal(report.pair_counts, counts)
    scale = np.sqrt(np.diag(C[0]))
    np.testing.assert_allclose(report.autocorrelation, C[1:] / np.outer(scale, scale), rtol=1e-12)
    np.testing.assert_allclose(report.portmanteau, stat, rtol=1e-10)
    np.testing.assert_allclose(report.nis_mean, nis, rtol=1e-12)
    observed = ~np.isnan(e)
    assert report.n_observed == int(observed.any(axis=1).sum())
    assert report.n_observed_values == int(observed.sum())
    assert report.n_samples == 150 and report.dof == 16
    lo, hi = report.nis_interval
    n_values = report.n_observed_values
    np.testing.assert_allclose(
        [lo, hi], 2 * scipy.stats.chi2.ppf([0.025, 0.975], n_values) / n_values, rtol=1e-12
    )
    band = 1.96 / np.sqrt(counts[1:].min())
    assert report.band == pytest.approx(band)
    assert f"{report.n_observed} of 150 innovations observed" in report.summary()
    assert report.to_dict()["n_observed_values"] == n_values


def test_many_observation_patterns_are_counted_in_time_blocks(monkeypatch):
    """Too many patterns for one table of pattern pairs: the same counts, summed in blocks."""
    rng = np.random.default_rng(12)
    e = with_gaps(rng.standard_normal((300, 2)) @ MIX, 0.3, rng)
    tabled = whiteness(e, n_lags=5)
    monkeypatch.setattr(diagnostics, "MAX_PATTERN_PAIRS", 0)
    monkeypatch.setattr(diagnostics, "TIME_BLOCK", 64)
    blocked = whiteness(e, n_lags=5)
    assert blocked.portmanteau == pytest.approx(tabled.portmanteau, rel=1e-12)


def test_the_gap_statistic_of_a_complete_log_is_hoskings():
    """Every count N - j: sum_j (N - j) tr(C_j^T C_0^-1 C_j C_0^-1), C_j = sum / (N - j)."""
    e = np.random.default_rng(6).standard_normal((400, 2)) @ MIX
    report = _whiteness_with_gaps(e, None, 6)
    C = lagged_products(e, 7)
    C0_inv = np.linalg.inv(C[0])
    terms = np.einsum("jba,bc,jcd,da->j", C[1:], C0_inv, C[1:], C0_inv)
    np.testing.assert_allclose(report.portmanteau, np.sum((400 - np.arange(1, 7)) * terms))


def test_gap_errors_say_what_is_missing():
    e = np.random.default_rng(7).standard_normal((100, 2))
    e[:, 1] = np.nan
    with pytest.raises(DataError, match=r"output 1 has no observed innovation"):
        whiteness(e)
    e = np.full((100, 1), np.nan)
    e[::10] = 1.0
    with pytest.raises(DataError, match=r"10 of 100 innovations are observed, too few"):
        whiteness(e, n_lags=10)


def gapped_two_output_log(n, seed):
    rng = np.random.default_rng(seed)
    z = simulate(TWO, Q_TWO, R_TWO, n, rng=rng)
    starts = rng.choice(n - 6, size=n // 60, replace=False)
    for s in starts:  # whole gaps of 1 to 5 steps
        z[s : s + rng.integers(1, 6)] = np.nan
    z[rng.random((n, 2)) < 0.05] = np.nan  # single entries
    return z


def test_standardised_innovations_are_filterpys_kalman_filter_with_the_observed_rows():
    z = gapped_two_output_log(600, 8)
    gain = steady_state_gain(TWO, Q_TWO, R_TWO)
    eps = standardised_innovations(TWO, z, gain, np.zeros((600, 0)), np.zeros(2), (Q_TWO, R_TWO))
    kf = KalmanFilter(dim_x=2, dim_z=2)
    kf.F, kf.H, kf.Q, kf.R = TWO.F, TWO.H, Q_TWO, R_TWO
    kf.x, kf.P = np.zeros((2, 1)), gain.prior_covariance.copy()
    reference = np.full(z.shape, np.nan)
    for k in range(600):
        seen = ~np.isnan(z[k])
        if seen.any():
            H, R = TWO.H[seen], R_TWO[np.ix_(seen, seen)]
            S = H @ kf.P @ H.T + R
            y = z[k, seen] - (H @ kf.x).ravel()
            reference[k, seen] = np.linalg.solve(np.linalg.cholesky(S), y)
            kf.update(z[k, seen][:, None], R=R, H=H)
        else:
            kf.update(None)
        kf.predict()
    assert np.array_equal(np.isnan(eps), np.isnan(reference))
    np.testing.assert_allclose(eps, reference, rtol=0, atol=1e-8)
    recovered = standardised_innovations(TWO, z, gain, np.zeros((600, 0)), np.zeros(2))
    np.testing.assert_allclose(recovered, eps, rtol=0, atol=1e-8)  # Q, R solved back from gain


def test_nis_with_gaps_is_consistent_for_the_true_model_only():
    z = gapped_two_output_log(3000, 9)
    reports = {}
    for label, R in (("true", R_TWO), ("R x 10", 10 * R_TWO), ("R / 10", R_TWO / 10)):
        gain = steady_state_gain(TWO, Q_TWO, R)
        reports[label] = diagnose(TWO, z, gain, inputs=None, x0=None, noise=(Q_TWO, R))
    true = reports["true"]
    assert true.has_gaps and true.nis_consistent and true.p_value > TEST_LEVEL
    assert reports["R x 10"].nis_mean < true.nis_interval[0]  # far too cautious
    assert reports["R / 10"].nis_mean > true.nis_interval[1]  # overconfident
    assert not reports["R x 10"].nis_consistent and not reports["R / 10"].nis_consistent
    n_values = true.n_observed_values
    upper = 2 * scipy.stats.chi2.isf(TEST_LEVEL / 2, n_values) / n_values
    assert _nis_upper(true) == pytest.approx(upper)


def test_a_fixed_gain_through_gaps_would_look_overconfident():
    """Why the exact filter: the steady-state filter running open loop through a gap has
    innovations larger than its S, so the true model would fail a fixed-S NIS check."""
    z = simulate(TWO, Q_TWO, R_TWO, 3000, rng=10)
    z[(np.arange(3000) % 20) >= 12] = np.nan  # 8 of every 20 steps missing
    gain = steady_state_gain(TWO, Q_TWO, R_TWO)
    L, F, H = gain.filter_gain, TWO.F, TWO.H
    x, total, count = np.zeros(2), 0.0, 0
    S_inv = np.linalg.inv(gain.innovation_covariance)
    for k in range(3000):
        if not np.isnan(z[k]).any():
            e = z[k] - H @ x
            total, count = total + float(e @ S_inv @ e), count + 1
            x = x + L @ e
        x = F @ x
    nis = total / count
    exact = diagnose(TWO, z, gain, inputs=None, x0=None, noise=(Q_TWO, R_TWO))
    assert nis > exact.nis_interval[1] and exact.nis_consistent
