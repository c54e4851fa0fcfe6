"""Linear-algebra kernels shared by the estimators.

The two workhorses both rest on one Schur form of ``A``:

* :class:`SchurForm.solve_stein` solves many Stein (discrete Lyapunov)
  equations ``X = A X A^T + W``, on the real quasi-triangular form in blocks of
  right-hand sides (:mod:`filterpy_noisecov._stein`): ``O(n^3)`` per right-hand
  side and never an ``n^2 x n^2`` matrix.
* :class:`SchurForm.recursion` runs ``x[k+1] = A x[k] + d[k]`` over a whole log
  (or a batch of logs) with one first-order ``scipy.signal.lfilter`` per state,
  back-substituting the triangular coupling: no Python loop over samples.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.signal
from numpy.typing import NDArray

from ._stein import RealSchurStein, rhs_block_size

__all__ = [
    "BOUNDARY_RTOL",
    "ComplexArray",
    "FloatArray",
    "SchurForm",
    "boundary_mask",
    "inverse_and_logdet",
    "min_eigenvalues",
    "power_stack",
    "project_psd",
    "psd_factor",
    "right_multiply",
    "smallest_eigenvalues",
    "spectral_norms",
    "spectral_radius",
    "symmetric_basis",
]

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

#: Eigenvalues below this fraction of the matrix's scale count as zero (the PSD boundary).
BOUNDARY_RTOL = 1e-8


def symmetric_basis(size: int) -> tuple[FloatArray, tuple[tuple[int, int], ...]]:
    """Basis ``E_(i,j) = e_i e_j^T + e_j e_i^T`` (``e_i e_i^T`` on the diagonal).

    Returned in ``vech`` order (lower triangle, column by column) together with
    the ``(row, column)`` index of each element, so ``X = sum vech(X)_k E_k``.
    """
    pairs = tuple((i, j) for j in range(size) for i in range(j, size))
    basis = np.zeros((len(pairs), size, size))
    for k, (i, j) in enumerate(pairs):
        basis[k, i, j] = 1.0
        basis[k, j, i] = 1.0
    return basis, pairs


def right_multiply(series: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``series @ matrix`` for a ``(..., N, k)`` time series as one 2-D matrix product.

    numpy's stacked matmul loops over the leading axes with tiny products;
    flattening them first is an order of magnitude faster for batched logs.
    """
    flat = series.reshape(-1, series.shape[-1]) @ matrix
    return np.asarray(flat.reshape(*series.shape[:-1], matrix.shape[-1]))


def power_stack(left: FloatArray, matrix: FloatArray, count: int) -> FloatArray:
    """``left @ matrix^j`` for ``j = 0 .. count-1``, as a ``(count, *left.shape)`` stack.

    By doubling (``log2(count)`` products of stacks), not one product per power.
    """
    stack = np.asarray(left, dtype=np.float64)[None]
    power = np.asarray(matrix, dtype=np.float64)
    while len(stack) < count:
        with np.errstate(all="ignore"):  # a diverging power stays inf/NaN for the caller
            stack = np.concatenate([stack, stack @ power], axis=0)
            if len(stack) < count:
                power = power @ power
    return np.asarray(stack[:count])


def spectral_norms(stack: FloatArray) -> FloatArray:
    """Spectral norm of each matrix of a ``(k, a, b)`` stack (0 for empty matrices).

    A row or a column is its Euclidean length (no SVD), the common case for one output.
    """
    if stack.size == 0:
        return np.zeros(stack.shape[0])
    if min(stack.shape[-2:]) == 1:
        return np.asarray(np.sqrt(np.einsum("kab,kab->k", stack, stack)))
    return np.asarray(np.linalg.norm(stack, ord=2, axis=(1, 2)))


def spectral_radius(matrix: FloatArray) -> float:
    """Largest eigenvalue modulus of a square matrix (0 for an empty one)."""
    if matrix.size == 0:
        return 0.0
    return float(np.max(np.abs(np.linalg.eigvals(matrix))))


def project_psd(matrices: FloatArray) -> FloatArray:
    """Nearest (Frobenius) PSD matrix of each symmetric matrix in a stack."""
    if matrices.shape[-1] == 1:  # a variance: its positive part (what eigh gives, exactly)
        return np.asarray(np.maximum(matrices, 0.0), dtype=np.float64)
    sym = 0.5 * (matrices + np.swapaxes(matrices, -1, -2))
    eigval, eigvec = np.linalg.eigh(sym)
    clipped = (eigvec * np.maximum(eigval, 0.0)[..., None, :]) @ np.swapaxes(eigvec, -1, -2)
    return np.asarray(0.5 * (clipped + np.swapaxes(clipped, -1, -2)), dtype=np.float64)


