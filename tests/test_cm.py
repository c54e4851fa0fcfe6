import json
import re
import warnings

import numpy as np
import pytest
from hypothesis import assume, event, given
from scipy.optimize import lsq_linear, minimize

from filterpy_noisecov import (
    BoundaryWarning,
    DataError,
    DimensionError,
    IdentifiabilityError,
    IndefiniteEstimateWarning,
    LinearModel,
    ModelError,
    NoiseStructure,
    ShortLogWarning,
    UnstableFilterError,
    default_n_lags,
    estimate,
    estimate_cm,
    estimate_cm_from_autocovariance,
    simulate,
    steady_state_gain,
    theoretical_autocovariance,
)
from filterpy_noisecov.estimators.cm import cm_design
from filterpy_noisecov.testing import strategies as nst
from filterpy_noisecov.testing.internals import project_psd

from .helpers import expect_warnings, readonly_copy


def kronecker_design(model, L, n_lags, structure):
    """Reference design matrix from the vec/Kronecker formulas (small systems only)."""
    n, p = model.n_states, model.n_outputs
    F, H, G = model.F, model.H, model.G
    Kp = F @ L
    Fbar = F - Kp @ H
    inv = np.linalg.inv(np.eye(n * n) - np.kron(Fbar, Fbar))

    def vec(X):
        return X.reshape(-1, order="F")

    columns = []
    for E in structure.Q.basis:
        vec_P = inv @ np.kron(G, G) @ vec(E)
        lags = [np.kron(H, H @ np.linalg.matrix_power(Fbar, j)) @ vec_P for j in range(n_lags)]
        columns.append(np.concatenate([c.reshape(p, p, order="F").ravel() for c in lags]))
    for E in structure.R.basis:
        vec_P = inv @ np.kron(Kp, Kp) @ vec(E)
        lags = [np.kron(H, H) @ vec_P + vec(E)]
        for j in range(1, n_lags):
            direct = np.kron(np.eye(p), H @ np.linalg.matrix_power(Fbar, j - 1) @ Kp) @ vec(E)
            lags.append(np.kron(H, H @ np.linalg.matrix_power(Fbar, j)) @ vec_P - direct)
        columns.append(np.concatenate([c.reshape(p, p, order="F").ravel() for c in lags]))
    return np.array(columns).T


@given(nst.problems(max_states=4, max_outputs=3))
def test_stein_design_equals_kronecker_build(problem):
    resolved = problem.structure.resolve(problem.model.n_noise, problem.model.n_outputs)
    lags = default_n_lags(problem.model) + 1
    design = cm_design(problem.model, problem.filter_gain, lags, resolved)
    want = kronecker_design(problem.model, problem.filter_gain, lags, resolved)
    assert np.allclose(design.matrix, want, rtol=1e-9, atol=1e-10 * np.abs(want).max())


