"""Bartlett's formula: the asymptotic covariance of the CM parameters from the model's own
autocovariances (the standard errors of the correlation method)."""

from __future__ import annotations

from functools import cached_property, lru_cache

import numpy as np

from .._autocovariance import AutocovarianceMap
from .._linalg import FloatArray, project_psd, symmetric_basis
from .._model import LinearModel, ResolvedStructure

__all__ = [
    "BARTLETT_DECAY",
    "BARTLETT_MAX_TAIL",
    "BARTLETT_MAX_WORK",
    "KEPT_PAIRS_PER_RUN",
    "BartlettBasis",
    "bartlett_parameter_covariance",
    "bartlett_reach",
    "bartlett_work",
]

#: A kept basis with at most this many ordered pairs per run is weighed by its pair sums.
KEPT_PAIRS_PER_RUN = 4
#: Above this many multiply-adds per run, Bartlett's formula is not evaluated eagerly.
BARTLETT_MAX_WORK = 2e8
#: The tail of the innovation autocovariance summed in Bartlett's formula stops below this.
BARTLETT_DECAY = 1e-6
#: ... or after this many lags.
BARTLETT_MAX_TAIL = 2000


def bartlett_work(n_lags: int, n_outputs: int, tail: int) -> float:
    """Multiply-adds per run of :func:`bartlett_parameter_covariance` (for the budget)."""
    return float(n_lags**2 * n_outputs**4 * (2 * tail + 1))


def bartlett_reach(n_lags: int, tail: int) -> int:
    """Lags of the model autocovariance that Bartlett's sums read: ``0 .. tail + n_lags``."""
    return tail + n_lags + 1


class BartlettBasis:
    """Bartlett's formula on the basis of ``(Q, R)`` for one model, gain, ``n_lags`` and
    ``tail``: what every estimate of that problem shares, each piece built on first use.

    Bartlett's formula is bilinear in the autocovariance ``C = sum_i w_i C_i`` of the
    symmetric basis matrices ``i`` of ``Q`` and ``R``, so an estimate only weighs
    :attr:`autocovariances` (or :attr:`pairs`) by its own coordinates ``w``.
    """

    def __init__(self, model: LinearModel, filter_gain: FloatArray, n_lags: int, tail: int) -> None:
        self.model = model
        self.filter_gain = filter_gain
        self.n_lags = n_lags
        self.tail = tail
        g, p = model.n_noise, model.n_outputs
        self.n_basis = (g * (g + 1) + p * (p + 1)) // 2

    @cached_property
    def mapping(self) -> AutocovarianceMap:
        """The autocovariance map with the lags the sums read."""
        return AutocovarianceMap(
            self.model, self.filter_gain, bartlett_reach(self.n_lags, self.tail)
        )

    @cached_property
    def autocovariances(self) -> FloatArray:
        """Two-sided model autocovariances of each basis matrix,
        ``(n_basis, 2 reach + 1, p, p)``."""
        basis_q, _ = symmetric_basis(self.model.n_noise)
        basis_r, _ = symmetric_basis(self.model.n_outputs)
        C_q, C_r = self.mapping(basis_q, basis_r)
        return _frozen(_two_sided(np.concatenate([C_q, C_r], axis=0)))

    @cached_property
    def pairs(self) -> FloatArray:
        """Bartlett's sums of each ordered pair of basis matrices,
        ``(n_basis, n_basis, n_lags p^2, n_lags p^2)``."""
        ext, n = self.autocovariances, self.n_basis
        left, right = np.divmod(np.arange(n * n), n)
        pairs = _bartlett_sums(ext[left], ext[right], self.n_lags, self.tail)
        return _frozen(pairs.reshape(n, n, *pairs.shape[1:]))

    def nbytes(self) -> int:
        """Memory of the largest piece (to decide whether keeping it is worth it)."""
        p = self.model.n_outputs
        rows = self.n_lags * p * p
        ext = self.n_basis * (2 * bartlett_reach(self.n_lags, self.tail) - 1) * p * p
        return 8 * max(ext, self.n_basis**2 * rows * rows)


