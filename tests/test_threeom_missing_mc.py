"""Monte Carlo checks of 3-OM with missing measurements (seeded; tolerances from standard
errors of the Monte Carlo mean, SE = sd / sqrt(runs)).

3-OM remembers its start: on the seed example (401 samples, from Q0 = 1, R0 = 0.5) the
mean of Q is 0.577 without any gap (the paper's 0.57), a bias of 0.077 that decays about
like 1/N (0.013 at N = 4000), and less from a nearer start. A 4-SE test of the gap handling
against the truth needs that bias well below the SE of the mean: long logs, a few dozen
runs and a start 20 % off the truth (gap-free, Q is then about 0.5 SE high at N = 10^4 and
50 runs; from the paper's start about 1.5 SE). The reported standard errors are checked
where many runs are cheap, in the paper's setting. The exact checks of the recursion are
in ``test_threeom_missing.py``.
"""

import warnings

import numpy as np
import pytest

from filterpy_noisecov import (
    DivergenceWarning,
    LinearModel,
    NoiseStructure,
    ShortLogWarning,
    estimate_threeom,
    simulate,
)

SEED = LinearModel([[0.9]], [[1.0]])
PAPER = {"Q0": 1.0, "R0": 0.5, "x0": [20.0], "P0": 1.0}
TRUTH = np.array([0.5, 1.0])
#: 20 % off the truth (the estimate still moves by five of its standard errors).
START = {"Q0": 0.6, "R0": 1.2, "x0": [20.0], "P0": 1.0}

#: Two sensors of the seed state; the second (more precise) one answers every 10th sample.
TWO_SENSORS = LinearModel([[0.9]], [[1.0], [1.0]])
R_TWO = np.diag([1.0, 0.25])
TRUTH_TWO = np.array([0.5, 1.0, 0.25])
#: 20 % off the truth: R[1,1] learns from one sample in ten, so the start is remembered ten
#: times longer (from twice the truth its mean is 7 % high at N = 2000, from here 2 %).
START_TWO = {**START, "R0": np.diag([1.2, 0.3])}


def _missing(pattern, n_runs, n_samples, rng):
    """Which samples are missing: at random (a fraction) or in bursts of 50, each run its own
    pattern (bursts: one sample in ten missing, in non-overlapping slots after sample 0)."""
    rng = np.random.default_rng(rng)
    if pattern == "bursts of 50":
        missing = np.zeros((n_runs, n_samples), dtype=bool)
        slots = np.arange(1, n_samples - 50, 50)
        count = max(n_samples // 500, 1)
        for r in range(n_runs):
            for start in rng.choice(slots, size=count, replace=False):
                missing[r, start : start + 50] = True
        return missing
    return rng.random((n_runs, n_samples)) < {"10 %": 0.1, "30 %": 0.3}[pattern]


def _gappy(z, missing):
    out = np.array(z, dtype=float, copy=True)
    out[missing] = np.nan
    return out


def _estimate(model, z, **options):
    """The batched estimate; its warnings are counted by :func:`_monte_carlo` instead (a
    short-log verdict on a few runs; the rare run the early, large P_theta0 = I steps throw
    off, with or without gaps: one in 2000 at 30 % missing here)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShortLogWarning)
        warnings.simplefilter("ignore", DivergenceWarning)
        return estimate_threeom(model, z, **options)


def _monte_carlo(est):
    """Mean, SE of the mean, spread and mean reported standard error of the runs that did
    not diverge (at most 0.5 % may)."""
    ok = ~est.diverged
    assert ok.mean() >= 0.995
    entries = est.entries[ok]
    spread = entries.std(axis=0, ddof=1)
    mean_se = est.standard_errors[ok].mean(axis=0)
    return entries.mean(axis=0), spread / np.sqrt(len(entries)), spread, mean_se


@pytest.mark.parametrize("pattern", ["10 %", "30 %", "bursts of 50"])
def test_whole_step_gaps_leave_the_seed_estimate_unbiased(pattern):
    """Missing samples at random or in bursts: Q and R within 4 SE of the truth (50 runs of
    10^4 samples). For 10 %, the naive treatment (drop the missing samples, as if the log
    had none) fails the same test: the test can see a wrong gap treatment."""
    runs, n = 50, 10_000
    z = simulate(SEED, 0.5, 1.0, n, x0=[20.0], P0=[[0.1]], n_runs=runs, rng=31)
    missing = _missing(pattern, runs, n, 32)
    mean, se, _, _ = _monte_carlo(_estimate(SEED, _gappy(z, missing), **START))
    assert np.all(np.abs(mean - TRUTH) < 4 * se), (mean, se)
    if pattern == "10 %":
        length = int((~missing).sum(axis=1).min())
        dropped = np.stack([z[r][~missing[r]][:length] for r in range(runs)])
        mean, se, _, _ = _monte_carlo(_estimate(SEED, dropped, **START))
        assert np.max(np.abs(mean - TRUTH) / se) > 4, (mean, se)


@pytest.mark.parametrize("pattern", ["10 %", "30 %", "bursts of 50"])
def test_reported_standard_errors_match_the_spread_on_the_seed_example(pattern):
    """The paper's setting (401 samples), 2000 runs with gaps: the mean reported standard
    error of Q and R is within 25 % of the Monte Carlo spread."""
    runs, n = 2000, 401
    z = simulate(SEED, 0.5, 1.0, n, x0=[20.0], P0=[[0.1]], n_runs=runs, rng=33)
    est = _estimate(SEED, _gappy(z, _missing(pattern, runs, n, 34)), **PAPER)
    _, _, spread, mean_se = _monte_carlo(est)
    assert np.all(np.abs(mean_se / spread - 1) < 0.25), (mean_se, spread)


def _multi_rate(n_runs, n_samples, rng):
    z = simulate(TWO_SENSORS, 0.5, R_TWO, n_samples, x0=[20.0], P0=[[0.1]], n_runs=n_runs, rng=rng)
    z = np.array(z, copy=True)
    z[:, np.arange(n_samples) % 10 != 0, 1] = np.nan
    return z


def test_a_multi_rate_sensor_leaves_the_estimate_unbiased():
    """Sensor 2 every 10th sample (partly measured vectors): Q, R[0,0] and R[1,1] within 4 SE
    of the truth (40 runs of 2000 samples)."""
    z = _multi_rate(40, 2000, 35)
    est = _estimate(TWO_SENSORS, z, structure=NoiseStructure(R="diagonal"), **START_TWO)
    mean, se, _, _ = _monte_carlo(est)
    assert np.all(np.abs(mean - TRUTH_TWO) < 4 * se), (mean, se)
    assert "2000 of 2000 samples observed per run (2200 of 4000 values" in est.notes[-1]


def test_reported_standard_errors_match_the_spread_with_a_multi_rate_sensor():
    """200 runs of 1000 samples: the mean reported standard error of each parameter is within
    25 % of the Monte Carlo spread."""
    z = _multi_rate(200, 1000, 36)
    est = _estimate(TWO_SENSORS, z, structure=NoiseStructure(R="diagonal"), **START_TWO)
    _, _, spread, mean_se = _monte_carlo(est)
    assert np.all(np.abs(mean_se / spread - 1) < 0.25), (mean_se, spread)