def psd_factor(matrix: FloatArray) -> FloatArray:
    """A factor ``S`` with ``S S^T = matrix`` for a PSD (possibly singular) matrix."""
    eigval, eigvec = np.linalg.eigh(0.5 * (matrix + matrix.T))
    return np.asarray(eigvec * np.sqrt(np.maximum(eigval, 0.0)), dtype=np.float64)


def min_eigenvalues(matrices: FloatArray) -> FloatArray:
    """Smallest eigenvalue of each symmetric matrix in a stack (``(...,)``).

    Closed forms for 1 x 1 and 2 x 2 (the common small cases in batched
    recursions, where LAPACK's per-matrix overhead dominates).
    """
    sym = 0.5 * (matrices + np.swapaxes(matrices, -1, -2))
    size = sym.shape[-1]
    if size == 0:
        return np.zeros(sym.shape[:-2])
    if size == 1:
        return np.asarray(sym[..., 0, 0], dtype=np.float64)
    if size == 2:  # scaled by the largest entry, so squares cannot overflow
        top = np.abs(sym).max(axis=(-1, -2))
        unit = np.where(top > 0, top, 1.0)
        a, b, d = (sym[..., i, j] / unit for i, j in ((0, 0), (0, 1), (1, 1)))
        smallest = 0.5 * (a + d) - np.hypot(0.5 * (a - d), b)
        return np.asarray(smallest * unit, dtype=np.float64)
    return np.asarray(np.linalg.eigvalsh(sym)[..., 0], dtype=np.float64)


