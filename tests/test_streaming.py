"""Streaming CM statistics (CMStatistics) and pooled fleets of logs.

The must-show: one log fed in random chunks, merged accumulators of disjoint logs, and
the in-memory CM on the same data give the same estimate to 1e-10 (same gain, lags and
burn-in), gap-free and gapped, with inputs and x0. Pooled fleets are checked against a
reference built from the one-shot in-memory pieces (innovations, masked lag sums, the
one-pass time-varying design), and by a seeded Monte Carlo of fleets.
"""

from __future__ import annotations

import io
import itertools
import json
import warnings

import numpy as np
import pytest

import filterpy_noisecov._innovations as innovations_module
import filterpy_noisecov.estimators._design_tv as design_tv
from filterpy_noisecov import (
    CMStatistics,
    LinearModel,
    NoiseStructure,
    default_burn_in,
    estimate,
    estimate_cm,
    estimate_cm_from_autocovariance,
    innovations,
    simulate,
    steady_state_gain,
)
from filterpy_noisecov._autocovariance import AutocovarianceMap, masked_lag_sums
from filterpy_noisecov._gain import burn_in_for
from filterpy_noisecov._innovations import (
    ObservedPattern,
    continued_gapped_innovations,
    gapped_innovations,
)
from filterpy_noisecov.estimators._cm_gaps import _gap_free_bounds, _pattern_design
from filterpy_noisecov.estimators._memo import _resolved
from filterpy_noisecov.estimators._solve import solve_cm
from filterpy_noisecov.estimators._statistics import MAX_STORED_BATCHES, MAX_STREAM_BURN_IN
from filterpy_noisecov.exceptions import (
    DataError,
    DimensionError,
    FileFormatError,
    ModelError,
)

SCALAR = LinearModel([[0.9]], [[1.0]])
SCALAR_GAIN = np.array([[0.2]])
#: Two states, two outputs, a rank-one G, a known input through B and D.
TWO = LinearModel(
    [[0.8, 0.2], [-0.1, 0.7]],
    [[1.0, 0.0], [0.3, 1.0]],
    G=[[1.0], [0.5]],
    B=[[0.5], [0.2]],
    D=[[0.1], [0.0]],
)
TWO_GAIN = np.array([[0.3, 0.1], [0.0, 0.2]])
TWO_Q, TWO_R = np.array([[0.4]]), np.array([[0.5, 0.1], [0.1, 0.8]])


def _chunks(n_samples: int, rng: np.random.Generator, pieces: int = 12) -> list[slice]:
    """Random chunk boundaries, with empty and one-sample chunks among them."""
    cuts = np.sort(rng.integers(0, n_samples + 1, pieces))
    cuts = np.concatenate([[0, 0, 1], cuts, [n_samples]])
    return [slice(a, b) for a, b in itertools.pairwise(cuts)]


def _gaps(z: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    z = z.copy()
    n = z.shape[0]
    if kind == "rows":
        z[rng.random(n) < 0.2] = np.nan
    elif kind == "entries":
        z[rng.random(z.shape) < 0.2] = np.nan
    elif kind == "late burst":  # a long gap-free prefix, then the first gap
        z[int(0.7 * n) : int(0.7 * n) + 40] = np.nan
    return z


def _two_log(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n, 1))
    x0 = np.array([2.0, -1.0])
    z = simulate(TWO, TWO_Q, TWO_R, n, inputs=u, x0=x0, rng=seed + 1)
    return z, u, x0 + 0.3  # the filter starts near, not at, the true state


def _streamed(model, gain, z, u, x0, rng, **options):
    stats = CMStatistics(model, filter_gain=gain, **options)
    stats.new_log(x0)
    for part in _chunks(z.shape[0], rng):
        stats.update(z[part], None if u is None else u[part])
    return stats