@given(nst.problems(max_states=4, max_outputs=3))
def test_exact_recovery_from_population_autocovariances(problem):
    model = problem.model
    lags = default_n_lags(model)
    C = theoretical_autocovariance(
        model, problem.Q, problem.R, filter_gain=problem.filter_gain, n_lags=lags
    )
    resolved = problem.structure.resolve(model.n_noise, model.n_outputs)
    # Independent truth: full column rank of the Kronecker design with many lags.
    reference = kronecker_design(model, problem.filter_gain, 3 * model.n_states + 2, resolved)
    ref_scaled = reference / np.linalg.norm(reference, axis=0)
    sv = np.linalg.svd(ref_scaled, compute_uv=False)
    truly_identifiable = sv[-1] > 1e-9 * sv[0] if sv.size == resolved.n_parameters else False
    if not truly_identifiable:
        event("not identifiable")
        with pytest.raises(IdentifiabilityError, match="not identifiable"):
            estimate_cm_from_autocovariance(
                model, C, filter_gain=problem.filter_gain, structure=problem.structure
            )
        return
    report = cm_design(model, problem.filter_gain, lags, resolved).identifiability
    assert report.identifiable
    assume(report.condition_number < 1e6)  # the 1e-8 target needs cond * eps << 1e-8
    event("identifiable")
    est = estimate_cm_from_autocovariance(
        model, C, filter_gain=problem.filter_gain, structure=problem.structure, constraint="none"
    )
    # A parameter whose contribution is a fraction f of the autocovariances is known to
    # about eps / f in floating point (e.g. Q seen through H = 6e-5 against R): scale the
    # 1e-8 target by 1 / f.
    design = cm_design(model, problem.filter_gain, lags, resolved)
    theta = np.concatenate([resolved.Q.parameters(problem.Q), resolved.R.parameters(problem.R)])
    share = np.linalg.norm(design.matrix * theta, axis=0) / np.linalg.norm(C)
    k_q = resolved.Q.n_parameters
    loss_q = 1.0 / max(share[:k_q].min(initial=1.0), 1e-300)
    loss_r = 1.0 / max(share[k_q:].min(initial=1.0), 1e-300)
    scale_q, scale_r = np.abs(problem.Q).max(), np.abs(problem.R).max()
    assert np.abs(est.Q - problem.Q).max() <= 1e-8 * max(1.0, loss_q) * scale_q
    assert np.abs(est.R - problem.R).max() <= 1e-8 * max(1.0, loss_r) * scale_r
    assert np.allclose(est.fitted_autocovariance, C, rtol=1e-8, atol=1e-10)


def test_rank_test_names_the_invisible_direction():
    # F = 0: z[k] = w[k-1] + v[k] is white with variance Q + R, so only Q + R is seen.
    model = LinearModel([[0.0]], [[1.0]])
    C = theoretical_autocovariance(model, 0.5, 1.0, filter_gain=[[0.0]], n_lags=3)
    with pytest.raises(
        IdentifiabilityError,
        match=r"rank 1 for 2 parameters. The autocovariances do not change along "
        r"0.71\*Q\[0,0\] - 0.71\*R\[0,0\]\. Fix \(each checked to be identifiable\): R known",
    ):
        estimate_cm_from_autocovariance(model, C, filter_gain=[[0.0]])


def test_full_q_with_one_output_is_rejected_with_advice():
    model = LinearModel([[0.9, 0.1], [0.0, 0.5]], [[1.0, 0.0]])
    z = simulate(model, np.eye(2), [[1.0]], 500, rng=0)
    with pytest.raises(
        IdentifiabilityError,
        match=r"structure of 4 parameters. At most n\*p \+ p\(p\+1\)/2 = 3 .*: a diagonal Q",
    ):
        estimate_cm(model, z, filter_gain=np.zeros((2, 1)))
    with expect_warnings(BoundaryWarning, ShortLogWarning):  # 500 samples: Q[1,1] = 0 +- 26
        est = estimate_cm(
            model, z, filter_gain=np.zeros((2, 1)), structure=NoiseStructure(Q="diagonal")
        )
    assert est.identifiability.identifiable and est.Q.shape == (2, 2)
    assert est.on_boundary and est.boundary_directions()["Q"].shape == (2, 1)


def test_too_few_lags_are_reported_as_fixable():
    # Three states, one output: lags 0..1 cannot separate a diagonal Q; lags 0..3 can.
    model = LinearModel(np.diag([0.9, 0.5, -0.3]) + np.diag([0.2, 0.2], 1), [[1.0, 0.0, 0.0]])
    C = theoretical_autocovariance(
        model, np.diag([0.3, 0.2, 0.1]), [[1.0]], filter_gain=np.zeros((3, 1)), n_lags=2
    )
    with pytest.raises(
        IdentifiabilityError,
        match=r"Fix \(each checked to be identifiable\): more lags \(n_lags=4\)",
    ):
        estimate_cm_from_autocovariance(
            model, C, filter_gain=np.zeros((3, 1)), structure=NoiseStructure(Q="diagonal")
        )