def smallest_eigenvalues(Q: FloatArray, R: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The smallest eigenvalue of each ``Q`` and ``R`` in two stacks, ``(..., 2)``, and the
    same relative to each matrix's largest entry (the test for "indefinite")."""
    smallest = np.stack([min_eigenvalues(Q), min_eigenvalues(R)], axis=-1)
    scale = np.stack(
        [np.abs(Q).max(axis=(-1, -2), initial=0.0), np.abs(R).max(axis=(-1, -2), initial=0.0)],
        axis=-1,
    )
    return smallest, smallest / np.maximum(scale, 1e-300)


def inverse_and_logdet(matrices: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Inverse, log-determinant and determinant sign of each matrix in a stack.

    Closed forms for 1 x 1 and 2 x 2 matrices (scaled by the largest entry, so the
    determinant cannot overflow); LAPACK otherwise. A singular or non-finite matrix
    gets a NaN inverse and sign 0, never an exception or a warning. Meant for small
    SPD matrices such as innovation covariances.
    """
    size = matrices.shape[-1]
    if size > 2:
        sign, logdet = np.linalg.slogdet(matrices)
        regular = (sign != 0) & np.isfinite(logdet)
        eye = np.broadcast_to(np.eye(size), matrices.shape)
        inv = np.linalg.inv(np.where(regular[..., None, None], matrices, eye))
        inv = np.where(regular[..., None, None], inv, np.nan)
        return np.asarray(inv), np.asarray(logdet), np.asarray(np.where(regular, sign, 0.0))
    with np.errstate(all="ignore"):
        inv, det = _small_inverse(matrices)
        fine = np.isfinite(det) & (det != 0)
        if np.all(fine) and np.all(np.isfinite(inv)):  # the hot path of the recursions
            return inv, np.log(np.abs(det)), np.sign(det)
        # Rare: singular, non-finite or beyond float64 unscaled; scale by the largest entry.
        unit = np.abs(matrices).max(axis=(-1, -2))
        unit = np.where((unit > 0) & np.isfinite(unit), unit, 1.0)
        inv, det = _small_inverse(matrices / unit[..., None, None])
        inv = inv / unit[..., None, None]
        logdet = np.log(np.abs(det)) + size * np.log(unit)
        regular = (det != 0) & np.isfinite(det) & np.all(np.isfinite(inv), axis=(-1, -2))
    inv = np.where(regular[..., None, None], inv, np.nan)
    return np.asarray(inv), np.asarray(logdet), np.asarray(np.where(regular, np.sign(det), 0.0))


def _small_inverse(matrices: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Closed-form inverse and determinant of a stack of 1 x 1 or 2 x 2 matrices."""
    if matrices.shape[-1] == 1:
        det = matrices[..., 0, 0]
        return np.asarray(1.0 / matrices), np.asarray(det)
    a, b = matrices[..., 0, 0], matrices[..., 0, 1]
    c, d = matrices[..., 1, 0], matrices[..., 1, 1]
    det = a * d - b * c
    adjugate = np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2)
    return np.asarray(adjugate / det[..., None, None]), np.asarray(det)


class SchurForm:
    """Schur forms of a real square matrix, reused by many solves: the complex one
    ``A = U T U^H`` (the recursions) and the real one in :attr:`real` (the Stein solves).

    Parameters
    ----------
    matrix : (n, n) array
        Real square matrix ``A``.
    """

    def __init__(self, matrix: FloatArray) -> None:
        self.matrix = np.asarray(matrix, dtype=np.float64)
        self.n = self.matrix.shape[0]
        T, U = scipy.linalg.schur(self.matrix, output="real")
        #: The real quasi-triangular form, for the Stein solves (no complex arithmetic).
        self.real = RealSchurStein(T, U)
        #: True when every eigenvalue is real, so all arithmetic stays real (faster).
        self.is_real = bool(np.all(np.diag(T, -1) == 0.0)) if self.n > 1 else True
        if not self.is_real:
            T, U = scipy.linalg.rsf2csf(T, U)
        dtype = np.float64 if self.is_real else np.complex128
        self.T: ComplexArray = np.asarray(T, dtype=dtype)
        self.U: ComplexArray = np.asarray(U, dtype=dtype)

    @property
    def eigenvalues(self) -> ComplexArray:
        """Eigenvalues of ``A`` (the diagonal of ``T``)."""
        return np.asarray(np.diag(self.T))

    def solve_stein(self, rhs: FloatArray) -> FloatArray:
        """Solve ``X = A X A^T + W`` for each ``W`` in a ``(m, n, n)`` stack.

        Requires ``|lambda_i lambda_j| != 1`` for all eigenvalue pairs (true when
        ``A`` is stable). Solved on the real Schur form in blocks of right-hand
        sides (see :mod:`filterpy_noisecov._stein`); the result is symmetrised.
        """
        rhs = np.asarray(rhs, dtype=np.float64)
        n = self.n
        if n == 0:
            return np.zeros_like(rhs)
        out = np.empty(rhs.shape)
        step = rhs_block_size(n, rhs.shape[0])
        for first in range(0, rhs.shape[0], step):
            X = self.real.solve(rhs[first : first + step])
            out[first : first + step] = 0.5 * (X + np.swapaxes(X, -1, -2))
        return out

    def recursion(self, drive: FloatArray, initial: FloatArray) -> FloatArray:
        """Run ``x[k+1] = A x[k] + d[k]`` from ``x[0] = initial``.

        Parameters
        ----------
        drive : (..., N, n) array
            Driving terms ``d[0], ..., d[N-1]`` (``d[N-1]`` is not used).
        initial : (..., n) array
            Initial states, broadcast against the leading axes of ``drive``.

        Returns
        -------
        (..., N, n) array
            The states ``x[0], ..., x[N-1]``.
        """
        drive = np.asarray(drive, dtype=np.float64)
        n_samples = drive.shape[-2]
        lead = drive.shape[:-2]
        if self.n == 0 or n_samples == 0:
            return np.zeros(drive.shape)
        U, T = self.U, self.T
        # Row-vector convention: y = U^H x  <=>  y^T = x^T conj(U).
        d = right_multiply(drive, U.conj())
        y0 = np.broadcast_to(np.asarray(initial, dtype=np.float64), (*lead, self.n)) @ U.conj()
        Y = np.empty(d.shape, dtype=U.dtype)
        for i in range(self.n - 1, -1, -1):
            forcing = d[..., :, i]
            if i < self.n - 1:
                forcing = forcing + Y[..., :, i + 1 :] @ T[i, i + 1 :]
            # y_i[k] = T_ii y_i[k-1] + forcing[k-1]; y_i[0] enters as the first impulse.
            signal = np.concatenate([y0[..., i : i + 1], forcing[..., :-1]], axis=-1)
            Y[..., :, i] = scipy.signal.lfilter([1.0], [1.0, -T[i, i]], signal, axis=-1)
        return np.asarray(right_multiply(Y, U.T).real, dtype=np.float64)


def boundary_mask(matrices: FloatArray, scale: FloatArray) -> FloatArray:
    """Eigenvalues (``(..., m)``, ascending) at the PSD boundary and the eigenvectors.

    Returns a boolean ``(..., m)`` mask of the eigenvalues below
    :data:`BOUNDARY_RTOL` times ``scale`` (per matrix: the larger of its
    largest eigenvalue and the standard errors of its entries).
    """
    eigval = np.linalg.eigvalsh(0.5 * (matrices + np.swapaxes(matrices, -1, -2)))
    top = np.maximum(eigval[..., -1:] if eigval.shape[-1] else 0.0, scale[..., None])
    return np.asarray(eigval <= BOUNDARY_RTOL * top)