def _assert_same(a, b, rtol=1e-10, errors=True, sizes=True):
    """Equal estimates (and standard errors); ``sizes``: equal samples and burn-in too (a
    reference from given autocovariances knows only the innovations used)."""
    np.testing.assert_allclose(a.theta, b.theta, rtol=rtol, atol=0)
    np.testing.assert_allclose(a.Q, b.Q, rtol=rtol, atol=rtol * np.abs(b.Q).max())
    np.testing.assert_allclose(a.R, b.R, rtol=rtol, atol=rtol * np.abs(b.R).max())
    assert a.n_used == b.n_used and a.n_lags == b.n_lags
    assert not sizes or (a.n_samples, a.burn_in) == (b.n_samples, b.burn_in)
    if errors:
        np.testing.assert_allclose(a.standard_errors, b.standard_errors, rtol=rtol)


# --- one log in chunks equals the in-memory CM ------------------------------------------------


@pytest.mark.parametrize("kind", ["none", "rows", "entries", "late burst"])
def test_one_scalar_log_in_random_chunks_equals_in_memory_cm(kind):
    rng = np.random.default_rng(1)
    z = _gaps(simulate(SCALAR, 0.5, 1.0, 6000, rng=2), kind, rng)
    stats = _streamed(SCALAR, SCALAR_GAIN, z, None, [3.0], rng, n_lags=3)
    streamed = stats.estimate()
    in_memory = estimate_cm(
        SCALAR, z, filter_gain=SCALAR_GAIN, n_lags=3, burn_in=stats.burn_in, x0=[3.0]
    )
    _assert_same(streamed, in_memory, errors=kind == "none")
    if kind != "none":  # batch means over other batches: the same size, not the same numbers
        ratio = streamed.standard_errors / in_memory.standard_errors
        assert np.all((ratio > 0.7) & (ratio < 1.4)), ratio


@pytest.mark.parametrize("kind", ["none", "rows", "entries", "late burst"])
def test_one_log_with_inputs_and_x0_in_random_chunks_equals_in_memory_cm(kind):
    rng = np.random.default_rng(3)
    z, u, x0 = _two_log(5000, 4)
    z = _gaps(z, kind, rng)
    stats = _streamed(TWO, TWO_GAIN, z, u, x0, rng, n_lags=4, burn_in=30)
    in_memory = estimate_cm(TWO, z, filter_gain=TWO_GAIN, n_lags=4, burn_in=30, inputs=u, x0=x0)
    _assert_same(stats.estimate(), in_memory, errors=kind == "none")


def test_an_estimate_midway_leaves_the_log_open():
    """estimate() includes the open log without closing it: the stream continues."""
    rng = np.random.default_rng(35)
    z = _gaps(simulate(SCALAR, 0.5, 1.0, 4000, rng=36), "late burst", rng)
    stats = CMStatistics(SCALAR, filter_gain=SCALAR_GAIN)
    stats.update(z[:2000])
    early = stats.estimate()
    _assert_same(early, estimate_cm(SCALAR, z[:2000], filter_gain=SCALAR_GAIN, burn_in=15))
    stats.update(z[2000:])
    assert stats.n_logs == 1 and stats.n_samples == 4000
    later = estimate_cm(SCALAR, z, filter_gain=SCALAR_GAIN, burn_in=15)
    _assert_same(stats.estimate(), later, errors=False)


def test_the_default_burn_in_is_the_filters_uncapped_decay():
    """A stream does not know its log's length: its default is the smallest b with
    ||Fbar^b|| <= 0.01, which equals the in-memory default of a long enough log."""
    stats = CMStatistics(SCALAR, filter_gain=SCALAR_GAIN)
    closed = np.array([[0.9 * 0.8]])
    assert stats.burn_in == burn_in_for(closed, 0, cap=MAX_STREAM_BURN_IN) == 15
    assert stats.burn_in == default_burn_in(SCALAR, SCALAR_GAIN, 10_000)
    assert default_burn_in(SCALAR, SCALAR_GAIN, 100) == 10  # in memory: at most 10 %
    z = simulate(SCALAR, 0.5, 1.0, 3000, rng=5)
    stats.update(z)
    _assert_same(stats.estimate(), estimate_cm(SCALAR, z, filter_gain=SCALAR_GAIN))


