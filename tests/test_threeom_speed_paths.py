"""The fast paths of 3-OM against the general vectorised kernels, on seeded data.

Each case runs twice, with and without the fast paths (the scalar recursion on run arrays
or Python floats; the one-test divergence screen of the kernels), and every output must
agree to 1e-10 relative (of each field's largest entry, so that a parameter crossing zero
compares by its scale), warnings and errors included.
"""

import warnings

import numpy as np
import pytest

from filterpy_noisecov import (
    DivergenceError,
    LinearModel,
    NoiseStructure,
    estimate_threeom,
    simulate,
)
from filterpy_noisecov._model import CovarianceStructure
from filterpy_noisecov._parametrisation import MatrixParametrisation
from filterpy_noisecov.estimators import _threeom_kernels as kernels
from filterpy_noisecov.estimators import _threeom_scalar as scalar
from filterpy_noisecov.estimators import threeom

from .helpers import far_off_logs

FIELDS = (
    "Q",
    "R",
    "entries",
    "standard_errors",
    "parameter_covariance",
    "theta",
    "theta_covariance",
    "log_likelihood",
    "innovation_covariance",
)
EXACT_FIELDS = ("diverged", "diverged_at", "on_boundary")
SEED = LinearModel([[0.9]], [[1.0]])
WALK = LinearModel([[1.0]], [[1.0]])


