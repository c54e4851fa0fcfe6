import numpy as np
import pytest
import scipy.linalg
from hypothesis import given
from hypothesis import strategies as st

from filterpy_noisecov.testing.internals import SchurForm, project_psd, psd_factor, symmetric_basis
from filterpy_noisecov.testing.strategies import build_stable_matrix


@given(st.integers(1, 7), st.integers(0, 2**32 - 1))
def test_stein_solve_matches_scipy(n, seed):
    rng = np.random.default_rng(seed)
    A = build_stable_matrix(rng, n, 0.97)
    W = rng.standard_normal((3, n, n))
    W = W + np.swapaxes(W, 1, 2)
    X = SchurForm(A).solve_stein(W)
    for w, x in zip(W, X, strict=True):
        ref = scipy.linalg.solve_discrete_lyapunov(A, w)
        assert np.allclose(x, ref, rtol=1e-9, atol=1e-10 * np.abs(ref).max())
        assert np.allclose(x, A @ x @ A.T + w, atol=1e-9 * np.abs(x).max())


@given(st.integers(1, 6), st.integers(0, 2**32 - 1), st.booleans())
def test_recursion_matches_python_loop(n, seed, unstable):
    rng = np.random.default_rng(seed)
    A = build_stable_matrix(rng, n, 1.05 if unstable else 0.95)
    drive = rng.standard_normal((2, 60, n))
    x0 = rng.standard_normal((2, n))
    got = SchurForm(A).recursion(drive, x0)
    want = np.empty_like(got)
    x = x0.copy()
    for k in range(60):
        want[:, k] = x
        x = x @ A.T + drive[:, k]
    assert np.allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


def test_recursion_handles_defective_matrix():
    A = np.array([[0.9, 1.0], [0.0, 0.9]])  # Jordan block: not diagonalisable
    drive = np.zeros((30, 2))
    got = SchurForm(A).recursion(drive, np.array([0.0, 1.0]))
    want = np.array([np.linalg.matrix_power(A, k) @ [0.0, 1.0] for k in range(30)])
    assert np.allclose(got, want, rtol=1e-12)


def test_symmetric_basis_spans_symmetric_matrices():
    basis, pairs = symmetric_basis(3)
    assert len(pairs) == 6
    S = np.array([[1.0, 2, 3], [2, 4, 5], [3, 5, 6]])
    coeffs = [S[i, j] for i, j in pairs]
    assert np.array_equal(np.tensordot(coeffs, basis, 1), S)


def test_project_psd_and_factor():
    S = np.array([[1.0, 2.0], [2.0, 1.0]])  # eigenvalues 3, -1
    P = project_psd(S)
    assert np.allclose(P, [[1.5, 1.5], [1.5, 1.5]])
    Fct = psd_factor(P)
    assert np.allclose(Fct @ Fct.T, P)


@pytest.mark.parametrize("n", [0])
def test_empty_schur(n):
    s = SchurForm(np.zeros((n, n)))
    assert s.solve_stein(np.zeros((1, n, n))).shape == (1, n, n)