def test_resumable_time_varying_recursion_adds_up_to_the_one_pass_sums(monkeypatch):
    rng = np.random.default_rng(6)
    mask = rng.random((400, 2)) > 0.3
    mask[150:260] = True  # a gap-free stretch (jumped over once steady)
    Q_cols = np.array([[[1.0]], [[0.0]]])
    R_cols = np.array([np.eye(2), [[0, 1.0], [1.0, 0]], np.zeros((2, 2))])
    for kronecker in (True, False):
        if not kronecker:
            monkeypatch.setattr(design_tv, "KRONECKER_MAX_STATES", 0)
        whole = design_tv.expected_lag_sums(TWO, TWO_GAIN, mask, Q_cols, R_cols, 3, 7)
        total, state = np.zeros_like(whole), None
        for part in _chunks(400, rng):
            sums, state = design_tv.continued_lag_sums(
                TWO, TWO_GAIN, mask[part], Q_cols, R_cols, 3, 7, state
            )
            total += sums
        np.testing.assert_allclose(total, whole, rtol=1e-12, atol=1e-12 * np.abs(whole).max())
        assert state.steps == 400


@pytest.mark.parametrize("superposed", [True, False], ids=["superposed", "stepped"])
def test_gapped_innovations_continue_across_chunks(superposed, monkeypatch):
    if not superposed:
        monkeypatch.setattr(innovations_module, "MAX_BAND", -1)
    rng = np.random.default_rng(7)
    z, u, x0 = _two_log(1500, 8)
    z = _gaps(_gaps(z, "entries", rng), "late burst", rng)
    whole = gapped_innovations(TWO, ObservedPattern.of(z), TWO_GAIN, u, x0)
    parts, x = [], x0
    for part in _chunks(1500, rng):
        if part.stop > part.start:
            e, x = continued_gapped_innovations(
                TWO, ObservedPattern.of(z[part]), TWO_GAIN, u[part], x
            )
            parts.append(e)
    np.testing.assert_allclose(np.concatenate(parts), whole, rtol=0, atol=1e-12)


# --- several logs: merged, pooled, and a reference from in-memory pieces -------------------


def _reference(model, gain, logs, inputs, x0s, lags, burns, structure=None):
    """The pooled estimate from the one-shot in-memory pieces of each log."""
    resolved = _resolved(structure, model.n_noise, model.n_outputs)
    Q_cols = np.concatenate([resolved.Q.basis, resolved.Q.offset[None]])
    R_cols = np.concatenate([resolved.R.basis, resolved.R.offset[None]])
    C_Q, C_R = AutocovarianceMap(model, gain, lags)(Q_cols, R_cols)
    stationary = np.concatenate([C_Q, C_R])
    sums = counts = expected = 0.0
    gapped, n_samples, dropped = False, 0, 0
    for z, u, x0, burn in zip(logs, inputs, x0s, burns, strict=True):
        e = innovations(model, z, filter_gain=gain, inputs=u, x0=x0)
        observed = ~np.isnan(e)
        lag = masked_lag_sums(np.nan_to_num(e), observed, lags, burn, 1)
        sums, counts = sums + lag.sums, counts + lag.counts
        if observed.all():
            expected = expected + stationary * lag.counts[None, :, :1, :1]
        else:
            gapped = True
            expected = expected + design_tv.expected_lag_sums(
                model, gain, observed, Q_cols, R_cols, lags, burn
            )
        n_samples, dropped = n_samples + z.shape[0], dropped + burn
    if not gapped:
        return estimate_cm_from_autocovariance(
            model, sums / counts, filter_gain=gain, n_used=n_samples - dropped, structure=structure
        )
    bounds = _gap_free_bounds(model, gain, resolved, lags)
    design = _pattern_design(model, gain, expected, counts, resolved, lags, 1e-9, n_samples, bounds)
    C = np.where(counts > 0, sums / np.maximum(counts, 1), 0.0)
    return solve_cm(design, C, "psd", {}, n_samples=n_samples, burn_in=dropped)


