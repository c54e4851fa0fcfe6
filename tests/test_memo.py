"""The correlation method's per-(model, gain) caches: equal results, correct invalidation."""

import warnings

import numpy as np
import pytest

from filterpy_noisecov import (
    IdentifiabilityError,
    LinearModel,
    NoiseStructure,
    cm_parameter_covariance,
    estimate_cm,
    simulate,
    steady_state_gain,
)
from filterpy_noisecov.estimators import _memo, _solve, cm
from filterpy_noisecov.estimators._design import identifiable_design

SCALAR = LinearModel([[0.9]], [[1.0]])
F4 = np.array([[0.9, 0.1, 0, 0], [0, 0.8, 0.1, 0], [0, 0, 0.7, 0.2], [0.1, 0, 0, 0.5]])
H4 = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
MODEL4 = LinearModel(F4, H4)
GAIN4 = steady_state_gain(MODEL4, np.eye(4), np.eye(2)).filter_gain
FIELDS = (
    "Q",
    "R",
    "theta",
    "parameter_covariance",
    "Q_unconstrained",
    "R_unconstrained",
    "on_boundary",
    "fitted_autocovariance",
    "sample_autocovariance",
)


def _cases():
    Q4, R4 = np.diag([0.5, 0.2, 0.3, 0.1]), np.diag([1.0, 0.5])
    z1 = simulate(SCALAR, 0.5, 1.0, 20_000, rng=3)
    zb = simulate(SCALAR, 0.5, 1.0, 400, n_runs=30, rng=1)
    z4 = simulate(MODEL4, Q4, R4, 5000, rng=5)
    z4b = simulate(MODEL4, Q4, R4, 800, n_runs=20, rng=6)
    thin = LinearModel(F4, H4, G=np.array([[1.0, 0], [0.5, 0], [0, 1.0], [0.2, 0.3]]))
    diagonal = NoiseStructure(Q="diagonal")
    both = NoiseStructure(Q="diagonal", R="diagonal")
    return {
        "scalar": (SCALAR, z1, {"filter_gain": [[0.2]], "constraint": "none"}),
        "scalar K = 0, psd": (SCALAR, z1, {"filter_gain": [[0.0]]}),
        "scalar R known": (
            SCALAR,
            z1,
            {"filter_gain": [[0.2]], "structure": NoiseStructure(R=[[1.0]])},
        ),
        "scalar batch": (SCALAR, zb, {"filter_gain": [[0.3]]}),
        "scalar refined": (SCALAR, z1, {"Q0": 0.1, "R0": 3.0, "refine": True}),
        "n = 4": (MODEL4, z4, {"filter_gain": GAIN4, "structure": diagonal}),
        "n = 4 both diagonal": (
            MODEL4,
            z4,
            {"filter_gain": GAIN4, "structure": both, "constraint": "none"},
        ),
        "n = 4 thin G": (thin, z4, {"filter_gain": GAIN4}),
        "n = 4 K = 0": (
            MODEL4,
            z4,
            {"filter_gain": np.zeros((4, 2)), "structure": diagonal, "n_lags": 6},
        ),
        "n = 4 batch": (MODEL4, z4b, {"filter_gain": GAIN4, "structure": diagonal}),
    }


CASES = _cases()