def test_known_entries_and_basis_structures_recover_truth(two_state):
    model, Q, R = two_state
    L = steady_state_gain(model, np.eye(2), np.eye(2)).filter_gain
    C = theoretical_autocovariance(model, Q, R, filter_gain=L, n_lags=3)
    known = NoiseStructure(Q=np.array([[np.nan, 0.1], [0.1, np.nan]]), R="full")
    est = estimate_cm_from_autocovariance(model, C, filter_gain=L, structure=known)
    assert np.allclose(est.Q, Q, rtol=1e-10) and np.allclose(est.R, R, rtol=1e-10)
    assert est.parameter_names == ("Q[0,0]", "Q[1,1]", "R[0,0]", "R[1,0]", "R[1,1]")
    basis = np.array([[[1.0, 0.25], [0.25, 0.0]], [[0.0, 0.0], [0.0, 1.0]]])  # Q = a*B0 + b*B1
    Q_b = 0.4 * basis[0] + 0.3 * basis[1]
    C_b = theoretical_autocovariance(model, Q_b, R, filter_gain=L, n_lags=3)
    est_b = estimate_cm_from_autocovariance(
        model, C_b, filter_gain=L, structure=NoiseStructure(Q=basis)
    )
    assert np.allclose(est_b.theta[:2], [0.4, 0.3], rtol=1e-10)


def test_noise_input_matrix_gives_one_parameter():
    """Constant-velocity model, Q = G var G^T with G = [dt^2/2, dt]: estimate var."""
    dt = 0.5
    model = LinearModel([[1.0, dt], [0.0, 1.0]], [[1.0, 0.0]], G=[[dt**2 / 2], [dt]])
    L = steady_state_gain(model, [[1.0]], [[1.0]]).filter_gain
    C = theoretical_autocovariance(model, [[0.3]], [[2.0]], filter_gain=L, n_lags=3)
    est = estimate_cm_from_autocovariance(model, C, filter_gain=L)
    assert est.Q.shape == (1, 1)
    assert np.isclose(est.Q[0, 0], 0.3, rtol=1e-9) and np.isclose(est.R[0, 0], 2.0, rtol=1e-9)


# --- the seed example (methods.md section 4) -------------------------------------------------

SEED_RUNS = 4000


@pytest.fixture(scope="module")
def seed_logs():
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 401, x0=[20.0], P0=[[0.1]], n_runs=SEED_RUNS, rng=20090706)
    return model, z


@pytest.mark.parametrize("gain", [0.2, 0.0])
def test_seed_example_means_are_unbiased(seed_logs, gain):
    model, z = seed_logs
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IndefiniteEstimateWarning)
        est = estimate(model, z, filter_gain=[[gain]], x0=[20.0], constraint="none")
    for values, truth in ((est.Q[:, 0, 0], 0.5), (est.R[:, 0, 0], 1.0)):
        se = values.std(ddof=1) / np.sqrt(SEED_RUNS)
        assert abs(values.mean() - truth) < 0.02  # the target
        assert abs(values.mean() - truth) < 5 * se  # the theory's: unbiased up to 5 standard errors


def test_seed_example_k02_is_near_efficient(seed_logs):
    """var / CRLB within [1 - 4 s, 1.15] where s = sqrt(2 / (M - 1)) is the relative
    standard error of a sample variance (CRLB 0.0088 / 0.0134 at N = 401)."""
    from filterpy_noisecov import cramer_rao_bound

    model, z = seed_logs
    est = estimate(model, z, filter_gain=[[0.2]], x0=[20.0], constraint="none")
    bound = cramer_rao_bound(model, 0.5, 1.0, 401).variances
    s = np.sqrt(2 / (SEED_RUNS - 1))
    for values, crlb in ((est.Q[:, 0, 0], bound[0]), (est.R[:, 0, 0], bound[1])):
        ratio = values.var(ddof=1) / crlb
        assert 1 - 4 * s < ratio <= 1.15


def test_batched_equals_per_run(seed_logs):
    model, z = seed_logs
    batch = estimate(model, z[:5], filter_gain=[[0.2]], x0=[20.0])
    for r in range(5):
        single = estimate(model, z[r], filter_gain=[[0.2]], x0=[20.0])
        assert np.allclose(batch.Q[r], single.Q, rtol=1e-12)
        assert np.allclose(batch.R[r], single.R, rtol=1e-12)