def _fleet(kinds, seed, n_range=(400, 3000)):
    rng = np.random.default_rng(seed)
    logs, inputs, x0s = [], [], []
    for i, kind in enumerate(kinds):
        z, u, x0 = _two_log(int(rng.integers(*n_range)), seed + 10 * i)
        logs.append(_gaps(z, kind, rng))
        inputs.append(u)
        x0s.append(x0)
    return logs, inputs, x0s


@pytest.mark.parametrize(
    "kinds",
    [("none",) * 4, ("rows", "none", "entries", "late burst", "none")],
    ids=["gap-free", "mixed"],
)
def test_merged_streams_equal_the_pooled_reference(kinds):
    logs, inputs, x0s = _fleet(kinds, 11)
    rng = np.random.default_rng(12)
    parts = [
        _streamed(TWO, TWO_GAIN, z, u, x0, rng, n_lags=3, burn_in=25)
        for z, u, x0 in zip(logs, inputs, x0s, strict=True)
    ]
    merged = parts[0]
    for part in parts[1:]:
        merged = merged.merge(part)
    reversed_tree = parts[-1].merge(parts[-2]).merge(parts[0].merge(parts[1]))
    for middle in parts[2:-2]:
        reversed_tree = reversed_tree.merge(middle)
    one = CMStatistics(TWO, filter_gain=TWO_GAIN, n_lags=3, burn_in=25)
    for z, u, x0 in zip(logs, inputs, x0s, strict=True):
        one.new_log(x0)
        for part in _chunks(z.shape[0], rng):
            one.update(z[part], u[part])
    reference = _reference(TWO, TWO_GAIN, logs, inputs, x0s, 3, [25] * len(logs))
    gap_free = kinds[0] == "none" and len(set(kinds)) == 1
    for stats in (merged, reversed_tree, one):
        assert stats.n_logs == len(logs)
        _assert_same(stats.estimate(), reference, errors=gap_free, sizes=not gap_free)
    # sequential feeding and merging hold the same batches: the same standard errors
    np.testing.assert_allclose(
        merged.estimate().standard_errors, one.estimate().standard_errors, rtol=1e-10
    )


def test_the_list_form_of_estimate_pools_logs_of_different_lengths():
    logs, inputs, x0s = _fleet(("none",) * 3 + ("rows",), 21)
    pooled = estimate(TWO, logs, filter_gain=TWO_GAIN, inputs=inputs, x0=x0s, per_log=True)
    facts_burns = [default_burn_in(TWO, TWO_GAIN, z.shape[0]) for z in logs]
    lags = pooled.n_lags
    reference = _reference(TWO, TWO_GAIN, logs, inputs, x0s, lags, facts_burns)
    _assert_same(pooled, reference, errors=False, sizes=False)
    assert pooled.options["n_logs"] == 4 and pooled.options["burn_in"] == tuple(facts_burns)
    assert "pooled over 4 logs" in pooled.summary()
    json.dumps(pooled.to_dict())
    assert len(pooled.per_log) == 4
    for z, u, x0, own in zip(logs, inputs, x0s, pooled.per_log, strict=True):
        alone = estimate_cm(TWO, z, filter_gain=TWO_GAIN, inputs=u, x0=x0, n_lags=lags)
        _assert_same(own, alone, errors=not np.isnan(z).any())


def test_a_list_of_equal_length_logs_is_pooled_and_an_array_stays_per_run():
    z = simulate(SCALAR, 0.5, 1.0, 3000, n_runs=3, rng=22)
    listed = estimate(SCALAR, list(z), filter_gain=SCALAR_GAIN)
    stacked = estimate(SCALAR, z, filter_gain=SCALAR_GAIN)
    assert listed.Q.shape == (1, 1) and stacked.Q.shape == (3, 1, 1)
    stats = CMStatistics(
        SCALAR, filter_gain=SCALAR_GAIN, burn_in=default_burn_in(SCALAR, SCALAR_GAIN, 3000)
    )
    for run in z:
        stats.new_log()
        stats.update(run)
    _assert_same(listed, stats.estimate())
    for r in range(3):
        np.testing.assert_allclose(
            stacked.theta[r], estimate_cm(SCALAR, z[r], filter_gain=SCALAR_GAIN).theta, rtol=1e-12
        )


