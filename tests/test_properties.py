"""Hypothesis properties of the correlation method, and mutation tests showing they can fail."""

from __future__ import annotations

import copy
import warnings

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from filterpy_noisecov import (
    BoundaryWarning,
    IdentifiabilityError,
    IndefiniteEstimateWarning,
    LinearModel,
    NoiseCovWarning,
    NoiseStructure,
    ShortLogWarning,
    cm_parameter_covariance,
    estimate,
    estimate_cm,
    estimate_cm_from_autocovariance,
    estimate_threeom,
    innovations,
    sample_autocovariance,
    simulate,
    steady_state_gain,
    tune,
)
from filterpy_noisecov.estimators.cm import cm_design
from filterpy_noisecov.testing import strategies as nst
from filterpy_noisecov.testing.checks import check_estimator
from filterpy_noisecov.testing.internals import project_psd

from . import properties as P

SMALL = {"max_states": 3, "max_outputs": 2}


@given(nst.problems(**SMALL))
def test_property_exact_recovery(problem):
    assume(P.well_posed(problem))
    P.prop_exact_recovery(P.real_solve, problem)


@given(nst.problems(**SMALL), st.floats(0.1, 10.0))
def test_property_scale_equivariance(problem, c):
    assume(P.well_posed(problem))
    P.prop_scale_equivariance(P.real_fit, problem, c)


@given(nst.problems(max_states=3, max_outputs=3), st.randoms(use_true_random=False))
def test_property_output_permutation(problem, random):
    assume(P.well_posed(problem))
    perm = list(range(problem.model.n_outputs))
    random.shuffle(perm)
    P.prop_output_permutation(P.real_fit, problem, np.array(perm))


@given(nst.problems(**SMALL), nst.covariances(3))
def test_property_similarity_transform(problem, spd):
    assume(P.well_posed(problem))
    n = problem.model.n_states
    T = np.linalg.cholesky(spd[:n, :n]).T + np.triu(np.ones((n, n)), 1) * 0.3  # well conditioned
    P.prop_similarity(P.real_fit, problem, T)


@given(nst.problems(**SMALL))
def test_property_consistency(problem):
    assume(P.well_posed(problem, cond_limit=1e3))
    P.prop_consistency(P.real_fit, problem)


@given(nst.problems(max_states=3, max_outputs=1, structures=("full",)))
def test_property_rejection(problem):
    model = problem.model
    resolved = problem.structure.resolve(model.n_noise, model.n_outputs)
    design = cm_design(model, problem.filter_gain, 3 * model.n_states + 2, resolved)
    assume(not design.identifiability.identifiable)
    P.prop_rejects_unidentifiable(problem)


@given(nst.problems(**SMALL))
def test_property_psd_solution(problem):
    """Short logs: the constrained solution is PSD and fits no worse than the clipped
    unconstrained one."""
    assume(P.well_posed(problem))
    model = problem.model
    z = simulate(model, problem.Q, problem.R, 60, rng=3)
    with warnings.catch_warnings():  # 60 samples: boundary answers and huge standard errors
        warnings.simplefilter("ignore", BoundaryWarning)
        warnings.simplefilter("ignore", ShortLogWarning)
        est = estimate_cm(
            model, z, filter_gain=problem.filter_gain, structure=problem.structure, burn_in=0
        )
    assert np.all(est.converged)
    for M in (est.Q, est.R):
        assert np.linalg.eigvalsh(M).min() >= -1e-9 * max(np.abs(M).max(), 1e-300)
    design = cm_design(model, problem.filter_gain, est.n_lags, est.structure)
    b = (est.sample_autocovariance - design.offset).ravel()
    clipped = np.concatenate(
        [
            est.structure.Q.parameters(project_psd(est.Q_unconstrained)),
            est.structure.R.parameters(project_psd(est.R_unconstrained)),
        ]
    )
    fit = np.sum((design.matrix @ est.theta - b) ** 2)
    # clipping a non-full structure may leave it; compare only when the clip stays inside
    if (
        est.structure.Q.psd_projection_keeps_structure
        and est.structure.R.psd_projection_keeps_structure
    ):
        assert fit <= np.sum((design.matrix @ clipped - b) ** 2) * (1 + 1e-8) + 1e-14


