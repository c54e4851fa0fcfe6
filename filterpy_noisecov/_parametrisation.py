"""Nonlinear parametrisations of Q and R for the recursive (3-OM, EKF) estimators.

``linear``: ``M = offset + sum theta_i E_i`` (any structure, constant Jacobian).
``log``:    positivity by construction -- diagonal entries are ``exp(theta)``;
a full matrix is ``L L^T`` with ``L`` lower triangular, ``L_ii = exp(theta_ii / 2)``
and ``L_ij = theta_ij`` (log-Cholesky, scaled so that ``theta_ii`` is the log
variance whenever the matrix is diagonal, as in the diagonal parametrisation);
with fixed entries, free diagonal entries are ``exp(theta)`` and free
off-diagonal entries linear; with basis matrices that are all PSD (e.g. the
one matrix of a scaled ``Q = c Q0``), the coefficients are ``exp(theta)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ._linalg import FloatArray
from ._model import CovarianceStructure
from ._result import BoolArray
from .exceptions import CovarianceError, ModelError

#: Integer positions (row, column) of matrix entries.
IndexArray = np.ndarray[Any, np.dtype[np.intp]]

__all__ = ["START_FLOOR", "MatrixParametrisation", "Parametrisation"]

Parametrisation = Literal["log", "linear"]

#: Log coordinates start a singular guess from eigenvalues at least this share of the largest.
START_FLOOR = 1e-6


@dataclass(frozen=True, eq=False)
class MatrixParametrisation:
    """``theta -> (M(theta), dM/dtheta)`` for one covariance matrix."""

    structure: CovarianceStructure
    kind: Parametrisation
    symbol: str

    def __post_init__(self) -> None:
        if self.kind not in ("log", "linear"):
            raise ModelError(f"parametrisation must be 'log' or 'linear', got {self.kind!r}.")
        if self.kind == "log" and self.structure.kind == "basis" and not self._psd_basis():
            raise ModelError(
                f"the log parametrisation needs a full, diagonal or known-entry structure of "
                f"{self.symbol}, or basis matrices that are all positive semidefinite; use "
                "parametrisation='linear' with these basis matrices."
            )

    def _psd_basis(self) -> bool:
        basis = self.structure.basis
        return bool(
            all(np.linalg.eigvalsh(b)[0] >= -1e-12 * np.abs(b).max() for b in basis)
            and np.linalg.eigvalsh(self.structure.offset)[0]
            >= -1e-12 * max(np.abs(self.structure.offset).max(), 1e-300)
        )

    @property
    def n_parameters(self) -> int:
        """Number of free parameters."""
        return self.structure.n_parameters

    def _is_diag(self) -> np.ndarray:
        """Which parameters are log coordinates (a single diagonal unit entry, or a PSD basis)."""
        if self.structure.kind == "basis":
            return np.full(self.n_parameters, self.kind == "log")
        basis = self.structure.basis
        off = basis - np.einsum("kii->ki", basis)[:, :, None] * np.eye(self.structure.size)
        return np.asarray(~np.any(off, axis=(1, 2)), dtype=bool)

    def _lower_index(self) -> np.ndarray:
        """``(k, 2)`` position ``(i, j)``, ``i >= j``, of each full-structure parameter."""
        return np.array([np.argwhere(np.tril(b))[0] for b in self.structure.basis])

    @property
    def names(self) -> tuple[str, ...]:
        """Parameter names, ``"log Q[0,0]"`` for log-coordinates."""
        if self.kind == "linear":
            return self.structure.names
        if self.structure.kind == "full" and self.structure.size > 1:
            return tuple(
                f"log-chol {n}" if d else f"chol {n}"
                for n, d in zip(self.structure.names, self._is_diag(), strict=True)
            )
        return tuple(
            f"log {n}" if d else n
            for n, d in zip(self.structure.names, self._is_diag(), strict=True)
        )

    def evaluate(self, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``M(theta)`` and its Jacobian ``dM/dtheta`` for ``theta`` of shape ``(..., k)``."""
        return self.evaluate_with(theta, *self.facts())

    def facts(self) -> tuple[BoolArray, IndexArray]:
        """Which coordinates are logs, and where each Cholesky entry sits (full log
        structures; empty otherwise): what :meth:`evaluate_with` needs, to compute once."""
        full = self.kind == "log" and self.structure.kind == "full"
        index = self._lower_index() if full else np.zeros((0, 2), dtype=np.intp)
        return np.asarray(self._is_diag(), dtype=bool), index

    def evaluate_with(
        self, theta: FloatArray, diag: BoolArray, index: IndexArray
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`evaluate` with :meth:`facts` given (recursions call it at every step)."""
        s = self.structure
        basis = s.basis
        if self.kind == "linear":
            M = s.matrix(theta)
            return M, np.broadcast_to(basis, (*theta.shape[:-1], *basis.shape))
        if s.kind == "full":
            size = s.size
            L = np.zeros((*theta.shape[:-1], size, size))
            values = np.where(diag, np.exp(0.5 * theta), theta)
            L[..., index[:, 0], index[:, 1]] = values
            M = L @ np.swapaxes(L, -1, -2)
            E = np.zeros((*theta.shape, size, size))
            k_idx = np.arange(theta.shape[-1])
            E[..., k_idx, index[:, 0], index[:, 1]] = np.where(diag, 0.5 * values, 1.0)
            LE = E @ np.swapaxes(L, -1, -2)[..., None, :, :]
            jac = LE + np.swapaxes(LE, -1, -2)
            return M, jac
        coef = np.where(diag, np.exp(theta), theta)
        M = s.offset + np.tensordot(coef, basis, axes=(-1, 0))
        scale = np.where(diag, coef, 1.0)
        return M, scale[..., None, None] * basis

    def initial(self, matrix: FloatArray) -> FloatArray:
        """Parameters whose matrix matches the guess ``matrix`` (in the structure).

        Log coordinates have no zero: a singular guess (e.g. the rank-1 Q of
        ``Q_discrete_white_noise``) starts from its eigenvalues raised to
        :data:`START_FLOOR` of the largest, a zero log-variance from that
        fraction of the largest given one. An all-zero guess is refused.
        """
        s = self.structure
        if self.kind == "linear":
            return s.parameters(matrix)
        diag = self._is_diag()
        sym = 0.5 * (matrix + matrix.T)
        top = float(np.abs(sym).max(initial=0.0))
        if top == 0.0:
            raise CovarianceError(
                f"{self.symbol}0 is zero, which has no log-variance; give a positive guess (the "
                "log parametrisation keeps the estimate positive)."
            )
        if s.kind == "full":
            w, v = np.linalg.eigh(sym)
            L = np.linalg.cholesky((v * np.maximum(w, START_FLOOR * w.max())) @ v.T)
            index = self._lower_index()
            values = L[index[:, 0], index[:, 1]]
            return np.where(diag, 2.0 * np.log(np.where(diag, values, 1.0)), values)
        linear = s.parameters(sym)
        if np.any(diag) and np.any(linear[diag] < 0):
            raise CovarianceError(
                f"the log parametrisation needs positive variances in {self.symbol}0, got "
                f"{linear[diag]}."
            )
        floor = START_FLOOR * max(float(linear[diag].max(initial=0.0)), top)
        positive = np.maximum(np.where(diag, linear, 1.0), floor)
        return np.where(diag, np.log(positive), linear)
