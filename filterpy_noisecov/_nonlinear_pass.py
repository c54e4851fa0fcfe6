"""What one filter pass over a log returns, and the innovation log-likelihood of it.

A *pass* runs a nonlinear filter (UKF or EKF) over the whole measurement log for
one or several ``(Q, R)`` at once (a batch of ``m`` parameter sets) and keeps, per
step, the innovation ``y_k`` and its covariance ``S_k`` (NaN where a measurement is
missing), the filtered states and, on request, the filter's linearisation along its
own trajectory (for the correlation-method start). The plain passes
(:mod:`filterpy_noisecov.adapters._nonlinear`) and the vectorised ones
(:mod:`filterpy_noisecov.adapters._nonlinear_batch`) return the same record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._linalg import FloatArray

__all__ = [
    "LOG_2PI",
    "Linearisation",
    "ObservedSteps",
    "PassOutput",
    "log_likelihood",
    "step_log_likelihood",
]

LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True, eq=False)
class Linearisation:
    """The filter linearised along its own trajectory, per parameter set of a pass.

    Attributes
    ----------
    F : (m, N, n, n) ndarray
        ``x[k+1] ~ F_k x[k]`` around the filtered state (EKF: the filter's ``F``;
        UKF: the statistical linearisation of ``fx`` over the sigma points).
    H : (m, N, p, n) ndarray
        ``z[k] ~ H_k x[k]`` around the prior (EKF: ``HJacobian``; UKF: ``P_xz^T P^-1``).
    gains : (m, N, n, p) ndarray
        The filter's own gain ``K_k`` (zero columns for unobserved entries).
    """

    F: FloatArray
    H: FloatArray
    gains: FloatArray


@dataclass(frozen=True, eq=False)
class PassOutput:
    """The record of one pass for ``m`` parameter sets over ``N`` steps.

    Attributes
    ----------
    log_likelihood : (m,) ndarray
        ``sum_k -1/2 (log det S_k + y_k^T S_k^-1 y_k + p_k log 2 pi)`` over the
        observed entries; ``-inf`` where the filter broke down (a non-positive ``S``
        or a non-finite value).
    innovations : (m, N, p) ndarray
        ``y_k`` (NaN where missing).
    covariances : (m, N, p, p) ndarray
        ``S_k`` over the observed entries (NaN in unobserved rows and columns).
    states : (m, N, n) ndarray
        Filtered means ``x[k|k]`` (the prior where a step is missing).
    linearisation : Linearisation or None
        On request.
    """

    log_likelihood: FloatArray
    innovations: FloatArray
    covariances: FloatArray
    states: FloatArray
    linearisation: Linearisation | None = None


@dataclass(frozen=True, eq=False)
class ObservedSteps:
    """Which entries of each step are observed, grouped for the passes.

    Attributes
    ----------
    observed : (N, p) bool ndarray
    index : tuple of (p_k,) int arrays
        The observed entries of each step (empty: a missing step).
    full : (N,) bool ndarray
        Steps with every entry observed.
    groups : tuple of (entries, steps)
        The steps that observe the same entries (missing steps left out).
    """

    observed: np.ndarray
    index: tuple[np.ndarray, ...]
    full: np.ndarray
    groups: tuple[tuple[np.ndarray, np.ndarray], ...]

    @classmethod
    def of(cls, z: FloatArray) -> ObservedSteps:
        """The pattern of a ``(N, p)`` log with NaN for missing entries."""
        observed = ~np.isnan(z)
        index = tuple(np.flatnonzero(row) for row in observed)
        patterns: dict[tuple[int, ...], list[int]] = {}
        for k, idx in enumerate(index):
            if idx.size:
                patterns.setdefault(tuple(idx.tolist()), []).append(k)
        groups = tuple((np.array(o), np.array(ks)) for o, ks in patterns.items())
        return cls(observed, index, np.asarray(observed.all(axis=1)), groups)

    @property
    def n_values(self) -> int:
        """Observed scalar measurements."""
        return int(self.observed.sum())


def step_log_likelihood(y: FloatArray, S: FloatArray) -> FloatArray:
    """Gaussian log-density of innovations ``y`` (``(M, q)``) with covariances ``S``
    (``(M, q, q)``); ``-inf`` where ``S`` is not positive definite or not finite."""
    M, q = y.shape
    out = np.full(M, -np.inf)
    ok = np.all(np.isfinite(S), axis=(1, 2)) & np.all(np.isfinite(y), axis=1)
    if q == 1:
        s = S[:, 0, 0]
        good = ok & (s > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            value = -0.5 * (np.log(s) + y[:, 0] ** 2 / s + LOG_2PI)
        out[good] = value[good]
        return out
    safe = np.where(ok[:, None, None], S, np.eye(q))
    try:
        L = np.linalg.cholesky(safe)
    except np.linalg.LinAlgError:  # some S not positive definite: find them
        ok &= np.linalg.eigvalsh(safe)[:, 0] > 0
        if not np.any(ok):
            return out
        L = np.linalg.cholesky(np.where(ok[:, None, None], S, np.eye(q)))
    u = np.linalg.solve(L, np.where(ok[:, None], y, 0.0)[:, :, None])[:, :, 0]
    logdet = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
    value = -0.5 * (logdet + np.einsum("mi,mi->m", u, u) + q * LOG_2PI)
    out[ok] = value[ok]
    return out


def log_likelihood(
    innovations: FloatArray, covariances: FloatArray, steps: ObservedSteps
) -> FloatArray:
    """Sum over the steps of :func:`step_log_likelihood` of the observed entries, per set.

    ``innovations`` ``(m, N, p)``, ``covariances`` ``(m, N, p, p)``; the steps are grouped
    by their observed entries, so the whole log takes one batched factorisation per
    pattern. A set whose filter broke down anywhere gets ``-inf``.
    """
    m = innovations.shape[0]
    total = np.zeros(m)
    for o, rows in steps.groups:
        y = innovations[:, rows][:, :, o]
        S = covariances[:, rows][:, :, o[:, None], o[None, :]]
        q = o.size
        values = step_log_likelihood(y.reshape(-1, q), S.reshape(-1, q, q))
        total += values.reshape(m, rows.size).sum(axis=1)
    total[~np.isfinite(total)] = -np.inf
    return total