def test_a_fleet_refines_its_pooled_estimate_from_guesses():
    z = simulate(SCALAR, 0.5, 1.0, 5000, n_runs=6, rng=23)
    logs = [z[i, : 1500 + 500 * i] for i in range(6)]
    est = estimate(SCALAR, logs, Q0=5.0, R0=0.1, refine=True)
    assert est.passes > 1 and est.refinement_converged
    assert np.all(np.abs(est.theta - [0.5, 1.0]) < 4 * est.standard_errors)


def test_fleets_with_another_method_or_misshapen_lists_get_clear_errors():
    z = simulate(SCALAR, 0.5, 1.0, 800, n_runs=2, rng=24)
    logs = [z[0], z[1, :500]]
    for method in ("mle", "threeom"):
        with pytest.raises(ModelError, match=r"list of logs.*np\.stack\(logs\)"):
            estimate(SCALAR, logs, method=method, Q0=1.0, R0=1.0)
    with pytest.raises(DimensionError, match=r"x0 for a list of 2 logs .* got a list of 1"):
        estimate(SCALAR, logs, filter_gain=SCALAR_GAIN, x0=[[1.0]])
    with pytest.raises(DimensionError, match=r"x0 for a list of 2 logs .* array of shape \(1,\)"):
        estimate(SCALAR, logs, filter_gain=SCALAR_GAIN, x0=np.array([1.0]))
    with pytest.raises(DimensionError, match=r"measurements\[1\] has shape \(500, 2\)"):
        estimate(SCALAR, [z[0], np.ones((500, 2))], filter_gain=SCALAR_GAIN)
    with pytest.raises(ModelError, match="per_log=True applies to a list of logs"):
        estimate(SCALAR, z, filter_gain=SCALAR_GAIN, per_log=True)
    with pytest.raises(DimensionError, match=r"inputs is None"):
        estimate(TWO, [np.ones((300, 2)), np.ones((400, 2))], filter_gain=TWO_GAIN)


# --- accumulator errors, files, and the caller's arrays ----------------------------------------


def test_bad_chunks_and_merges_are_refused_with_clear_errors():
    stats = CMStatistics(TWO, filter_gain=TWO_GAIN)
    with pytest.raises(DimensionError, match=r"measurements has shape \(10, 3\)"):
        stats.update(np.ones((10, 3)), np.ones((10, 1)))
    with pytest.raises(DimensionError, match=r"update takes one chunk of one log"):
        stats.update(np.ones((2, 10, 2)), np.ones((2, 10, 1)))
    with pytest.raises(DimensionError, match="inputs is None"):
        stats.update(np.ones((10, 2)))
    with pytest.raises(ModelError, match="another filter gain"):
        stats.merge(CMStatistics(TWO, filter_gain=0.5 * TWO_GAIN))
    with pytest.raises(ModelError, match=r"n_lags = \d+ here, 5 in the other"):
        stats.merge(CMStatistics(TWO, filter_gain=TWO_GAIN, n_lags=5))
    with pytest.raises(ModelError, match="another model"):
        stats.merge(CMStatistics(SCALAR, filter_gain=SCALAR_GAIN))
    diagonal = NoiseStructure(R="diagonal")
    with pytest.raises(ModelError, match="different structures"):
        stats.merge(CMStatistics(TWO, filter_gain=TWO_GAIN, structure=diagonal))
    with pytest.raises(ModelError, match="merge takes another CMStatistics"):
        stats.merge(np.ones(3))  # type: ignore[arg-type]
    with pytest.raises(DataError, match="no samples yet"):
        stats.estimate()
    with pytest.raises(ModelError, match="time-invariant"):
        CMStatistics(LinearModel(np.full((5, 1, 1), 0.9), [[1.0]]), filter_gain=[[0.2]])


