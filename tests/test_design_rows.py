"""The CM least squares on lag 0's merged duplicate rows and the rank test's deferred
singular values, each against a direct reference on the full (unmerged) design."""

import copy
import dataclasses
import pickle
import warnings

import numpy as np
import pytest
import scipy.linalg

from filterpy_noisecov import (
    LinearModel,
    NoiseStructure,
    estimate_cm,
    simulate,
    steady_state_gain,
)
from filterpy_noisecov._identifiability import (
    DeferredSpectrumReport,
    ScaledQR,
    condition_bound,
    factored_rank_test,
    merged_rows,
)
from filterpy_noisecov._model import resolve_noise_structure
from filterpy_noisecov._result import IdentifiabilityReport
from filterpy_noisecov.estimators._design import cm_design, default_n_lags, lag_zero_block
from filterpy_noisecov.testing.strategies import build_stable_matrix

#: (n, p, noise inputs, R structure): full R with p >= 2, diagonal, one known entry.
CASES = [
    (2, 2, 2, "full"),
    (3, 2, 3, "diagonal"),
    (4, 3, 2, "full"),
    (5, 3, 5, "known"),
    (6, 4, 3, "full"),
    (3, 1, 3, "full"),
]


def _case(n, p, m, r_kind, seed=0):
    rng = np.random.default_rng(seed + 10 * n + p)
    G = rng.standard_normal((n, m))
    model = LinearModel(build_stable_matrix(rng, n, 0.85), rng.standard_normal((p, n)), G=G)
    Q = np.diag(rng.uniform(0.3, 1.0, m))
    R = np.diag(rng.uniform(0.3, 1.0, p))
    if p >= 2:
        R[0, 1] = R[1, 0] = 0.1
    if r_kind == "known":
        r_kind = np.full((p, p), np.nan)
        r_kind[0, 1] = r_kind[1, 0] = 0.1
    structure = NoiseStructure(Q="diagonal", R=r_kind)
    return model, Q, R, structure


def _design(model, structure, gain):
    resolved = resolve_noise_structure(structure, model.n_noise, model.n_outputs)
    return cm_design(model, gain, default_n_lags(model), resolved)


def _symmetric_projection(p, n_rows):
    """The merging operator as an explicit matrix: orthonormal rows ``(e_ij + e_ji)/sqrt 2``
    (``e_ii`` on the diagonal) for ``i <= j`` in ``triu_indices`` order, then the identity."""
    upper = np.triu_indices(p)
    S = np.zeros((len(upper[0]) + n_rows - p * p, n_rows))
    for row, (i, j) in enumerate(zip(*upper, strict=True)):
        weight = 1.0 if i == j else np.sqrt(0.5)
        S[row, i * p + j] += weight
        S[row, j * p + i] += weight if i != j else 0.0
    S[len(upper[0]) :, p * p :] = np.eye(n_rows - p * p)
    return S


@pytest.mark.parametrize("p", [2, 3, 5])
def test_merged_rows_is_an_orthonormal_projection_holding_the_design(p):
    rng = np.random.default_rng(p)
    n_rows = 3 * p * p
    S = _symmetric_projection(p, n_rows)
    assert np.allclose(S @ S.T, np.eye(len(S)), atol=1e-15)
    rhs = rng.standard_normal((4, n_rows))
    assert np.allclose(merged_rows(rhs, p), rhs @ S.T, rtol=1e-15, atol=1e-15)
    assert merged_rows(rhs, 0) is rhs
    # a design whose lag-0 block is symmetric lies in the range of S^T
    block = rng.standard_normal((p, p, 6))
    rest = rng.standard_normal((n_rows - p * p, 6))
    A = np.concatenate([(block + block.transpose(1, 0, 2)).reshape(p * p, 6), rest])
    assert np.allclose(S.T @ (S @ A), A, atol=1e-14)