@given(nst.problems(max_states=3, max_outputs=2, gains=("steady-state",)))
def test_property_gains_agree(problem):
    """CM with the K = 0 predictor and with a steady-state gain agree within 5 combined
    standard errors (the two estimates are positively correlated, so this is conservative)."""
    assume(P.well_posed(problem, cond_limit=1e3))
    model = problem.model
    zero = np.zeros_like(problem.filter_gain)
    resolved = problem.structure.resolve(model.n_noise, model.n_outputs)
    report = cm_design(model, zero, 3, resolved).identifiability
    assume(report.identifiable and report.condition_number < 1e3)
    z = simulate(model, problem.Q, problem.R, 20_000, rng=5)
    results = []
    for L in (problem.filter_gain, zero):
        with warnings.catch_warnings():  # the test compares within the standard errors
            warnings.simplefilter("ignore", IndefiniteEstimateWarning)
            warnings.simplefilter("ignore", ShortLogWarning)
            est = estimate_cm(
                model, z, filter_gain=L, structure=problem.structure, constraint="none", burn_in=50
            )
        se = np.sqrt(np.maximum(np.diag(cm_parameter_covariance(model, est)), 0.0))
        results.append((np.asarray(est.theta), se))
    (a, sa), (b, sb) = results
    assert np.all(np.abs(a - b) <= 5 * np.sqrt(sa**2 + sb**2))


@given(nst.kalman_filters(max_states=2, max_outputs=2))
def test_property_tune_is_a_fixed_point_and_round_trips(kf):
    """Tune, then tune the tuned filter: it starts (R positive definite, even from a boundary
    estimate), the estimate moves by less than one standard error, the written-back matrices
    keep the filter's shapes and dtypes, and the tuned filter runs in filterpy. Warnings are
    allowed but must be the documented ones (short logs and boundaries do happen here)."""
    model = LinearModel(kf.F, kf.H)
    rng = np.random.default_rng(0)
    Q = np.diag(rng.uniform(0.2, 1.0, model.n_states))
    R = np.diag(rng.uniform(0.2, 1.0, model.n_outputs))
    z = simulate(model, Q, R, 10_000, rng=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            tuned, report = tune(kf, z, q_structure="diagonal", r_structure="diagonal")
        except IdentifiabilityError:
            assume(False)  # unidentifiable for this (F, H): covered by the rejection property
        _, report2 = tune(tuned, z, q_structure="diagonal", r_structure="diagonal")
    undocumented = [w for w in caught if not issubclass(w.category, NoiseCovWarning)]
    assert not undocumented, [str(w.message) for w in undocumented]
    delta = np.abs(np.asarray(report2.estimate.theta) - np.asarray(report.estimate.theta))
    assert np.all(delta <= np.maximum(report.standard_errors, 1e-12))
    for name in ("Q", "R", "K"):
        old, new = getattr(kf, name), getattr(tuned, name)
        assert new.shape == old.shape and new.dtype == np.float64 and new.ndim == 2
    assert np.linalg.eigvalsh(tuned.R).min() > 0
    _run_filter(tuned, z[:300])


def _run_filter(kf, zs):
    """A plain filterpy predict/update loop: no error, finite states and covariances."""
    f = copy.deepcopy(kf)
    for zk in zs:
        f.predict()
        f.update(zk)
    assert np.all(np.isfinite(f.x)) and np.all(np.isfinite(f.P))


@pytest.mark.parametrize(
    "estimator",
    [
        pytest.param(lambda m, z: estimate(m, z, filter_gain=np.zeros((2, 2))), id="cm-k0"),
        pytest.param(lambda m, z: estimate(m, z, Q0=np.eye(2), R0=np.eye(2)), id="cm-steady-state"),
        pytest.param(lambda m, z: estimate_threeom(m, z, Q0=np.eye(2), R0=np.eye(2)), id="3-om"),
        pytest.param(
            lambda m, z: estimate(m, z, method="ekf", Q0=np.eye(2), R0=np.eye(2)), id="ekf"
        ),
    ],
)
def test_conformance_suite(estimator):
    check_estimator(estimator)


# --- mutation tests: each property catches a deliberately broken estimator ---------------


def _seeded_problems(count=6, n_states=None):
    """Deterministic 2-output problems (fixed seeds) on which the real estimator is well posed."""
    found = []
    for seed in range(200):
        if len(found) == count:
            break
        rng = np.random.default_rng(seed)
        n, p = (int(rng.integers(2, 4)) if n_states is None else n_states), 2
        F = nst.build_stable_matrix(rng, n, 0.9)
        H = rng.standard_normal((p, n))
        if nst.observability_margin(F, H) < 1e-2:
            continue
        model = LinearModel(F, H)
        Q, R = np.diag(rng.uniform(0.2, 1.0, n)), nst.build_covariance(rng, p)
        L = steady_state_gain(model, np.eye(n), np.eye(p)).filter_gain
        problem = nst.NoiseProblem(model, Q, R, L, NoiseStructure(Q="diagonal"), "steady-state")
        if P.well_posed(problem, 1e3):
            found.append(problem)
    assert len(found) == count
    return found


def _fails_somewhere(prop, *args, problems=None):
    failures = 0
    for problem in _seeded_problems() if problems is None else problems:
        try:
            prop(*args, problem) if args else prop(problem)
        except AssertionError:
            failures += 1
    return failures


def _sample_fit(transform_C=None, normalise=True, post=None):
    def fit(model, z, filter_gain, structure):
        lags = 3
        e = innovations(model, z, filter_gain=filter_gain)[50:]
        C = sample_autocovariance(e, lags)
        if not normalise:
            C = C * (e.shape[0] - np.arange(lags))[:, None, None]
        if transform_C is not None:
            C = transform_C(C)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IndefiniteEstimateWarning)
            warnings.simplefilter("ignore", ShortLogWarning)  # short logs on purpose
            est = estimate_cm_from_autocovariance(
                model,
                C,
                filter_gain=filter_gain,
                structure=structure,
                constraint="none",
                n_used=e.shape[0],
            )
        Q, R = np.asarray(est.Q), np.asarray(est.R)
        if post is not None:
            Q, R = post(Q, R)
        se = np.sqrt(np.maximum(np.diag(cm_parameter_covariance(model, est)), 0.0))
        resolved = structure.resolve(model.n_noise, model.n_outputs)
        theta = np.concatenate([resolved.Q.parameters(Q), resolved.R.parameters(R)])
        return Q, R, theta, se

    return fit


