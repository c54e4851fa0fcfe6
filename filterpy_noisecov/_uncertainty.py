"""Standard errors, boundary directions and the warnings that say what the data cannot support.

Every estimator reports the covariance of its free parameters in the linear
coordinates of the structure (the free entries of ``Q`` and ``R``, or the basis
coefficients), so the same checks apply to all of them:

* **short logs**: a parameter whose standard error exceeds
  :data:`SHORT_LOG_RELATIVE_SE` of its size (a variance: of its value; a
  covariance: of ``sqrt(Q_ii Q_jj)``) is not determined by the data;
* **boundary**: an eigenvalue of ``Q`` or ``R`` at zero (the PSD constraint was
  active) is an answer the data allow but a filter cannot use as it is.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._linalg import BOUNDARY_RTOL, FloatArray
from ._model import CovarianceStructure, ResolvedStructure
from ._warnings import warn
from .exceptions import BoundaryWarning, ShortLogWarning

__all__ = [
    "SHORT_LOG_RELATIVE_SE",
    "relative_standard_errors",
    "warn_boundary",
    "warn_short_log",
    "weak_directions",
]

#: A parameter whose standard error exceeds this fraction of its size triggers a ShortLogWarning.
SHORT_LOG_RELATIVE_SE = 0.5


def relative_standard_errors(
    structure: ResolvedStructure,
    theta: FloatArray,
    standard_errors: FloatArray,
    matrices: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """Each standard error over the size of its parameter (``(..., k)``).

    A diagonal entry is measured against its value, an off-diagonal entry
    against ``sqrt(M_ii M_jj)`` (the size of a correlation of one), a basis
    coefficient against its value. Zero sizes give ``inf``. ``matrices`` are
    ``structure.split(theta)`` when the caller has them.
    """
    Q, R = structure.split(theta) if matrices is None else matrices
    sizes = np.concatenate(
        [
            _sizes(structure.Q, theta[..., : structure.Q.n_parameters], Q),
            _sizes(structure.R, theta[..., structure.Q.n_parameters :], R),
        ],
        axis=-1,
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(sizes > 0, standard_errors / np.where(sizes > 0, sizes, 1.0), np.inf)
    return np.asarray(np.where(np.isnan(standard_errors), np.nan, rel))


def _sizes(part: CovarianceStructure, theta: FloatArray, matrix: FloatArray) -> FloatArray:
    sizes = np.abs(theta).astype(float)
    diag = np.sqrt(np.maximum(np.einsum("...ii->...i", matrix), 0.0))
    for index, i, j in part.off_diagonal_entries:
        sizes[..., index] = diag[..., i] * diag[..., j]
    return sizes


#: An eigen-direction of Q within this many standard errors of zero may be raised by a floor.
WEAK_K_SIGMA = 2.0


def weak_directions(
    structure: ResolvedStructure, Q: FloatArray, covariance: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Eigenvectors of ``Q`` whose eigenvalue is within WEAK_K_SIGMA standard errors of zero.

    The eigenvalue ``v^T Q v`` changes with the parameters as ``v^T B_j v``
    (``B_j`` the Q basis matrices), so its standard error follows from the
    parameter covariance of the Q part (delta method). Such a direction is one
    the data cannot tell from zero noise. Returns the ``(g, d)`` orthonormal
    directions and the ``(d,)`` standard errors of Q along them.
    """
    w, v = np.linalg.eigh(0.5 * (Q + Q.T))
    k_q = structure.Q.n_parameters
    if not k_q or not np.all(np.isfinite(covariance[:k_q, :k_q])):
        zero = w <= BOUNDARY_RTOL * max(float(w.max(initial=0.0)), 1e-300)
        return np.asarray(v[:, zero]), np.zeros(int(zero.sum()))
    grad = np.einsum("ai,jab,bi->ij", v, structure.Q.basis, v)  # (g, k_q)
    se = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", grad, covariance[:k_q, :k_q], grad), 0.0))
    weak = w <= WEAK_K_SIGMA * se
    return np.asarray(v[:, weak]), np.asarray(se[weak])


def warn_short_log(
    names: tuple[str, ...],
    relative: FloatArray,
    excluded: np.ndarray[Any, np.dtype[np.bool_]],
    n_samples: int,
) -> None:
    """ShortLogWarning for parameters whose relative standard error is above the limit.

    ``relative`` is ``(n_runs, k)``; ``excluded`` marks parameters that already
    get a BoundaryWarning (an estimate of zero has no relative error).
    """
    bad = (relative > SHORT_LOG_RELATIVE_SE) & ~excluded & np.isfinite(relative)
    if not np.any(bad):
        return
    runs = relative.shape[0]
    worst = np.unravel_index(int(np.argmax(np.where(bad, relative, -np.inf))), bad.shape)
    value = float(relative[worst])
    needed = int(np.ceil(n_samples * (value / SHORT_LOG_RELATIVE_SE) ** 2))
    where = f" in {int(np.count_nonzero(np.any(bad, axis=1)))} of {runs} runs" if runs > 1 else ""
    listed = sorted({names[i] for i in np.nonzero(np.any(bad, axis=0))[0]})
    warn(
        f"the log is too short to determine {', '.join(listed)}{where}: the standard error of "
        f"{names[worst[1]]} is {100 * value:.0f} % of its size (limit "
        f"{100 * SHORT_LOG_RELATIVE_SE:.0f} %); about {needed} samples would bring it to the "
        "limit (standard errors shrink like 1/sqrt(N)), or estimate fewer parameters.",
        ShortLogWarning,
    )


def warn_boundary(
    on_boundary: Any,
    zero_counts: FloatArray,
    standard_errors_text: str,
) -> None:
    """BoundaryWarning: the PSD-constrained answer has zero eigenvalues in some runs.

    ``zero_counts`` is ``(n_runs, 2)``: how many eigenvalues of Q and of R are zero.
    """
    flags = np.atleast_1d(on_boundary)
    if not np.any(flags):
        return
    runs = flags.size
    q_runs = int(np.count_nonzero(zero_counts[:, 0] > 0))
    r_runs = int(np.count_nonzero(zero_counts[:, 1] > 0))
    parts = [f"Q in {q_runs}" if q_runs else "", f"R in {r_runs}" if r_runs else ""]
    where = " and ".join(p for p in parts if p)
    warn(
        f"the PSD-constrained estimate lies on the boundary in {int(flags.sum())} of {runs} "
        f"run(s): a zero eigenvalue of {where} run(s) (see result.on_boundary and "
        f"result.boundary_directions()). The data are consistent with zero there"
        f"{standard_errors_text}; a filter needs R > 0 and a stabilising gain: tune() writes "
        "back a floored copy (see its report).",
        BoundaryWarning,
    )