def _quiet(model, z, **options):
    """An estimate whose warnings (short logs, boundaries) are not what is tested."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return estimate_cm(model, z, **options)


def _run(model, z, options):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = estimate_cm(model, z, **options)
    return est, [(type(w.message), str(w.message)) for w in caught]


def _assert_close(a, b, rtol):
    (est_a, warned_a), (est_b, warned_b) = a, b
    assert warned_a == warned_b
    assert est_a.notes == est_b.notes and est_a.burn_in == est_b.burn_in
    for name in FIELDS:
        x, y = np.asarray(getattr(est_a, name)), np.asarray(getattr(est_b, name))
        scale = max(float(np.max(np.abs(x), initial=0.0)), 1e-300)
        assert x.shape == y.shape
        assert np.max(np.abs(x.astype(float) - y), initial=0.0) <= rtol * scale, name
    ident_a, ident_b = est_a.identifiability, est_b.identifiability
    assert ident_a.rank == ident_b.rank and ident_a.negligible == ident_b.negligible
    np.testing.assert_allclose(ident_a.singular_values, ident_b.singular_values, rtol=rtol)


def _patch_uncached(monkeypatch):
    """The correlation method as built before the caches: every piece made afresh, and
    Bartlett's formula evaluated directly at each run's own estimate."""

    def fresh_design(model, L, lags, structure, rtol):
        return identifiable_design(model, L, lags, structure, rtol)

    def fresh_facts(model, L):
        return _memo.GainFacts(model, np.asarray(L, dtype=np.float64))

    monkeypatch.setattr(cm, "cached_design", fresh_design)
    monkeypatch.setattr(cm, "default_lags", cm.default_n_lags)
    for module in (cm, _solve):
        monkeypatch.setattr(module, "gain_facts", fresh_facts)
    monkeypatch.setattr(_memo.GainFacts, "bartlett_basis", lambda self, n_lags: None)


@pytest.mark.parametrize("case", sorted(CASES))
def test_cached_equals_uncached(case, monkeypatch):
    model, z, options = CASES[case]
    _patch_uncached(monkeypatch)
    reference = _run(model, z, options)
    monkeypatch.undo()
    _memo.clear_caches()
    cold = _run(model, z, options)
    warm = _run(model, z, options)
    _assert_close(cold, reference, 1e-10)
    _assert_close(warm, cold, 0.0)  # a cache hit is bit for bit the first build


def test_changed_model_arrays_miss_the_cache():
    z = simulate(SCALAR, 0.5, 1.0, 20_000, rng=3)
    first = _quiet(SCALAR, z, filter_gain=[[0.2]])
    other = LinearModel([[0.8]], [[1.0]])  # same shapes, another F
    changed = _quiet(other, z, filter_gain=[[0.2]])
    _memo.clear_caches()
    assert np.array_equal(changed.theta, _quiet(other, z, filter_gain=[[0.2]]).theta)
    assert not np.allclose(changed.theta, first.theta)
    same_values = LinearModel(np.array([[0.9]]), [[1.0]])  # another object, equal arrays: a hit
    assert np.array_equal(_quiet(same_values, z, filter_gain=[[0.2]]).theta, first.theta)
    regained = _quiet(SCALAR, z, filter_gain=[[0.25]])  # another gain
    assert not np.array_equal(regained.filter_gain, first.filter_gain)
    thin = _quiet(LinearModel([[0.9]], [[1.0]], G=[[2.0]]), z, filter_gain=[[0.2]])
    np.testing.assert_allclose(thin.Q * 4.0, first.Q, rtol=1e-9)  # G enters the key


@pytest.mark.parametrize("frozen_again", [False, True])
def test_a_model_changed_in_place_misses_the_cache(frozen_again):
    """The caches key a model by its arrays' bytes on every call: one changed in place (made
    writeable and changed, and frozen again after) gets the estimate of its new values,
    never a stale design, gain or lags (a read-only flag proves nothing)."""
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 20_000, rng=3)
    first = _quiet(model, z, filter_gain=[[0.2]])
    model.F.flags.writeable = True
    model.F[0, 0] = 0.8
    if frozen_again:
        model.F.flags.writeable = False
    changed = _quiet(model, z, filter_gain=[[0.2]])
    expected = _quiet(LinearModel([[0.8]], [[1.0]]), z, filter_gain=[[0.2]])
    assert np.array_equal(changed.theta, expected.theta)
    assert not np.allclose(changed.theta, first.theta)


def test_structure_and_lags_enter_the_key():
    z = simulate(MODEL4, np.eye(4), np.eye(2), 4000, rng=2)
    q_diagonal = NoiseStructure(Q="diagonal")
    full = _quiet(MODEL4, z, filter_gain=GAIN4, structure=q_diagonal)
    both = NoiseStructure(Q="diagonal", R="diagonal")
    diagonal = _quiet(MODEL4, z, filter_gain=GAIN4, structure=both)
    longer = _quiet(MODEL4, z, filter_gain=GAIN4, structure=q_diagonal, n_lags=full.n_lags + 1)
    assert full.theta.shape != diagonal.theta.shape
    assert longer.sample_autocovariance.shape[0] == full.n_lags + 1
    known = _quiet(
        MODEL4, z, filter_gain=GAIN4, structure=NoiseStructure(Q="diagonal", R=np.eye(2))
    )
    other = _quiet(
        MODEL4, z, filter_gain=GAIN4, structure=NoiseStructure(Q="diagonal", R=2 * np.eye(2))
    )
    assert not np.allclose(known.Q, other.Q)  # equal bases, different known offsets


def test_callers_cannot_reach_cached_arrays():
    z = simulate(SCALAR, 0.5, 1.0, 5000, rng=4)
    first = estimate_cm(SCALAR, z, filter_gain=[[0.2]])
    first.identifiability.singular_values[:] = -1.0
    again = estimate_cm(SCALAR, z, filter_gain=[[0.2]])
    assert np.all(again.identifiability.singular_values > 0)
    assert again.identifiability is not first.identifiability


def test_errors_are_raised_every_time():
    z = simulate(MODEL4, np.eye(4), np.eye(2), 2000, rng=1)
    structure = NoiseStructure(Q="full", R="full")
    lone = LinearModel(F4, H4[:1])
    for _ in range(2):
        with pytest.raises(IdentifiabilityError):
            estimate_cm(lone, z[:, :1], filter_gain=np.zeros((4, 1)), structure=structure)


def test_caches_stay_bounded():
    z = simulate(SCALAR, 0.5, 1.0, 2000, rng=5)
    for gain in np.linspace(0.0, 0.5, _memo.MAX_ENTRIES + 5):
        estimate_cm(SCALAR, z, filter_gain=[[gain]], constraint="none")
    assert len(_memo._DESIGNS) <= _memo.MAX_ENTRIES
    assert len(_memo._GAINS) <= _memo.MAX_ENTRIES


def test_standard_errors_agree_with_cm_parameter_covariance():
    z = simulate(SCALAR, 0.5, 1.0, 20_000, rng=6)
    est = estimate_cm(SCALAR, z, filter_gain=[[0.2]])
    np.testing.assert_allclose(
        cm_parameter_covariance(SCALAR, est), est.parameter_covariance, rtol=1e-12
    )
