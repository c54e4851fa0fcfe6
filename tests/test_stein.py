"""The blocked real-Schur Stein kernel, the lag reduction, the shared QR and the burn-in
search, each against a dense, obviously correct reference computed here."""

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from filterpy_noisecov import LinearModel, _autocovariance, _stein, steady_state_gain
from filterpy_noisecov._autocovariance import AutocovarianceMap
from filterpy_noisecov._gain import burn_in_for
from filterpy_noisecov._identifiability import ScaledQR, factored_rank_test, rank_test
from filterpy_noisecov._linalg import SchurForm, symmetric_basis
from filterpy_noisecov._stein import RealSchurStein, diagonal_blocks
from filterpy_noisecov.estimators._design import observability_index
from filterpy_noisecov.testing.strategies import build_stable_matrix


def kron_stein(A, W):
    """``vec X = (I - A (x) A)^-1 vec W``: the Stein solution by brute force."""
    n = A.shape[0]
    return np.linalg.solve(np.eye(n * n) - np.kron(A, A), W.reshape(-1)).reshape(n, n)


def repeated_eigenvalues(n, rng):
    """A stable matrix with a repeated complex pair, a Jordan block and a repeated real
    eigenvalue (as many of them as fit in ``n``), in a random orthogonal basis."""
    blocks = [np.array([[0.6, 0.5], [-0.5, 0.6]])] * 2 + [np.array([[0.7, 1.0], [0.0, 0.7]])]
    blocks += [np.array([[-0.4]])] * 2
    blocks *= 1 + n // 7
    diag = scipy.linalg.block_diag(*blocks)[:n, :n]
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return Q @ diag @ Q.T


def real_schur(A):
    T, U = scipy.linalg.schur(A, output="real")
    return RealSchurStein(T, U)


@pytest.fixture
def small_blocks(monkeypatch):
    """Force several blocks of right-hand sides and several panels even at small n."""
    monkeypatch.setattr(_stein, "STEIN_BLOCK_BYTES", 8 * 3 * 3 * 2)
    monkeypatch.setattr(_stein, "PANEL_COLUMNS", 2)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 6), st.integers(0, 2**32 - 1), st.booleans())
def test_real_schur_stein_matches_kronecker(n, seed, repeated):
    rng = np.random.default_rng(seed)
    A = repeated_eigenvalues(n, rng) if repeated else build_stable_matrix(rng, n, 0.97)
    W = rng.standard_normal((3, n, n))
    W[1] = W[1] + W[1].T  # symmetric and general right-hand sides
    X = real_schur(A).solve(W)
    for w, x in zip(W, X, strict=True):
        ref = kron_stein(A, w)
        assert np.allclose(x, ref, rtol=1e-10, atol=1e-11 * np.abs(ref).max())


@pytest.mark.parametrize("n", [1, 2, 3, 5, 9, 16, 33])
def test_real_schur_stein_matches_scipy_and_old_complex_form(n, small_blocks):
    rng = np.random.default_rng(n)
    for A in (build_stable_matrix(rng, n, 0.98), repeated_eigenvalues(n, rng)):
        W = rng.standard_normal((4, n, n))
        W = W + np.swapaxes(W, 1, 2)
        X = SchurForm(A).solve_stein(W)  # blocks of right-hand sides and small panels
        for w, x in zip(W, X, strict=True):
            ref = scipy.linalg.solve_discrete_lyapunov(A, w, method="direct")
            # Chains of repeated eigenvalues make X ill-conditioned: the residual is the
            # tight check, the distance to the reference only as tight as its conditioning.
            assert np.allclose(x, ref, rtol=1e-7, atol=1e-8 * np.abs(ref).max())
            assert np.allclose(x, A @ x @ A.T + w, atol=1e-11 * np.abs(x).max())


def test_diagonal_blocks_find_complex_pairs():
    A = scipy.linalg.block_diag([[0.5, 0.3], [-0.3, 0.5]], [[0.2]], [[0.1, 1.0], [-0.2, 0.1]])
    T, _ = scipy.linalg.schur(A, output="real")
    assert sorted(size for _, size in diagonal_blocks(T)) == [1, 2, 2]
    assert sum(size for _, size in diagonal_blocks(T)) == 5


