"""Stein equations ``X = A X A^T + W`` on the real Schur form ``A = U T U^T``, in blocks.

``T`` is real quasi-triangular (1 x 1 diagonal blocks for real eigenvalues, 2 x 2 for
complex pairs), so no complex arithmetic is needed. With ``Y = U^T X U`` the equation
is ``Y - T Y T^T = U^T W U``; the columns of ``Y`` are solved one diagonal block of
``T`` at a time, last first. For a block ``J`` of ``s`` columns with ``S = T[J, J]``::

    Y[:, J] - T Y[:, J] S^T = V[:, J] + T sum_{l after J} Y[:, l] T[J, l]^T

whose matrix ``I - kron(T, S)`` (rows ordered (row of ``Y``, column in ``J``)) is block
upper triangular with 1 x 1 .. 4 x 4 diagonal blocks ``D``; ``D^-1`` times it is unit
upper triangular, so one ``solve_triangular`` serves every right-hand side of a block.

Right-hand sides are stacked on the last axis of a contiguous ``(n, n, m)`` array
(``Y[c, i, r]`` = entry ``(i, c)`` of solution ``r``): each column of every solution is
one contiguous ``(n, m)`` slab, and the coupling of a panel of columns to the columns
already solved is one matrix product. Callers hand over at most a bounded number of
right-hand sides at a time (:func:`rhs_block_size`).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

__all__ = ["STEIN_BLOCK_BYTES", "RealSchurStein", "diagonal_blocks", "rhs_block_size"]

_Array = NDArray[np.float64]
_Block = tuple[int, int]  # (first column, size)
_Panel = tuple[int, int, list[_Block]]  # columns first..stop and their blocks, last first
_System = tuple[_Array, list[tuple[NDArray[np.intp], _Array]]]

#: Bytes of Stein solutions held at once (a block of right-hand sides).
STEIN_BLOCK_BYTES = 2**26
#: Columns per panel: the coupling to solved columns is one product per panel.
PANEL_COLUMNS = 32
#: The per-column triangular systems are kept (not rebuilt per block) up to this size.
SYSTEM_CACHE_BYTES = 2**28


def rhs_block_size(n: int, total: int) -> int:
    """Right-hand sides per block: ``STEIN_BLOCK_BYTES`` of ``n x n`` solutions, at least 1."""
    per = max(8 * n * n, 1)
    return int(max(1, min(total, STEIN_BLOCK_BYTES // per)))


def diagonal_blocks(T: _Array) -> list[_Block]:
    """``(start, size)`` of each diagonal block of a real quasi-triangular matrix."""
    n = T.shape[0]
    sub = np.diag(T, -1) != 0.0
    blocks, i = [], 0
    while i < n:
        size = 2 if i + 1 < n and sub[i] else 1
        blocks.append((i, size))
        i += size
    return blocks


class RealSchurStein:
    """Stein solves on a real Schur form ``A = U T U^T``.

    Parameters
    ----------
    T : (n, n) array
        Real quasi-triangular factor (as from ``scipy.linalg.schur(A, output="real")``).
    U : (n, n) array
        Orthogonal factor.
    """

    def __init__(self, T: _Array, U: _Array) -> None:
        self.T = np.ascontiguousarray(T, dtype=np.float64)
        self.U = np.ascontiguousarray(U, dtype=np.float64)
        self.n = self.T.shape[0]
        self.blocks = diagonal_blocks(self.T)
        self._row_groups = [
            (size, np.array([b for b, s in self.blocks if s == size], dtype=np.intp))
            for size in (1, 2)
        ]
        self._panels = _panels(self.blocks, PANEL_COLUMNS)
        cost = sum((self.n * s) ** 2 * 8 for _, s in self.blocks)
        self._cache: dict[int, _System] | None = {} if cost <= SYSTEM_CACHE_BYTES else None

    def _system(
        self, start: int, size: int
    ) -> tuple[_Array, list[tuple[NDArray[np.intp], _Array]]]:
        """Unit upper triangular ``D^-1 (I - kron(T, S))`` and the blocks of ``D^-1``."""
        if self._cache is not None and start in self._cache:
            return self._cache[start]
        T, n, s = self.T, self.n, size
        S = T[start : start + s, start : start + s]
        M = np.eye(n * s) - np.kron(T, S)
        inverses = []
        for rsize, starts in self._row_groups:
            if starts.size == 0:
                continue
            rows = starts[:, None] * s + np.arange(rsize * s)  # (blocks, rsize * s)
            inv = np.linalg.inv(M[rows[:, :, None], rows[:, None, :]])
            M[rows] = inv @ M[rows]
            M[rows[:, :, None], rows[:, None, :]] = np.eye(rsize * s)
            inverses.append((rows, inv))
        if self._cache is not None:
            self._cache[start] = (M, inverses)
        return M, inverses

    def _solve_block(self, start: int, size: int, rhs: _Array) -> _Array:
        """Columns ``start .. start + size`` of every solution from their right-hand side."""
        n, m = self.n, rhs.shape[-1]
        M, inverses = self._system(start, size)
        # (m, n, s) C order is the (n s, m) Fortran layout LAPACK wants, rows (i, c).
        x = np.ascontiguousarray(rhs.transpose(2, 1, 0)).reshape(m, n * size).T
        for rows, inv in inverses:
            x[rows] = inv @ x[rows]
        x = scipy.linalg.solve_triangular(
            M, x, unit_diagonal=True, overwrite_b=True, check_finite=False
        )
        return np.asarray(x.T.reshape(m, n, size).transpose(2, 1, 0))

    def solve_schur(self, Y: _Array) -> _Array:
        """Solve ``Y - T Y T^T = V``; ``Y`` is ``(n, n, m)`` holding ``V[c, i, r]``, overwritten
        (when C-contiguous; otherwise a contiguous copy is) and returned."""
        Y = np.ascontiguousarray(Y)
        n = self.n
        if n == 0 or Y.shape[-1] == 0:
            return Y
        m = Y.shape[-1]
        flat = Y.reshape(n, n * m)
        T = self.T
        for p0, p1, blocks in self._panels:
            outside = T[p0:p1, p1:] @ flat[p1:] if p1 < n else None
            for start, size in blocks:
                stop = start + size
                coupling = (
                    np.zeros((size, n * m)) if outside is None else outside[start - p0 : stop - p0]
                )
                if stop < p1:
                    coupling = coupling + T[start:stop, stop:p1] @ flat[stop:p1]
                rhs = Y[start:stop].copy()
                for c in range(size):  # 2-D products: numpy's broadcast matmul skips BLAS
                    rhs[c] += T @ coupling[c].reshape(n, m)
                Y[start:stop] = self._solve_block(start, size, rhs)
        return Y

    def solve(self, rhs: _Array) -> _Array:
        """``X = A X A^T + W`` for each ``W`` of a ``(m, n, n)`` stack (all at once)."""
        U = self.U
        V = np.ascontiguousarray((U.T @ rhs @ U).transpose(2, 1, 0))
        Y = self.solve_schur(V)
        X = U @ Y.transpose(2, 1, 0) @ U.T
        return np.asarray(X)


def _panels(
    blocks: list[tuple[int, int]], width: int
) -> list[tuple[int, int, list[tuple[int, int]]]]:
    """Panels of whole diagonal blocks, last first, each listing its blocks last first."""
    panels: list[tuple[int, int, list[tuple[int, int]]]] = []
    current: list[tuple[int, int]] = []
    for block in reversed(blocks):
        current.append(block)
        first = current[-1][0]
        last = current[0][0] + current[0][1]
        if last - first >= width:
            panels.append((first, last, current))
            current = []
    if current:
        panels.append((current[-1][0], current[0][0] + current[0][1], current))
    return panels