def test_short_data_and_dead_sensors_are_refused_at_estimate():
    stats = CMStatistics(SCALAR, filter_gain=SCALAR_GAIN, burn_in=10)
    stats.update(np.ones((12, 1)) + np.arange(12)[:, None])
    with pytest.raises(DataError, match="too few samples for the lags"):
        stats.estimate()
    stats.new_log()
    stats.update(simulate(SCALAR, 0.5, 1.0, 2000, rng=25))
    stats.new_log()
    stats.update(np.full((500, 1), 3.0))
    with pytest.raises(DataError, match=r"output 0 .* constant \(3\) .* in log 2"):
        stats.estimate()


@pytest.mark.parametrize("kind", ["none", "entries"])
def test_saved_statistics_resume_a_stream_in_another_process(kind, tmp_path):
    rng = np.random.default_rng(26)
    z, u, x0 = _two_log(4000, 27)
    z = _gaps(z, kind, rng)
    whole = _streamed(TWO, TWO_GAIN, z, u, x0, rng, n_lags=3, burn_in=20)
    first = CMStatistics(TWO, filter_gain=TWO_GAIN, n_lags=3, burn_in=20)
    first.new_log(x0)
    first.update(z[:1234], u[:1234])
    first.save(tmp_path / "stats.npz")
    with np.load(tmp_path / "stats.npz", allow_pickle=False) as data:  # plain arrays only
        assert int(data["version"]) == 1
    assert (tmp_path / "stats.npz").stat().st_size < 200_000
    resumed = CMStatistics.load(tmp_path / "stats.npz")
    resumed.update(z[1234:], u[1234:])
    _assert_same(resumed.estimate(), whole.estimate())
    buffer = io.BytesIO()  # file objects too
    resumed.save(buffer)
    buffer.seek(0)
    _assert_same(CMStatistics.load(buffer).estimate(), whole.estimate())


def test_files_of_another_kind_or_version_are_refused(tmp_path):
    stats = CMStatistics(SCALAR, filter_gain=SCALAR_GAIN)
    stats.update(simulate(SCALAR, 0.5, 1.0, 500, rng=28))
    stats.save(tmp_path / "s.npz")
    with np.load(tmp_path / "s.npz") as data:
        arrays = dict(data)
    np.savez(tmp_path / "v2.npz", **(arrays | {"version": np.array(2)}))
    with pytest.raises(
        FileFormatError, match=r"file version 2, but this version .* reads version 1"
    ):
        CMStatistics.load(tmp_path / "v2.npz")
    np.savez(tmp_path / "other.npz", a=np.ones(3))
    with pytest.raises(FileFormatError, match="not a CMStatistics file"):
        CMStatistics.load(tmp_path / "other.npz")
    np.save(tmp_path / "array.npy", np.ones(3))
    with pytest.raises(FileFormatError, match="not a CMStatistics file"):
        CMStatistics.load(tmp_path / "array.npy")
    del arrays["pool_expected"]
    np.savez(tmp_path / "cut.npz", **arrays)
    with pytest.raises(FileFormatError, match="lacks the entry 'pool_expected'"):
        CMStatistics.load(tmp_path / "cut.npz")


def test_the_callers_arrays_are_never_modified():
    logs, inputs, x0s = _fleet(("rows", "none"), 29)
    copies = [a.copy() for a in (*logs, *inputs, *x0s)]
    stats = CMStatistics(TWO, filter_gain=TWO_GAIN)
    stats.new_log(x0s[0])
    for part in _chunks(logs[0].shape[0], np.random.default_rng(30)):
        stats.update(logs[0][part], inputs[0][part])
    stats.estimate()
    estimate(TWO, logs, filter_gain=TWO_GAIN, inputs=inputs, x0=x0s, per_log=True)
    for original, copy in zip((*logs, *inputs, *x0s), copies, strict=True):
        np.testing.assert_array_equal(original, copy)
        assert original.flags.writeable


