"""The exact finite-sample Cramér-Rao bound against the Whittle bound and brute force."""

import numpy as np
import pytest
import scipy.linalg

from filterpy_noisecov import (
    LinearModel,
    ModelError,
    NoiseStructure,
    cramer_rao_bound,
    exact_cramer_rao_bound,
)
from filterpy_noisecov._crlb import MAX_EXACT_SIZE

SEED = LinearModel([[0.9]], [[1.0]])

#: A 2-state, 2-output, 2-noise model with a non-normal F (complex-free, stable).
TWO = LinearModel(
    [[0.8, 0.3], [-0.2, 0.5]],
    [[1.0, 0.0], [0.3, 1.0]],
    G=[[1.0, 0.0], [0.5, 1.0]],
)
TWO_Q = np.array([[0.6, 0.1], [0.1, 0.3]])
TWO_R = np.array([[1.0, 0.2], [0.2, 0.5]])


def correlation_time(model: LinearModel) -> float:
    """``1 / (1 - rho(F))``: samples over which the output remembers its past."""
    return 1.0 / (1.0 - max(abs(np.linalg.eigvals(model.F))))


def brute_force_covariance(model, Q, R, n_samples, P0):
    """Covariance of the stacked log from the dense map z = O x0 + Psi w + v."""
    F, G, H = model.F, model.G, model.H
    g, p = model.n_noise, model.n_outputs
    O = np.vstack([H @ np.linalg.matrix_power(F, k) for k in range(n_samples)])
    Psi = np.zeros((n_samples * p, n_samples * g))
    for k in range(n_samples):
        for j in range(k):
            block = H @ np.linalg.matrix_power(F, k - 1 - j) @ G
            Psi[k * p : (k + 1) * p, j * g : (j + 1) * g] = block
    if P0 is None:
        P0 = scipy.linalg.solve_discrete_lyapunov(F, G @ Q @ G.T)
    return (
        O @ P0 @ O.T + Psi @ np.kron(np.eye(n_samples), Q) @ Psi.T + np.kron(np.eye(n_samples), R)
    )


def expected_log_density(model, theta, structure, n_samples, P0, truth):
    """E[log p(z; theta)] (up to a constant) for z ~ N(0, truth)."""
    Q, R = structure.split(np.asarray(theta))
    sigma = brute_force_covariance(model, Q, R, n_samples, P0)
    _, logdet = np.linalg.slogdet(sigma)
    return -0.5 * logdet - 0.5 * np.trace(np.linalg.solve(sigma, truth))


def finite_difference_fisher(model, Q, R, n_samples, P0, structure):
    """Minus the expected Hessian of the log-density, by central second differences."""
    resolved = structure.resolve(model.n_noise, model.n_outputs)
    theta = np.concatenate([resolved.Q.parameters(Q), resolved.R.parameters(R)])
    truth = brute_force_covariance(model, Q, R, n_samples, P0)
    k, h = theta.size, 2e-4

    def f(t):
        return expected_log_density(model, t, resolved, n_samples, P0, truth)

    eye = np.eye(k) * h
    out = np.empty((k, k))
    for i in range(k):
        for j in range(k):
            out[i, j] = -(
                f(theta + eye[i] + eye[j])
                - f(theta + eye[i] - eye[j])
                - f(theta - eye[i] + eye[j])
                + f(theta - eye[i] - eye[j])
            ) / (4 * h * h)
    return out


@pytest.mark.parametrize("P0", [None, np.array([[0.4, 0.0], [0.0, 0.2]])])
def test_equals_finite_difference_of_the_expected_hessian(P0):
    structure = NoiseStructure()  # full Q and R: 6 parameters from 8 samples
    bound = exact_cramer_rao_bound(TWO, TWO_Q, TWO_R, 4, P0=P0, structure=structure)
    reference = finite_difference_fisher(TWO, TWO_Q, TWO_R, 4, P0, structure)
    # truncation error h^2 |f''''| / 12 ~ 1e-6 and rounding eps |f| / h^2 ~ 1e-7, relative
    np.testing.assert_allclose(
        bound.fisher_information, reference, rtol=0, atol=1e-5 * np.abs(reference).max()
    )
    np.testing.assert_allclose(bound.covariance @ bound.fisher_information, np.eye(6), atol=1e-8)
    assert bound.parameter_names == ("Q[0,0]", "Q[1,0]", "Q[1,1]", "R[0,0]", "R[1,0]", "R[1,1]")


