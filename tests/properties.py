"""Property checks as plain functions of an estimator, so the Hypothesis tests can run
them on the real estimator and the mutation tests on deliberately broken ones.

An estimator here is ``fit(model, z, filter_gain, structure) -> (Q, R, theta, se)``
(data path) or ``solve(model, C, filter_gain, structure) -> (Q, R)`` (exact path).
"""

from __future__ import annotations

import warnings

import numpy as np

from filterpy_noisecov import (
    IdentifiabilityError,
    IndefiniteEstimateWarning,
    LinearModel,
    NoiseStructure,
    ShortLogWarning,
    cm_parameter_covariance,
    default_n_lags,
    estimate_cm,
    estimate_cm_from_autocovariance,
    simulate,
    theoretical_autocovariance,
)
from filterpy_noisecov.estimators.cm import cm_design

EXACT_RTOL = 1e-8


def real_solve(model, C, filter_gain, structure):
    with warnings.catch_warnings():  # a broken C may give an indefinite answer: no warning
        warnings.simplefilter("ignore", IndefiniteEstimateWarning)
        est = estimate_cm_from_autocovariance(
            model, C, filter_gain=filter_gain, structure=structure, constraint="none"
        )
    return np.asarray(est.Q), np.asarray(est.R)


def real_fit(model, z, filter_gain, structure):
    with warnings.catch_warnings():  # unconstrained on purpose: the properties are linear
        warnings.simplefilter("ignore", IndefiniteEstimateWarning)
        warnings.simplefilter("ignore", ShortLogWarning)  # 600 samples of a random system
        est = estimate_cm(
            model, z, filter_gain=filter_gain, structure=structure, constraint="none", burn_in=50
        )
    se = np.sqrt(np.maximum(np.diag(cm_parameter_covariance(model, est)), 0.0))
    return np.asarray(est.Q), np.asarray(est.R), np.asarray(est.theta), se


def well_posed(problem, cond_limit=1e6):
    """True when the structure is identifiable with a condition number below the limit."""
    model = problem.model
    resolved = problem.structure.resolve(model.n_noise, model.n_outputs)
    report = cm_design(model, problem.filter_gain, default_n_lags(model), resolved).identifiability
    return report.identifiable and report.condition_number < cond_limit


def prop_exact_recovery(solve, problem):
    """Population autocovariances in, the true Q and R out."""
    model = problem.model
    C = theoretical_autocovariance(
        model, problem.Q, problem.R, filter_gain=problem.filter_gain, n_lags=default_n_lags(model)
    )
    Q, R = solve(model, C, problem.filter_gain, problem.structure)
    assert np.abs(Q - problem.Q).max() <= EXACT_RTOL * np.abs(problem.Q).max(), "Q not recovered"
    assert np.abs(R - problem.R).max() <= EXACT_RTOL * np.abs(problem.R).max(), "R not recovered"


def _data(problem, n=600, seed=1):
    return simulate(problem.model, problem.Q, problem.R, n, rng=seed)


def prop_scale_equivariance(fit, problem, c=3.0):
    """Data scaled by c: R scales by c^2 and G Q G^T by c^2 (same gain)."""
    model = problem.model
    z = _data(problem)
    Q1, R1, _, _ = fit(model, z, problem.filter_gain, problem.structure)
    Q2, R2, _, _ = fit(model, c * z, problem.filter_gain, problem.structure)
    G = model.G
    scale = max(np.abs(R1).max(), np.abs(G @ Q1 @ G.T).max(), 1e-12)
    assert np.abs(R2 - c**2 * R1).max() <= 1e-8 * c**2 * scale, "R is not scale-equivariant"
    assert np.abs(G @ Q2 @ G.T - c**2 * G @ Q1 @ G.T).max() <= 1e-8 * c**2 * scale, (
        "G Q G^T is not scale-equivariant"
    )


def prop_output_permutation(fit, problem, perm):
    """Permuting the outputs (H rows, data columns, gain columns) permutes R; Q is unchanged."""
    model = problem.model
    z = _data(problem)
    Q1, R1, _, _ = fit(model, z, problem.filter_gain, problem.structure)
    permuted = LinearModel(model.F, model.H[perm], G=model.G)
    Q2, R2, _, _ = fit(permuted, z[:, perm], problem.filter_gain[:, perm], problem.structure)
    scale = max(np.abs(R1).max(), np.abs(Q1).max())
    assert np.abs(R2 - R1[np.ix_(perm, perm)]).max() <= 1e-8 * scale, "R is not permuted"
    assert np.abs(Q2 - Q1).max() <= 1e-8 * scale, "Q changed under an output permutation"


def prop_similarity(fit, problem, T):
    """A state change x' = T x (F' = T F T^-1, H' = H T^-1, G' = T G, L' = T L) leaves R and
    the noise-coordinate Q unchanged, i.e. maps G Q G^T to T G Q G^T T^T."""
    model = problem.model
    z = _data(problem)
    Tinv = np.linalg.inv(T)
    moved = LinearModel(T @ model.F @ Tinv, model.H @ Tinv, G=T @ model.G)
    Q1, R1, _, _ = fit(model, z, problem.filter_gain, problem.structure)
    Q2, R2, _, _ = fit(moved, z, T @ problem.filter_gain, problem.structure)
    scale = max(np.abs(R1).max(), np.abs(Q1).max())
    tol = 1e-7 * np.linalg.cond(T) * scale
    assert np.abs(R2 - R1).max() <= tol, "R changed under a state similarity transform"
    GQG1 = T @ model.G @ Q1 @ model.G.T @ T.T
    GQG2 = moved.G @ Q2 @ moved.G.T
    assert np.abs(GQG2 - GQG1).max() <= tol * np.linalg.norm(T) ** 2, "T G Q G^T T^T not preserved"


def prop_consistency(fit, problem, n=20_000, k_sigma=5.0):
    """With N = 20000 samples every parameter is within 5 of its standard errors of the truth."""
    model = problem.model
    z = _data(problem, n=n, seed=7)
    _, _, theta, se = fit(model, z, problem.filter_gain, problem.structure)
    resolved = problem.structure.resolve(model.n_noise, model.n_outputs)
    truth = np.concatenate([resolved.Q.parameters(problem.Q), resolved.R.parameters(problem.R)])
    assert np.all(np.abs(theta - truth) <= k_sigma * se + 1e-12), (
        f"estimate {theta} vs truth {truth}: more than {k_sigma} standard errors {se}"
    )


def prop_rejects_unidentifiable(problem):
    """When the Kronecker-built design is rank deficient, estimation raises."""
    model = problem.model
    C = theoretical_autocovariance(
        model, problem.Q, problem.R, filter_gain=problem.filter_gain, n_lags=default_n_lags(model)
    )
    try:
        estimate_cm_from_autocovariance(
            model, C, filter_gain=problem.filter_gain, structure=problem.structure
        )
    except IdentifiabilityError:
        return
    raise AssertionError("an unidentifiable structure was accepted")


def full_structure():
    return NoiseStructure()