def bartlett_parameter_covariance(
    model: LinearModel,
    filter_gain: FloatArray,
    n_lags: int,
    design: FloatArray,
    structure: ResolvedStructure,
    theta: FloatArray,
    n_used: int,
    tail: int,
    *,
    basis: BartlettBasis | None = None,
    pinv: FloatArray | None = None,
    matrices: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """Asymptotic covariance of the CM parameters, one ``(k, k)`` matrix per run.

    ``Cov(theta) = A^+ Cov(b_hat) A^+T`` with Bartlett's formula for the
    sample autocovariances of a Gaussian stationary sequence,

        Cov(C_i[a,b], C_j[c,d]) ~ 1/N_d sum_m (C[m+i-j][a,c] C[m][b,d] + C[m+i][a,d] C[m-j][b,c]),

    evaluated at the model autocovariances of each run's own (PSD-projected)
    estimate, for ``|m| <= tail``.

    Parameters
    ----------
    theta : (n_runs, k) array
        Estimates, in the structure's linear coordinates.
    basis : BartlettBasis, optional
        The shared pieces of this problem, when the caller keeps them. Runs are
        weighed from the basis autocovariances (equal to the direct evaluation up
        to round-off) when there are more runs than basis matrices, or when the
        basis is given and has at most two matrices per run (by the pair sums when
        there are many runs, or a given basis has at most
        :data:`KEPT_PAIRS_PER_RUN` pairs per run); otherwise each run is evaluated
        directly at its own ``Q`` and ``R``.
    pinv : (k, rows) array, optional
        ``np.linalg.pinv(design)``, when the caller keeps it.
    matrices : (Q, R), optional
        ``structure.split(theta)``, when the caller has them.
    """
    given = basis is not None
    if basis is None:
        basis = BartlettBasis(model, filter_gain, n_lags, tail)
    Q, R = structure.split(theta) if matrices is None else matrices
    Q, R = project_psd(Q), project_psd(R)
    runs, n_basis = theta.shape[0], basis.n_basis
    # Weighing a kept basis pays when its solves are no more than those of the runs' own
    # Q and R (two per run); a fresh basis only for more runs than basis matrices.
    weighed = runs > n_basis or (given and n_basis <= 2 * runs)
    # The pair sums cost n_basis^2 evaluations once: worth it for many runs, or for a
    # kept basis of a few matrices (a scalar model's two) that many calls share.
    paired = n_basis * n_basis < runs or (given and n_basis * n_basis <= KEPT_PAIRS_PER_RUN * runs)
    if not weighed:
        C_q, C_r = basis.mapping(Q, R)  # the autocovariances of each run's own Q and R
        ext = _two_sided(C_q + C_r)
        cov_b = _bartlett_sums(ext, ext, n_lags, tail)
    else:  # from the autocovariances of each basis matrix
        weights = np.concatenate([_vech(Q), _vech(R)], axis=1)  # (runs, n_basis)
        if paired:
            # one quadratic form per run in the sums of each ordered pair of basis matrices
            cov_b = np.einsum("ri,rj,ijab->rab", weights, weights, basis.pairs)
        else:
            ext = np.einsum("ri,ilab->rlab", weights, basis.autocovariances)
            cov_b = _bartlett_sums(ext, ext, n_lags, tail)
    cov_b = cov_b / max(n_used, 1)
    pseudo = np.linalg.pinv(design) if pinv is None else pinv
    cov = pseudo @ cov_b @ pseudo.T
    return np.asarray(0.5 * (cov + np.swapaxes(cov, -1, -2)))


def _two_sided(C: FloatArray) -> FloatArray:
    """``C[-reach], ..., C[reach]`` from ``C[0..reach]`` (``C[-j] = C[j]^T``)."""
    return np.concatenate([np.swapaxes(C[:, :0:-1], -1, -2), C], axis=1)


def _bartlett_sums(X: FloatArray, Y: FloatArray, n_lags: int, tail: int) -> FloatArray:
    """``sum_m (X[m+i-j][a,c] Y[m][b,d] + X[m+i][a,d] Y[m-j][b,c])`` for all lag pairs,
    ``(runs, n_lags p^2, n_lags p^2)``, from two-sided autocovariance stacks.

    With ``X is Y`` (one sequence) the lower half follows from the upper by symmetry.
    """
    runs, p = X.shape[0], X.shape[-1]
    reach = (X.shape[1] - 1) // 2

    def at(stack: FloatArray, offset: int) -> FloatArray:
        start = reach + offset - tail
        return np.asarray(stack[:, start : start + 2 * tail + 1])

    same = X is Y
    out = np.empty((runs, n_lags, p * p, n_lags, p * p))
    for i in range(n_lags):
        for j in range(i if same else 0, n_lags):  # Cov(b_j, b_i) = Cov(b_i, b_j)^T
            block = np.einsum("rmac,rmbd->rabcd", at(X, i - j), at(Y, 0)) + np.einsum(
                "rmad,rmbc->rabcd", at(X, i), at(Y, -j)
            )
            out[:, i, :, j, :] = block.reshape(runs, p * p, p * p)
            if same:
                out[:, j, :, i, :] = np.swapaxes(out[:, i, :, j, :], -1, -2)
    return out.reshape(runs, n_lags * p * p, n_lags * p * p)


def _vech(matrices: FloatArray) -> FloatArray:
    """Coordinates in :func:`symmetric_basis` (lower triangle, column by column)."""
    rows, cols = _lower_triangle(matrices.shape[-1])
    return np.asarray(matrices[..., rows, cols])


@lru_cache(maxsize=64)
def _lower_triangle(size: int) -> tuple[list[int], list[int]]:
    """Row and column indices of the lower triangle, column by column (once per size)."""
    pairs = [(i, j) for j in range(size) for i in range(j, size)]
    return [i for i, _ in pairs], [j for _, j in pairs]


def _frozen(array: FloatArray) -> FloatArray:
    """Read-only: the pieces of a :class:`BartlettBasis` may be shared between calls."""
    array = np.asarray(array)
    array.flags.writeable = False
    return array