def test_scalar_seed_equals_finite_difference_with_known_p0():
    structure = NoiseStructure()
    bound = exact_cramer_rao_bound(SEED, 0.5, 1.0, 6, P0=0.1)
    reference = finite_difference_fisher(
        SEED, np.eye(1) * 0.5, np.eye(1), 6, np.eye(1) * 0.1, structure
    )
    np.testing.assert_allclose(bound.fisher_information, reference, rtol=1e-5)


@pytest.mark.parametrize(
    ("model", "Q", "R", "structure", "n_samples"),
    [
        (SEED, 0.5, 1.0, None, 2000),
        (TWO, np.diag([0.6, 0.3]), TWO_R, NoiseStructure(Q="diagonal"), 1000),
    ],
)
def test_approaches_the_whittle_bound_for_long_logs(model, Q, R, structure, n_samples):
    # The two differ by the edge effect of the log's two ends: O(tau / N) relative, tau the
    # correlation time; the difference is first order in 1 / N (halves when N doubles).
    tau = correlation_time(model)
    exact = exact_cramer_rao_bound(model, Q, R, n_samples, structure=structure).variances
    whittle = cramer_rao_bound(model, Q, R, n_samples, structure=structure).variances
    gap = np.abs(exact / whittle - 1)
    assert np.all(gap < 2 * tau / n_samples), gap
    half = n_samples // 2
    exact_half = exact_cramer_rao_bound(model, Q, R, half, structure=structure).variances
    whittle_half = cramer_rao_bound(model, Q, R, half, structure=structure).variances
    ratio = np.abs(exact_half / whittle_half - 1) / gap
    assert np.all((ratio > 1.6) & (ratio < 2.4)), ratio


def test_the_initial_covariance_matters_for_short_logs_only():
    # P0 = 0.1 against the stationary 0.5 / (1 - 0.81) = 2.6: the first sample's variance
    # differs by a factor of two, so 20 samples differ by O(1 / 20) or more ...
    short_known = exact_cramer_rao_bound(SEED, 0.5, 1.0, 20, P0=0.1).variances
    short_stationary = exact_cramer_rao_bound(SEED, 0.5, 1.0, 20).variances
    assert np.all(np.abs(short_known / short_stationary - 1) > 0.04)
    # ... and 2000 samples by O(tau / 2000) only.
    long_known = exact_cramer_rao_bound(SEED, 0.5, 1.0, 2000, P0=0.1).variances
    long_stationary = exact_cramer_rao_bound(SEED, 0.5, 1.0, 2000).variances
    assert np.all(np.abs(long_known / long_stationary - 1) < 2 * correlation_time(SEED) / 2000)


def test_stationary_p0_depends_on_q():
    # The stationary P0 given as a number has the same log covariance, but without its
    # dependence on Q: the R-only information is the same, the Q information differs.
    P = 0.5 / (1 - 0.81)
    fixed = exact_cramer_rao_bound(SEED, 0.5, 1.0, 10, P0=P).fisher_information
    moving = exact_cramer_rao_bound(SEED, 0.5, 1.0, 10).fisher_information
    assert fixed[1, 1] == pytest.approx(moving[1, 1], rel=1e-12)
    assert abs(fixed[0, 0] / moving[0, 0] - 1) > 0.01


def test_unstable_model_needs_p0():
    walk = LinearModel([[1.0]], [[1.0]])
    with pytest.raises(ModelError, match="stable F"):
        exact_cramer_rao_bound(walk, 0.5, 1.0, 50)
    bound = exact_cramer_rao_bound(walk, 0.5, 1.0, 50, P0=1.0)
    assert np.all(np.isfinite(bound.variances)) and np.all(bound.variances > 0)


def test_refuses_large_logs_by_name():
    n_samples = MAX_EXACT_SIZE // 2 + 1
    with pytest.raises(
        ModelError, match=rf"{2 * n_samples} x {2 * n_samples}.*n_samples = {n_samples}"
    ):
        exact_cramer_rao_bound(TWO, TWO_Q, TWO_R, n_samples)


def test_structure_fixes_parameters():
    structure = NoiseStructure(Q=[[0.5]])  # Q known: only R is free
    bound = exact_cramer_rao_bound(SEED, 0.5, 1.0, 50, structure=structure)
    assert bound.parameter_names == ("R[0,0]",)
    full = exact_cramer_rao_bound(SEED, 0.5, 1.0, 50)
    assert bound.fisher_information[0, 0] == pytest.approx(full.fisher_information[1, 1])