def test_consistency_as_n_grows(two_state):
    """RMSE of every parameter shrinks like 1/sqrt(N): from N = 2000 to 32000 the
    expected ratio is 4; 2 leaves room for the Monte Carlo error (50 runs)."""
    model, Q, R = two_state
    L = steady_state_gain(model, np.eye(2), np.eye(2)).filter_gain
    rmse = {}
    for n in (2000, 32000):
        z = simulate(model, Q, R, n, n_runs=50, rng=n)
        est = estimate(model, z, filter_gain=L, constraint="none")
        err = np.concatenate([(est.Q - Q).reshape(50, -1), (est.R - R).reshape(50, -1)], axis=1)
        rmse[n] = np.sqrt((err**2).mean(axis=0))
    assert np.all(rmse[32000] < rmse[2000] / 2)


# --- the PSD-constrained solution ---------------------------------------------------------


@pytest.fixture(scope="module")
def indefinite_problem():
    model = LinearModel([[0.95, 0.2], [0.0, 0.7]], [[1.0, 0.0], [0.0, 1.0]])
    Q = np.array([[0.05, 0.0], [0.0, 0.0]])  # singular truth: estimates often indefinite
    z = simulate(model, Q, 0.5 * np.eye(2), 300, n_runs=200, rng=3)
    return model, z


def test_psd_solution_matches_bounded_least_squares_for_diagonal_structures(indefinite_problem):
    model, z = indefinite_problem
    structure = NoiseStructure(Q="diagonal", R="diagonal")
    L = np.zeros((2, 2))
    with expect_warnings(BoundaryWarning, ShortLogWarning):  # a singular truth, 300 samples
        est = estimate(model, z, filter_gain=L, structure=structure)
    design = cm_design(model, L, est.n_lags, structure.resolve(2, 2))
    active = np.nonzero(est.constraint_active)[0]
    assert active.size > 10
    for r in active:
        b = (est.sample_autocovariance[r] - design.offset).ravel()
        ref = lsq_linear(design.matrix, b, bounds=(0, np.inf), method="bvls", tol=1e-14).x
        assert np.allclose(est.theta[r], ref, rtol=1e-7, atol=1e-8 * np.abs(ref).max())
    assert np.all(np.diagonal(est.Q, axis1=1, axis2=2) >= 0) and np.all(est.converged)


def test_psd_solution_is_optimal_for_full_structures(indefinite_problem):
    model, z = indefinite_problem
    L = np.zeros((2, 2))
    with expect_warnings(BoundaryWarning, ShortLogWarning):  # a singular truth, 300 samples
        est = estimate(model, z, filter_gain=L)
    assert np.array_equal(est.on_boundary, est.constraint_active)
    resolved = NoiseStructure().resolve(2, 2)
    design = cm_design(model, L, est.n_lags, resolved)
    active = np.nonzero(est.constraint_active)[0]
    assert active.size > 10
    # PSD up to the round-off of an eigendecomposition (~1e-16 relative)
    assert np.all(np.linalg.eigvalsh(est.Q) >= -1e-14 * np.abs(est.Q).max())
    assert np.all(np.linalg.eigvalsh(est.R) >= -1e-14 * np.abs(est.R).max())
    for r in active[:15]:
        b = (est.sample_autocovariance[r] - design.offset).ravel()

        def objective(theta, b=b):
            return float(np.sum((design.matrix @ theta - b) ** 2))

        # Clipped unconstrained answer: feasible, never better.
        clipped = np.concatenate(
            [
                resolved.Q.parameters(project_psd(est.Q_unconstrained[r])),
                resolved.R.parameters(project_psd(est.R_unconstrained[r])),
            ]
        )
        assert objective(est.theta[r]) <= objective(clipped) * (1 + 1e-9)

        # Independent optimum: Cholesky-factor parametrisation (PSD by construction).
        def chol_objective(x, b=b):
            Lq = np.array([[x[0], 0], [x[1], x[2]]])
            Lr = np.array([[x[3], 0], [x[4], x[5]]])
            Qm, Rm = Lq @ Lq.T, Lr @ Lr.T
            theta = np.array([Qm[0, 0], Qm[1, 0], Qm[1, 1], Rm[0, 0], Rm[1, 0], Rm[1, 1]])
            return objective(theta)

        best = min(
            minimize(chol_objective, x0, method="BFGS", options={"gtol": 1e-12}).fun
            for x0 in np.random.default_rng(r).standard_normal((4, 6)) * 0.5
        )
        assert objective(est.theta[r]) <= best * (1 + 1e-6) + 1e-14