@pytest.mark.parametrize("case", CASES)
def test_the_merged_factor_solves_the_unmerged_least_squares(case):
    model, Q, R, structure = _case(*case)
    gain = steady_state_gain(model, Q, R).filter_gain
    design = _design(model, structure, gain)
    p = model.n_outputs
    A = design.matrix
    assert design.factor is not None and design.factor.symmetric_block == lag_zero_block(p)
    lag0 = A[: p * p].reshape(p, p, -1)
    assert np.allclose(lag0, lag0.transpose(1, 0, 2), rtol=1e-14, atol=1e-15)  # duplicates
    rng = np.random.default_rng(p)
    rhs = rng.standard_normal((3, A.shape[0]))  # not symmetric at lag 0: any data
    ref = np.linalg.lstsq(A, rhs.T, rcond=None)[0].T
    got = design.factor.solve(rhs)
    assert np.allclose(got, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    for householder in (False, True):
        norms = np.linalg.norm(A, axis=0)
        factor = ScaledQR.of(A, norms, householder=householder, symmetric_block=p)
        assert np.allclose(factor.solve(rhs), ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("case", CASES)
def test_the_rank_report_is_that_of_the_unmerged_design(case):
    model, Q, R, structure = _case(*case)
    gain = steady_state_gain(model, Q, R).filter_gain
    design = _design(model, structure, gain)
    A = design.matrix
    sing = np.linalg.svd(A / np.linalg.norm(A, axis=0), compute_uv=False)
    report = design.identifiability
    assert report.identifiable and report.rank == A.shape[1]
    assert np.allclose(report.singular_values, sing, rtol=1e-12, atol=1e-14 * sing[0])
    assert np.isclose(report.condition_number, sing[0] / sing[-1], rtol=1e-10)
    unmerged, _ = factored_rank_test(A, design.structure.names, 1e-9)
    assert np.allclose(report.singular_values, unmerged.singular_values, rtol=1e-12)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("batched", [False, True])
def test_estimates_equal_lstsq_on_the_unmerged_design(case, batched):
    model, Q, R, structure = _case(*case)
    gain = steady_state_gain(model, Q, R).filter_gain
    if batched:
        z = np.stack([simulate(model, Q, R, 1500, rng=s) for s in range(3)])
    else:
        z = simulate(model, Q, R, 3000, rng=7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # indefinite unconstrained estimates of short logs
        est = estimate_cm(model, z, filter_gain=gain, structure=structure, constraint="none")
    design = _design(model, structure, gain)
    C = np.asarray(est.sample_autocovariance).reshape(-1, *design.offset.shape)
    rhs = (C - design.offset).reshape(len(C), -1)
    ref = np.linalg.lstsq(design.matrix, rhs.T, rcond=None)[0].T
    theta = np.asarray(est.theta).reshape(len(C), -1)
    assert np.allclose(theta, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    fitted = (ref @ design.matrix.T).reshape(C.shape) + design.offset
    got = np.asarray(est.fitted_autocovariance).reshape(C.shape)
    assert np.allclose(got, fitted, rtol=1e-10, atol=1e-12 * np.abs(fitted).max())


def _triangular(rng, k, condition):
    U, _ = np.linalg.qr(rng.standard_normal((3 * k, k)))
    V, _ = np.linalg.qr(rng.standard_normal((k, k)))
    A = (U * np.logspace(0, -np.log10(condition), k)) @ V.T
    return np.triu(scipy.linalg.qr(A, mode="r")[0][:k])


@pytest.mark.parametrize("k", [1, 2, 7, 40])
@pytest.mark.parametrize("condition", [1.0, 1e3, 1e9])
def test_condition_bound_is_an_upper_bound(k, condition):
    rng = np.random.default_rng(k)
    r = _triangular(rng, k, condition)
    sing = np.linalg.svd(r, compute_uv=False)
    bound = condition_bound(r)
    assert bound >= sing[0] / sing[-1] * (1 - 1e-6)
    assert bound <= k * sing[0] / sing[-1] * (1 + 1e-6)  # and not far above it
    assert condition_bound(np.triu(np.ones((3, 3))) - np.diag([0.0, 0.0, 1.0])) == np.inf


def _design_with_condition(condition, shape=(60, 6), seed=0):
    rng = np.random.default_rng(seed)
    U, _ = np.linalg.qr(rng.standard_normal(shape))
    V, _ = np.linalg.qr(rng.standard_normal((shape[1], shape[1])))
    return (U * np.logspace(0, -np.log10(condition), shape[1])) @ V.T


@pytest.mark.parametrize("condition", [3.0, 1e4, 1e7])
def test_a_deferred_report_reads_like_the_eager_one(condition):
    A = _design_with_condition(condition)
    names = tuple("abcdef")
    report, factor = factored_rank_test(A, names, 1e-9)
    assert isinstance(report, DeferredSpectrumReport) and factor is not None
    sing = np.linalg.svd(A / np.linalg.norm(A, axis=0), compute_uv=False)
    assert report.identifiable and report.rank == 6 and report.null_space.shape == (6, 0)
    assert np.allclose(report.singular_values, sing, rtol=1e-14 * condition, atol=0)
    values = report.singular_values
    assert report.condition_number == float(values[0] / values[-1])
    assert np.isclose(report.condition_number, sing[0] / sing[-1], rtol=1e-14 * condition)
    with pytest.raises(dataclasses.FrozenInstanceError):
        report.rank = 3  # type: ignore[misc]
    for other in (pickle.loads(pickle.dumps(report)), copy.deepcopy(report), copy.copy(report)):
        assert type(other) is IdentifiabilityReport
        assert np.array_equal(other.singular_values, report.singular_values)
        assert other.condition_number == report.condition_number
        assert other.to_dict() == report.to_dict()
    replaced = dataclasses.replace(report, rtol=1e-8)
    assert np.array_equal(replaced.singular_values, report.singular_values)
    assert replaced.condition_number == report.condition_number and replaced.rtol == 1e-8
    assert repr(report).startswith("DeferredSpectrumReport(identifiable=True")


@pytest.mark.parametrize("condition", [5.0, 20.0])
@pytest.mark.parametrize("rtol", [1 / 4, 1 / 10, 1 / 40])
def test_rank_decisions_near_the_threshold_are_those_of_the_svd(condition, rtol):
    """Where the bound cannot settle the test, the singular values decide, as before."""
    A = _design_with_condition(condition, seed=int(condition))
    report, factor = factored_rank_test(A, tuple("abcdef"), rtol)
    sing = np.linalg.svd(A / np.linalg.norm(A, axis=0), compute_uv=False)
    assert report.identifiable == bool(np.all(sing > rtol * sing[0]))
    assert (factor is not None) == report.identifiable
    assert np.allclose(np.sort(report.singular_values)[::-1], sing, rtol=1e-12)