def dense_lags(model, L, n_lags, Q, R):
    """``C[j]`` of one ``(Q, R)`` from the Kronecker Stein solution, written out."""
    F, H, G = model.F, model.H, model.G
    Kp = F @ L
    Fbar = F - Kp @ H
    P = kron_stein(Fbar, G @ Q @ G.T + Kp @ R @ Kp.T)
    out = [H @ P @ H.T + R]
    for j in range(1, n_lags):
        power = np.linalg.matrix_power(Fbar, j)
        out.append(H @ power @ P @ H.T - H @ np.linalg.matrix_power(Fbar, j - 1) @ Kp @ R)
    return np.array(out)


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 5), st.integers(1, 3), st.integers(0, 2**32 - 1), st.integers(1, 4))
def test_lag_blocks_match_dense_reference(n, p, seed, n_lags):
    rng = np.random.default_rng(seed)
    H = rng.standard_normal((p, n))
    model = LinearModel(build_stable_matrix(rng, n, 0.95), H)
    L = steady_state_gain(model, np.eye(n), np.eye(p)).filter_gain
    mapping = AutocovarianceMap(model, L, n_lags)
    basis_q, _ = symmetric_basis(n)
    basis_r, _ = symmetric_basis(p)
    dense_q = rng.standard_normal((2, n, n))  # not sparse: the general source path
    process = np.concatenate([basis_q, dense_q + np.swapaxes(dense_q, 1, 2)])
    C_Q, C_R = mapping(process, basis_r)
    for q, c in zip(process, C_Q, strict=True):
        ref = dense_lags(model, L, n_lags, q, np.zeros((p, p)))
        assert np.allclose(c, ref, rtol=1e-9, atol=1e-10 * max(np.abs(ref).max(), 1e-300))
    for r, c in zip(basis_r, C_R, strict=True):
        ref = dense_lags(model, L, n_lags, np.zeros((n, n)), r)
        assert np.allclose(c, ref, rtol=1e-9, atol=1e-10 * np.abs(ref).max())


def test_blocked_lags_equal_one_block(monkeypatch):
    rng = np.random.default_rng(3)
    n, p = 9, 3
    model = LinearModel(build_stable_matrix(rng, n, 0.97), rng.standard_normal((p, n)))
    L = steady_state_gain(model, np.eye(n), np.eye(p)).filter_gain
    basis_q, _ = symmetric_basis(n)
    basis_r, _ = symmetric_basis(p)
    whole, bounds = AutocovarianceMap(model, L, 3).stacked(basis_q, basis_r)
    monkeypatch.setattr(_stein, "STEIN_BLOCK_BYTES", 8 * n * n * 4)
    monkeypatch.setattr(_stein, "PANEL_COLUMNS", 3)
    blocked, bounds_b = AutocovarianceMap(model, L, 3).stacked(basis_q, basis_r)
    assert np.allclose(blocked, whole, rtol=1e-12, atol=1e-14 * np.abs(whole).max())
    assert np.allclose(bounds_b, bounds, rtol=1e-12)


def test_sparse_sources_equal_dense_products():
    rng = np.random.default_rng(4)
    factor = rng.standard_normal((5, 3))
    basis, _ = symmetric_basis(3)
    sparse = _autocovariance._schur_sources(factor, basis)
    dense = np.einsum("ia,rab,cb->cir", factor, basis, factor)
    assert np.allclose(sparse, dense, rtol=1e-14, atol=1e-14)
    full = rng.standard_normal((2, 3, 3))
    assert np.allclose(
        _autocovariance._schur_sources(factor, full),
        np.einsum("ia,rab,cb->cir", factor, full, factor),
        rtol=1e-13,
    )