def _run(model, z, kwargs):
    """The estimate (or the error) and the warnings of one call."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = estimate_threeom(model, z, **kwargs)
        except DivergenceError as exc:
            result = exc
    return result, [(w.category, str(w.message)) for w in caught]


def _close(a, b, what):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, what
    assert np.array_equal(np.isnan(a), np.isnan(b)), what
    finite = ~np.isnan(a)
    scale = np.abs(a[finite]).max(initial=0.0)
    np.testing.assert_allclose(b[finite], a[finite], rtol=1e-10, atol=1e-10 * scale, err_msg=what)


def _same(model, z, monkeypatch, **kwargs):
    """Fast and general paths agree on every output; returns the fast estimate."""
    fast, fast_warnings = _run(model, z, kwargs)
    with monkeypatch.context() as m:
        m.setattr(threeom, "FAST_PATHS", False)
        m.setattr(kernels, "diverged", kernels._diverged)  # the full test at every step
        general, general_warnings = _run(model, z, kwargs)
    assert fast_warnings == general_warnings
    if isinstance(general, Exception):
        assert type(fast) is type(general) and str(fast) == str(general)
        return fast
    for name in FIELDS:
        _close(getattr(general, name), getattr(fast, name), name)
    for name in EXACT_FIELDS:
        assert np.array_equal(getattr(general, name), getattr(fast, name)), name
    assert fast.notes == general.notes
    if general.trajectory is not None:
        _close(general.trajectory.theta, fast.trajectory.theta, "trajectory theta")
        _close(general.trajectory.P_theta, fast.trajectory.P_theta, "trajectory P_theta")
    return fast


def _seed_runs(n_runs, n_samples=300, rng=1):
    return simulate(SEED, 0.5, 1.0, n_samples, x0=[20.0], P0=[[0.1]], n_runs=n_runs, rng=rng)


SEED_START = {"Q0": 1.0, "R0": 0.5, "x0": [20.0], "P0": 1.0}


@pytest.mark.parametrize("n_runs", [None, 1, 5, 40])  # one log, a batch of one, few, many
@pytest.mark.parametrize("variant", ["3-om", "slide", "ekf"])
def test_scalar_paths_match_the_kernels(monkeypatch, n_runs, variant):
    z = _seed_runs(n_runs or 1)
    est = _same(SEED, z[0] if n_runs is None else z, monkeypatch, variant=variant, **SEED_START)
    assert np.all(np.isfinite(est.Q))


@pytest.mark.parametrize("n_runs", [None, 3, 30])
def test_scalar_structures_and_options(monkeypatch, n_runs):
    """Diagonal and basis structures (exp coordinates), a random walk, a correlated
    prior and a trajectory."""
    z = _seed_runs(n_runs or 1, 200, rng=7)
    z = z[0] if n_runs is None else z
    options = {
        "Q_theta": np.diag([1e-4, 2e-4]) + 5e-5,
        "P_theta0": [[1.0, 0.2], [0.2, 0.5]],
        "P_xtheta0": [[0.1, 0.05]],
        "return_trajectory": True,
    }
    diagonal = NoiseStructure(Q="diagonal", R="diagonal")
    _same(SEED, z, monkeypatch, structure=diagonal, **SEED_START, **options)
    basis = NoiseStructure(Q=CovarianceStructure.from_basis([[[2.0]]], "Q"), R="full")
    _same(SEED, z, monkeypatch, structure=basis, **SEED_START, **options)
    # a fixed R leaves one parameter: the general kernels run on both sides
    _same(SEED, z, monkeypatch, structure=NoiseStructure(R=[[1.0]]), **SEED_START)


@pytest.mark.parametrize("n_runs", [None, 4, 20])
def test_scalar_model_with_inputs(monkeypatch, n_runs):
    model = LinearModel([[0.8]], [[1.5]], G=[[0.7]], B=[[0.5, -0.2]], D=[[0.1, 0.3]])
    u = np.random.default_rng(5).standard_normal((n_runs or 1, 150, 2))
    z = simulate(model, 0.4, 0.9, 150, inputs=u, n_runs=n_runs or 1, rng=4)
    if n_runs is None:
        z, u = z[0], u[0]
    _same(model, z, monkeypatch, Q0=0.3, R0=1.2, inputs=u)


@pytest.mark.parametrize("n_runs", [None, 1, 6, 24])
def test_diverged_runs_match_the_kernels(monkeypatch, n_runs):
    """Runs far outside the prior run away or lose definiteness; flags, sample, reason,
    rolled-back state and log-likelihood agree, and a single log raises the same error."""
    z = far_off_logs(24, 4)
    z = z[-1] if n_runs is None else z[-n_runs:]
    start = {"Q0": 1600.0, "R0": 14400.0, "P0": 1e4, "x0": [5.0], "return_trajectory": True}
    est = _same(WALK, z, monkeypatch, **start)
    assert n_runs != 24 or est.diverged.sum() >= 3
    # the Nile trap (x0 = 0, small P0): a runaway at the first sample
    trapped = _same(WALK, z, monkeypatch, Q0=1.0, R0=1e4, return_trajectory=True)
    assert isinstance(trapped, DivergenceError) if n_runs is None else trapped.diverged.any()


@pytest.mark.parametrize(
    ("model", "Q", "R", "structure"),
    [
        (LinearModel([[0.8, 0.2], [0.0, 0.6]], [[1.0, 0.5]], G=[[1.0], [0.5]]), 0.5, 1.0, None),
        (
            LinearModel(
                np.diag([0.9, 0.7, 0.5, 0.3]) + np.diag([0.1, 0.1, 0.1], 1),
                [[1.0, 0, 0.5, 0], [0, 1.0, 0, 0.5]],
            ),
            np.diag([0.5, 0.3, 0.2, 0.4]),
            np.array([[1.0, 0.2], [0.2, 0.8]]),
            NoiseStructure(Q="diagonal", R="full"),
        ),
        (
            LinearModel(np.diag([0.9, 0.7, 0.5, 0.3]), [[1.0, 0, 0.5, 0], [0, 1.0, 0, 0.5]]),
            np.diag([0.5, 0.3, 0.2, 0.4]),
            np.eye(2),
            NoiseStructure(Q=np.diag([0.5, np.nan, np.nan, np.nan]), R="diagonal"),
        ),
    ],
)
@pytest.mark.parametrize("n_runs", [None, 5])
def test_general_models_match_the_full_divergence_test(monkeypatch, model, Q, R, structure, n_runs):
    """n = 2, p = 1 and n = 4, p = 2 (fixed entries, diagonal): the kernels' screened
    divergence test against the full one at every step."""
    z = simulate(model, Q, R, 200, n_runs=n_runs or 1, rng=3)
    z = z[0] if n_runs is None else z
    g, p = model.n_noise, model.n_outputs
    _same(model, z, monkeypatch, Q0=np.eye(g), R0=np.eye(p), structure=structure)


def test_general_model_divergence_and_linear_coordinates(monkeypatch):
    """Linear coordinates with a huge prior: most runs diverge (general kernels, screened
    test against the full one); the scalar path leaves linear coordinates to the kernels."""
    z = simulate(SEED, 0.5, 1.0, 200, n_runs=50, rng=1) * 30
    kwargs = {"Q0": 0.01, "R0": 0.01, "P_theta0": np.eye(2) * 1e4, "variant": "slide"}
    est = _same(SEED, z, monkeypatch, parametrisation="linear", **kwargs)
    assert est.diverged.any() and not est.diverged.all()


def test_the_three_scalar_drivers_agree(monkeypatch):
    """Run arrays, lockstep floats and the one-run loop give one answer per run."""
    z = far_off_logs(24, 4)
    start = {"Q0": 1600.0, "R0": 14400.0, "P0": 1e4, "x0": [5.0]}
    by_arrays = _run(WALK, z, start)[0]
    monkeypatch.setattr(scalar, "FEW_RUNS", 100)
    by_floats = _run(WALK, z, start)[0]
    assert by_arrays.diverged.any()
    for name in FIELDS:
        _close(getattr(by_arrays, name), getattr(by_floats, name), name)
    for r in np.nonzero(~by_arrays.diverged)[0]:
        one = _run(WALK, z[r : r + 1], start)[0]
        _close(by_arrays.Q[r], one.Q[0], "Q of one run")
        _close(by_arrays.log_likelihood[r], one.log_likelihood[0], "log-likelihood of one run")


@pytest.mark.parametrize(
    "structure",
    [
        CovarianceStructure.full(3, "Q"),
        CovarianceStructure.diagonal(3, "Q"),
        CovarianceStructure.known_entries([[np.nan, 0.1], [0.1, np.nan]], "Q"),
        CovarianceStructure.from_basis([[[1.0, 0.5], [0.5, 1.0]], [[1.0, 0.0], [0.0, 0.0]]], "Q"),
    ],
)
@pytest.mark.parametrize("kind", ["log", "linear"])
def test_cached_evaluator_equals_the_parametrisation(structure, kind):
    param = MatrixParametrisation(structure, kind, "Q")
    theta = np.random.default_rng(0).standard_normal((7, param.n_parameters))
    M, dM = param.evaluate(theta)
    M_cached, dM_cached = kernels.Evaluator.of(param).evaluate(theta)
    assert np.array_equal(M, M_cached) and np.array_equal(dM, dM_cached)


@pytest.mark.parametrize("k", [1, 2, 3, 5])
def test_screened_divergence_test_equals_the_full_one(k):
    """Random stacks with NaN, indefinite P_theta, runaways and bad signs."""
    rng = np.random.default_rng(k)
    runs, n, p, g = 60, 2, 1, 1
    A = rng.standard_normal((runs, k, k))
    Pt = A @ np.swapaxes(A, 1, 2) + 1e-3 * np.eye(k)
    Pt[::7] -= 3.0 * np.eye(k)  # indefinite
    state = kernels.State(
        x=rng.standard_normal((runs, n)),
        Px=np.broadcast_to(np.eye(n), (runs, n, n)).copy(),
        Pxt=np.zeros((runs, n, k)),
        Pt=Pt,
        moments=np.zeros((runs, k, n, n)),
        theta=rng.standard_normal((runs, k)),
        R=np.abs(rng.standard_normal((runs, p, p))) * 10.0 ** rng.integers(-2, 9, (runs, 1, 1)),
        dR=np.zeros((runs, 1, p, p)),
    )
    Q = np.abs(rng.standard_normal((runs, g, g)))
    sign = np.where(rng.random(runs) < 0.05, -1.0, 1.0)
    H, G = np.array([[1.0, 0.5]]), np.array([[1.0], [0.2]])
    for linear in (False, True):
        facts = kernels.Facts(None, None, np.full(runs, 1e6), linear, None)  # type: ignore[arg-type]
        for clean in (True, False):
            s = state
            if not clean:
                s = state._replace(theta=state.theta.copy())
                s.theta[3, 0] = np.nan
            screened = kernels.diverged(s, sign, Q, H, G, facts)
            full = kernels._diverged(s, sign, Q, H, G, facts)
            assert np.array_equal(screened, full)
            clean_sign = np.ones(runs)
            assert np.array_equal(
                kernels.diverged(s, clean_sign, Q, H, G, facts),
                kernels._diverged(s, clean_sign, Q, H, G, facts),
            )
