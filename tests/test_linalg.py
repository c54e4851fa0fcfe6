import numpy as np
import pytest
import scipy.linalg
from hypothesis import given
from hypothesis import strategies as st

from filterpy_noisecov._identifiability import _upper_triangular_solve
from filterpy_noisecov._validation import root_mean_square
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


@pytest.mark.parametrize("order", ["C", "F"])
@pytest.mark.parametrize("transpose", [False, True])
def test_the_triangular_solve_is_scipys_bit_for_bit(order, transpose):
    """The least squares' direct LAPACK call gives exactly what scipy.linalg.solve_triangular
    gives (estimates must not change), and refuses a singular factor."""
    rng = np.random.default_rng(0)
    for k in (1, 3, 12):
        r = np.array(np.triu(rng.standard_normal((k, k))) + 3 * np.eye(k), order=order)
        b = rng.standard_normal((k, 4))
        expected = scipy.linalg.solve_triangular(
            r, b, trans="T" if transpose else "N", check_finite=False
        )
        assert np.array_equal(_upper_triangular_solve(r, b, transpose=transpose), expected)
    singular = np.array(np.triu(np.ones((3, 3))), order=order)
    singular[1, 1] = 0.0
    with pytest.raises(np.linalg.LinAlgError, match="singular"):
        _upper_triangular_solve(singular, np.ones((3, 1)), transpose=transpose)


@pytest.mark.parametrize("scale", [1.0, 1e100, 1e-100, 1e200, 1e-200])
def test_the_rms_is_the_same_for_contiguous_and_strided_logs(scale):
    """The RMS takes BLAS's dot product of a contiguous log and einsum's loop of a strided
    one (no copy): the two agree (1e+-100: both take their one-pass path), also where
    squares leave float64 (1e+-200: then it is scaled); NaN and infinity come through."""
    z = scale * np.random.default_rng(1).standard_normal((3, 5000, 4))
    strided = z[:, :, ::2]
    expected = float(np.sqrt(np.mean((strided / scale) ** 2))) * scale
    assert not strided.flags.c_contiguous
    assert root_mean_square(strided) == pytest.approx(expected, rel=1e-12)
    assert root_mean_square(np.ascontiguousarray(strided)) == pytest.approx(expected, rel=1e-12)
    assert not np.isfinite(root_mean_square(np.where(z > 0, np.inf, z)))
    with_nan = z.copy()
    with_nan[1, 2500, 3] = np.nan
    assert np.isnan(root_mean_square(with_nan))