def _transpose_lags(C):
    out = C.copy()
    out[1:] = np.swapaxes(C[1:], 1, 2)
    return out


def test_real_estimator_passes_the_mutation_problems():
    for problem in _seeded_problems():
        P.prop_exact_recovery(P.real_solve, problem)
        P.prop_scale_equivariance(_sample_fit(), problem)
        P.prop_consistency(_sample_fit(), problem)
        P.prop_similarity(_sample_fit(), problem, np.array(_similarity(problem)))


def _similarity(problem):
    n = problem.model.n_states
    return np.eye(n) + np.triu(np.full((n, n), 0.5), 1)


def test_mutant_transposed_lags_is_caught_by_exact_recovery():
    def mutant(model, C, L, structure):
        return P.real_solve(model, _transpose_lags(C), L, structure)

    assert _fails_somewhere(P.prop_exact_recovery, mutant) >= 3


def test_mutant_without_normalisation_is_caught_by_consistency():
    assert _fails_somewhere(P.prop_consistency, _sample_fit(normalise=False)) >= 3


def test_mutant_with_a_ridge_is_caught_by_scale_equivariance():
    def ridge(Q, R):  # "regularise" by adding a constant: breaks equivariance
        return Q + 1e-3 * np.eye(len(Q)), R + 1e-3 * np.eye(len(R))

    assert _fails_somewhere(P.prop_scale_equivariance, _sample_fit(post=ridge)) >= 3


def test_mutant_that_drops_q_cross_terms_is_caught_by_similarity():
    def drop(Q, R):  # keep only the diagonal of Q: not equivariant under a state change
        return np.diag(np.diag(Q)), R

    def prop(fit, problem):
        # Q in state coordinates (G = I, full Q) so that the transform mixes its entries
        full = nst.NoiseProblem(
            problem.model,
            problem.Q,
            problem.R,
            problem.filter_gain,
            NoiseStructure(Q="full"),
            "steady-state",
        )
        T = _similarity(problem)
        moved = LinearModel(T @ full.model.F @ np.linalg.inv(T), full.model.H @ np.linalg.inv(T))
        z = simulate(full.model, full.Q, full.R, 600, rng=1)
        try:
            Q1, _, _, _ = fit(full.model, z, full.filter_gain, full.structure)
        except IdentifiabilityError:
            return  # a full Q is not identifiable for this model: no verdict
        Q2, _, _, _ = fit(moved, z, T @ full.filter_gain, full.structure)
        assert np.abs(Q2 - T @ Q1 @ T.T).max() <= 1e-7 * np.abs(Q1).max() * np.linalg.cond(T) ** 2

    two_states = _seeded_problems(n_states=2)  # a full Q is identifiable from 2 outputs
    assert _fails_somewhere(prop, _sample_fit(), problems=two_states) == 0
    assert _fails_somewhere(prop, _sample_fit(post=drop), problems=two_states) >= 3