def test_psd_equals_unconstrained_when_feasible(seed_logs):
    model, z = seed_logs
    est = estimate(model, z[:50], filter_gain=[[0.2]], x0=[20.0])
    assert not est.constraint_active.any()
    assert np.array_equal(est.Q, est.Q_unconstrained)


def test_unconstrained_indefinite_warns(indefinite_problem):
    model, z = indefinite_problem
    with expect_warnings(IndefiniteEstimateWarning, ShortLogWarning) as caught:
        est = estimate(model, z, filter_gain=np.zeros((2, 2)), constraint="none")
    assert any(
        re.search(r"indefinite in \d+ of 200 run\(s\).*constraint='psd'", str(w.message))
        for w in caught
    )
    assert np.any(est.min_eigenvalues[:, 0] < 0)


# --- result object, purity, errors ---------------------------------------------------------


def test_result_is_immutable_and_serialisable(two_state):
    model, Q, R = two_state
    z = simulate(model, Q, R, 3000, rng=1)
    est = estimate(model, z, Q0=np.eye(2), R0=np.eye(2))
    with pytest.raises(ValueError, match="read-only"):
        est.Q[0, 0] = 1.0
    with pytest.raises(AttributeError):
        est.Q = Q  # type: ignore[misc]
    with pytest.raises(TypeError):
        est.options["n_lags"] = 5  # type: ignore[index]
    data = json.loads(json.dumps(est.to_dict()))
    assert data["method"] == "cm" and np.allclose(data["Q"], est.Q)
    assert data["identifiability"]["rank"] == 6
    text = est.summary()
    assert "cm (steady-state gain of Q0, R0)" in text and "Q[1,0]" in text and "rank 6/6" in text
    assert "refine=True re-estimates" in text  # one pass from guesses says what would help
    assert est.options["gain"] == "steady-state gain of Q0, R0"
    assert est.sample_autocovariance.shape == (est.n_lags, 2, 2)


def test_estimation_does_not_modify_inputs(two_state):
    model, Q, R = two_state
    z = readonly_copy(simulate(model, Q, R, 500, rng=2))
    Q0, R0, x0 = readonly_copy(np.eye(2)), readonly_copy(np.eye(2)), readonly_copy([1.0, 2.0])
    snapshot = [a.copy() for a in (z, Q0, R0, x0)]
    estimate(model, z, Q0=Q0, R0=R0, x0=x0)
    for before, after in zip(snapshot, (z, Q0, R0, x0), strict=True):
        assert np.array_equal(before, after)