@pytest.mark.parametrize("shape", [(40, 5), (7, 7), (200, 30)])
def test_scaled_qr_solves_least_squares(shape):
    rng = np.random.default_rng(shape[1])
    A = rng.standard_normal(shape) * np.logspace(-3, 3, shape[1])
    rhs = rng.standard_normal((3, shape[0]))
    norms = np.linalg.norm(A, axis=0)
    theta = ScaledQR.of(A, norms).solve(rhs)
    ref = np.linalg.lstsq(A / norms, rhs.T, rcond=None)[0].T  # in the scaled coordinates
    assert np.allclose(theta * norms, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    report, factor = factored_rank_test(
        A, tuple("abcdefghijklmnopqrstuvwxyz0123"[: shape[1]]), 1e-9
    )
    sing = np.linalg.svd(A / norms, compute_uv=False)
    assert factor is not None and report.identifiable and report.rank == shape[1]
    assert np.allclose(report.singular_values, sing, rtol=1e-12, atol=1e-14 * sing[0])
    assert np.isclose(report.condition_number, sing[0] / sing[-1], rtol=1e-10)


def test_rank_deficient_design_keeps_the_svd_null_space():
    rng = np.random.default_rng(5)
    A = rng.standard_normal((30, 4))
    A[:, 3] = A[:, 0] - 2 * A[:, 1]
    report, factor = factored_rank_test(A, ("a", "b", "c", "d"), 1e-9)
    assert factor is None and report.rank == 3 and not report.identifiable
    assert np.allclose(A @ report.null_space, 0.0, atol=1e-12)
    assert rank_test(A, ("a", "b", "c", "d"), 1e-9).rank == 3


def svd_burn_in(closed_loop, n_samples, decay=0.01, cap=None):
    """The burn-in search with the SVD norm at every candidate (the former kernel)."""
    limit = int(0.1 * n_samples) if cap is None else int(cap)
    n = closed_loop.shape[0]
    if n == 0 or limit <= 0 or decay >= 1.0:
        return 0
    squares = [closed_loop]
    while np.linalg.norm(squares[-1], 2) > decay and 2 ** (len(squares) - 1) < limit:
        squares.append(squares[-1] @ squares[-1])
    high = 2 ** (len(squares) - 1)
    if np.linalg.norm(squares[-1], 2) > decay:
        return limit
    low, low_power = (high // 2, squares[-2]) if len(squares) > 1 else (0, np.eye(n))
    for j in range(len(squares) - 2, -1, -1):
        middle = low + 2**j
        if middle < high:
            power = low_power @ squares[j]
            if np.linalg.norm(power, 2) <= decay:
                high = middle
            else:
                low, low_power = middle, power
    return int(min(high, limit))


@settings(max_examples=80, deadline=None)
@given(
    st.integers(1, 12),
    st.integers(0, 2**32 - 1),
    st.sampled_from([0.3, 0.9, 0.99, 0.999]),
    st.sampled_from([0.01, 1e-6]),
)
def test_burn_in_equals_the_svd_search(n, seed, radius, decay):
    rng = np.random.default_rng(seed)
    A = build_stable_matrix(rng, n, radius)
    for n_samples, cap in ((10_000, None), (0, 2000), (50, None)):
        got = burn_in_for(A, n_samples, decay=decay, cap=cap)
        assert got == svd_burn_in(A, n_samples, decay, cap)


def test_burn_in_is_the_smallest_step_for_normal_matrices():
    A = np.diag([0.9, -0.5, 0.2])
    want = next(b for b in range(1, 200) if np.linalg.norm(np.linalg.matrix_power(A, b), 2) <= 0.01)
    assert burn_in_for(A, 10_000) == want == 44


@pytest.mark.parametrize("condition", [1e2, 1e5, 1e8])
def test_both_factorisations_agree_with_the_svd(condition):
    rng = np.random.default_rng(int(np.log10(condition)))
    U, _ = np.linalg.qr(rng.standard_normal((120, 12)))
    V, _ = np.linalg.qr(rng.standard_normal((12, 12)))
    A = (U * np.logspace(0, -np.log10(condition), 12)) @ V.T
    norms = np.linalg.norm(A, axis=0)
    rhs = rng.standard_normal((2, 120))
    ref = np.linalg.lstsq(A / norms, rhs.T, rcond=None)[0].T
    sing = np.linalg.svd(A / norms, compute_uv=False)
    report, factor = factored_rank_test(A, tuple("abcdefghijkl"), 1e-9)
    assert factor is not None
    assert (factor.q is None) == (sing[0] / sing[-1] > 1e6)  # Householder past CholeskyQR2
    for qr in (factor, ScaledQR.of(A, norms, householder=True)):
        theta = qr.solve(rhs) * norms
        assert np.allclose(theta, ref, rtol=1e-14 * condition, atol=1e-15 * condition)
    assert np.allclose(report.singular_values, sing, rtol=0, atol=1e-14 * sing[0])


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 8), st.integers(1, 3), st.integers(0, 2**32 - 1), st.booleans())
def test_observability_index_is_the_first_full_rank_stack(n, p, seed, repeated):
    rng = np.random.default_rng(seed)
    F = np.diag(rng.choice([0.5, 0.9], n)) if repeated else rng.standard_normal((n, n))
    model = LinearModel(F, rng.standard_normal((p, n)))
    blocks = [model.H]
    for _ in range(n - 1):
        blocks.append(blocks[-1] @ model.F)
    stacked = np.vstack(blocks)
    ranks = [np.linalg.matrix_rank(stacked[: nu * p]) for nu in range(1, n + 1)]
    want = next((nu for nu, r in enumerate(ranks, start=1) if r == n), None)
    assert observability_index(model) == want