def test_long_gapped_streams_keep_a_bounded_number_of_batches():
    """Batches close at fixed sample positions and neighbours merge as the log grows: the
    same batches whatever the chunking, never more than MAX_STORED_BATCHES of them."""
    rng = np.random.default_rng(31)
    z = _gaps(simulate(SCALAR, 0.5, 1.0, 60_000, rng=32), "rows", rng)
    chunked = _streamed(SCALAR, SCALAR_GAIN, z, None, None, rng)
    at_once = CMStatistics(SCALAR, filter_gain=SCALAR_GAIN)
    at_once.update(z)
    assert chunked._log.batch_sums.shape[0] <= MAX_STORED_BATCHES
    assert chunked._log.batch_length > chunked._config.batch_length  # merged at least once
    a, b = chunked.estimate(), at_once.estimate()
    _assert_same(a, b)
    in_memory = estimate_cm(SCALAR, z, filter_gain=SCALAR_GAIN, burn_in=chunked.burn_in)
    ratio = a.standard_errors / in_memory.standard_errors
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio


# --- Monte Carlo: pooled fleets are unbiased with honest standard errors -------------------------


def _fleet_monte_carlo(n_fleets, n_logs, missing, seed):
    rng = np.random.default_rng(seed)
    thetas, errors = [], []
    for _ in range(n_fleets):
        lengths = rng.integers(500, 5001, n_logs)
        z = simulate(SCALAR, 0.5, 1.0, 5000, n_runs=n_logs, rng=rng)
        if missing:
            z = np.where(rng.random(z.shape) < missing, np.nan, z)
        logs = [z[i, :n] for i, n in enumerate(lengths)]
        est = estimate(SCALAR, logs, filter_gain=SCALAR_GAIN, n_lags=2)
        thetas.append(est.theta)
        errors.append(est.standard_errors)
    return np.array(thetas), np.array(errors)


def _check_fleets(theta, se):
    truth = np.array([0.5, 1.0])
    assert np.all(np.abs(theta[0] - truth) < 3 * se[0])  # one fleet, by its own errors
    spread = theta.std(axis=0, ddof=1)
    bias = np.abs(theta.mean(axis=0) - truth)
    assert np.all(bias < 3 * spread / np.sqrt(theta.shape[0])), (bias, spread)
    ratio = se.mean(axis=0) / spread
    assert np.all(np.abs(ratio - 1) < 0.25), ratio


def test_pooled_fleets_are_unbiased_with_honest_standard_errors():
    """100 fleets of 50 logs of 500-5000 samples: the pooled Bartlett standard errors
    (with the pooled number of pairs) match the spread of the estimates."""
    theta, se = _fleet_monte_carlo(100, 50, 0.0, 33)
    _check_fleets(theta, se)


@pytest.mark.slow
def test_pooled_gapped_fleets_are_unbiased_with_honest_standard_errors():
    """The same with 20 % of the samples missing: the pooled time-varying design, and
    batch-means standard errors over the batches of all logs."""
    with warnings.catch_warnings():
        theta, se = _fleet_monte_carlo(50, 25, 0.2, 34)
    _check_fleets(theta, se)


def test_a_gapped_log_with_inputs_and_a_rare_sensor_is_estimated():
    """The gapped filter's fallback base (every output) left the caller's read-only inputs
    as they were, yet wrote to them: it failed with 'assignment destination is
    read-only' for a model with inputs and a sensor reporting less than half the time."""
    F = 0.98 * np.array([[1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1], [0, 0, 0, 1.0]])
    G = np.array([[0.5, 0], [1, 0], [0, 0.5], [0, 1]])
    model = LinearModel(F, [[1.0, 0, 0, 0], [0, 0, 1, 0]], G=G, B=0.1 * np.ones((4, 1)))
    gain = steady_state_gain(model, 0.1 * np.eye(2), np.eye(2)).filter_gain
    rng = np.random.default_rng(0)
    u = rng.standard_normal((3000, 1))
    z = simulate(model, np.diag([0.1, 0.2]), [[1, 0.3], [0.3, 2]], 3000, inputs=u, rng=3)
    z[::5, 1] = np.nan
    z[rng.random(3000) < 0.2, 1] = np.nan
    est = estimate_cm(model, z, filter_gain=gain, inputs=u)
    assert np.all(np.isfinite(est.Q)) and np.all(np.isfinite(est.R))