def test_estimation_is_deterministic(two_state):
    model, Q, R = two_state
    z = simulate(model, Q, R, 500, rng=2)
    a = estimate(model, z, Q0=np.eye(2), R0=np.eye(2))
    b = estimate(model, z, Q0=np.eye(2), R0=np.eye(2))
    assert np.array_equal(a.Q, b.Q) and np.array_equal(a.R, b.R)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({}, ModelError, "pass filter_gain .* or both Q0 and R0"),
        ({"filter_gain": [[0.2]], "Q0": 1.0, "R0": 1.0}, ModelError, "not both"),
        ({"filter_gain": [[1.5]]}, UnstableFilterError, r"rho\(F - K_p H\) = 0.45|unstable"),
        ({"filter_gain": [[2.5]]}, UnstableFilterError, r"rho\(F - K_p H\) = 1.35 >= 1"),
        (
            {"Q0": [[1.0, 0.0], [0.0, 1.0]], "R0": 1.0},
            DimensionError,
            r"Q0 has shape \(2, 2\) but should be \(1, 1\)",
        ),
        ({"Q0": -1.0, "R0": 1.0}, ValueError, "Q0 must be positive semidefinite"),
        (
            {"filter_gain": [[0.2]], "n_lags": 300},
            DataError,
            "too few samples for the lags: 401 samples",
        ),
        (
            {"filter_gain": [[0.2]], "n_lags": 0},
            DimensionError,
            "n_lags must be a positive integer",
        ),
        (
            {"filter_gain": [[0.2]], "burn_in": -3},
            DimensionError,
            "burn_in must be a non-negative integer",
        ),
        (
            {"filter_gain": [[0.2]], "constraint": "clip"},
            ModelError,
            "constraint must be 'psd' or 'none'",
        ),
        ({"filter_gain": [[0.2]], "rank_rtol": 2.0}, ModelError, r"rank_rtol must be in \(0, 1\)"),
        ({"filter_gain": [[0.2]], "method": "magic"}, ModelError, "method must be one of"),
    ],
)
def test_estimate_errors(seed_model, kwargs, error, message):
    z = simulate(seed_model, 0.5, 1.0, 401, rng=0)
    if kwargs.get("filter_gain") == [[1.5]]:
        # 0.9 * (1 - 1.5) = -0.45: stable, so this one must succeed
        assert estimate(seed_model, z, **kwargs).Q.shape == (1, 1)
        return
    with pytest.raises(error, match=message):
        estimate(seed_model, z, **kwargs)


def test_k0_on_unstable_f_is_refused():
    model = LinearModel([[1.02]], [[1.0]])
    with pytest.raises(
        UnstableFilterError, match=r"the K = 0 predictor needs a stable F, but rho\(F\) = 1.02"
    ):
        estimate(model, np.ones((100, 1)), filter_gain=[[0.0]])
    # a stabilising gain works on the same unstable model
    z = simulate(model, 0.5, 1.0, 2000, rng=1)
    est = estimate(model, z, Q0=1.0, R0=1.0)
    assert est.Q.shape == (1, 1)


def test_nan_measurements_are_missing_samples(seed_model):
    z = simulate(seed_model, 0.5, 1.0, 20_000, rng=0)
    z[17] = np.nan
    est = estimate(seed_model, z, filter_gain=[[0.2]])
    assert any("19999 of 20000 measurement entries observed" in n for n in est.notes)
    assert np.all(np.abs(est.theta - [0.5, 1.0]) < 4 * est.standard_errors)
    z[18] = np.inf
    with pytest.raises(DataError, match="infinite value"):
        estimate(seed_model, z, filter_gain=[[0.2]])


def test_continuous_time_is_refused():
    model = LinearModel([[-1.0]], [[1.0]], dt=0.0)
    with pytest.raises(
        ModelError, match=r"continuous time.*correlation method needs a discrete-time model"
    ):
        estimate(model, np.ones((100, 1)), filter_gain=[[0.1]])


def test_autocovariance_shape_errors(seed_model):
    with pytest.raises(DimensionError, match=r"autocovariance has shape \(2, 2\) but should be"):
        estimate_cm_from_autocovariance(seed_model, np.ones((2, 2)), filter_gain=[[0.2]])


@pytest.mark.parametrize("gain", [None, [[0.3]], [[0.0]]], ids=["Q0,R0", "given", "K=0"])
def test_a_fully_known_Q_leaves_R_identifiable_and_unbiased(gain):
    """With every entry of Q known only R's columns are in the design: its direct terms (R at
    lag 0) must be there too (they were dropped when no Q column came first)."""
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 3000, n_runs=200, rng=21)
    start = {"Q0": 0.5, "R0": 1.0} if gain is None else {"filter_gain": gain}
    est = estimate(model, z, structure=NoiseStructure(Q=[[0.5]]), **start)
    R = est.entries[:, 0]
    assert abs(R.mean() - 1.0) < 4 * R.std(ddof=1) / np.sqrt(200)
    reported = np.sqrt(np.mean(est.standard_errors[:, 0] ** 2))
    assert abs(reported / R.std(ddof=1) - 1) < 0.25
