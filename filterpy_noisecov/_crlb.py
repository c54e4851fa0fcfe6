"""Cramér-Rao bound of (Q, R): Whittle approximation for stationary data, and exact."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from ._linalg import FloatArray, power_stack, spectral_radius
from ._model import LinearModel, NoiseStructure, ResolvedStructure, resolve_noise_structure
from ._stein import RealSchurStein
from ._validation import as_covariance, check_count
from .exceptions import ModelError

__all__ = [
    "MAX_EXACT_SIZE",
    "MAX_FREQUENCIES",
    "CramerRaoBound",
    "cramer_rao_bound",
    "exact_cramer_rao_bound",
]

#: Frequency grid used for long logs (the integrand is smooth and periodic).
MAX_FREQUENCIES = 8192
#: Largest ``n_samples * n_outputs`` of the exact bound (its covariance is that square).
MAX_EXACT_SIZE = 4000


class CramerRaoBound(NamedTuple):
    """Lower bound on the covariance of unbiased estimators of the free parameters.

    Attributes
    ----------
    covariance : (k, k) ndarray
        Inverse Fisher information.
    fisher_information : (k, k) ndarray
    parameter_names : tuple of str
    """

    covariance: FloatArray
    fisher_information: FloatArray
    parameter_names: tuple[str, ...]

    @property
    def variances(self) -> FloatArray:
        """Diagonal of :attr:`covariance`: the per-parameter variance bounds."""
        return np.asarray(np.diag(self.covariance))


def cramer_rao_bound(
    model: LinearModel,
    Q: ArrayLike,
    R: ArrayLike,
    n_samples: int,
    *,
    structure: NoiseStructure | None = None,
) -> CramerRaoBound:
    r"""Whittle approximation of the Cramér-Rao bound for ``n_samples`` stationary samples.

    With the output spectrum
    :math:`\Phi(\omega) = H (e^{i\omega} I - F)^{-1} G Q G^T (e^{i\omega} I - F)^{-H} H^T + R`,
    the Fisher information is
    :math:`I_{ij} = \tfrac12 \sum_k \operatorname{tr}(\Phi^{-1} \partial_i \Phi
    \Phi^{-1} \partial_j \Phi)`
    over the Fourier frequencies :math:`\omega_k = 2\pi k / N` (a uniform grid of
    at most 8192 points, rescaled, for longer logs). Needs a stable ``F``.

    Parameters
    ----------
    model : LinearModel
    Q, R : array_like
        True covariances at which the bound is evaluated.
    n_samples : int
    structure : NoiseStructure, optional
        Free parameters (default: full ``Q`` and ``R``).

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, cramer_rao_bound
    >>> bound = cramer_rao_bound(LinearModel([[0.9]], [[1.0]]), 0.5, 1.0, 401)
    >>> [round(float(v), 4) for v in bound.variances]
    [0.0088, 0.0134]
    """
    model.require_discrete("the Cramér-Rao bound")
    model.require_time_invariant("the Whittle Cramér-Rao bound")
    if spectral_radius(model.F) >= 1.0:
        raise ModelError("the Whittle Cramér-Rao bound needs a stable F (stationary data).")
    n_samples = check_count(n_samples, "n_samples")
    Q_arr = as_covariance(Q, "Q", model.n_noise)
    R_arr = as_covariance(R, "R", model.n_outputs)
    resolved = resolve_noise_structure(structure, model.n_noise, model.n_outputs)
    n_freq = min(int(n_samples), MAX_FREQUENCIES)
    omega = 2.0 * np.pi * np.arange(n_freq) / n_freq
    shift = np.exp(1j * omega)[:, None, None] * np.eye(model.n_states) - model.F
    M = model.H @ np.linalg.solve(shift, np.broadcast_to(model.G, (n_freq, *model.G.shape)))
    Mh = np.conj(np.swapaxes(M, -1, -2))
    spectrum = M @ Q_arr @ Mh + R_arr
    inv = np.linalg.inv(spectrum)
    derivs = np.concatenate(
        [
            M[:, None] @ resolved.Q.basis[None] @ Mh[:, None],
            np.broadcast_to(resolved.R.basis, (n_freq, *resolved.R.basis.shape)),
        ],
        axis=1,
    )  # (n_freq, k, p, p)
    weighted = inv[:, None] @ derivs  # Phi^-1 dPhi_i
    fisher = 0.5 * np.einsum("wiab,wjba->ij", weighted, weighted).real * (n_samples / n_freq)
    fisher = 0.5 * (fisher + fisher.T)
    return CramerRaoBound(np.linalg.inv(fisher), fisher, resolved.names)


def exact_cramer_rao_bound(
    model: LinearModel,
    Q: ArrayLike,
    R: ArrayLike,
    n_samples: int,
    *,
    P0: ArrayLike | None = None,
    structure: NoiseStructure | None = None,
) -> CramerRaoBound:
    r"""Exact finite-sample Cramér-Rao bound of a log of ``n_samples`` measurements.

    The whole log :math:`z = (z_0, \dots, z_{N-1})` is Gaussian with covariance
    :math:`\Sigma(\theta)` (``N p x N p``) when :math:`x_0 \sim N(\bar x_0, P_0)`;
    the mean does not depend on :math:`\theta`, so the Fisher information is
    :math:`I_{ij} = \tfrac12 \operatorname{tr}(\Sigma^{-1} \partial_i \Sigma
    \Sigma^{-1} \partial_j \Sigma)`. With the state covariances
    :math:`P_{k+1} = F P_k F^T + G Q G^T` the blocks are
    :math:`\Sigma_{kl} = H F^{k-l} P_l H^T + \delta_{kl} R` for :math:`k \ge l`.
    Unlike :func:`cramer_rao_bound` (Whittle) this holds for short logs and for a
    known initial covariance; for long stationary logs the two agree.

    Parameters
    ----------
    model : LinearModel
        Time-invariant model; ``F`` must be stable when ``P0`` is omitted.
    Q, R : array_like
        True covariances at which the bound is evaluated.
    n_samples : int
        Length ``N`` of the log; ``n_samples * n_outputs`` may be at most
        :data:`MAX_EXACT_SIZE` (the covariance of the log is that square).
    P0 : array_like, optional
        Covariance of the initial state ``x_0`` (known, not estimated). Default:
        the stationary covariance ``P = F P F^T + G Q G^T``, which depends on
        ``Q`` too (and that dependence is part of the information).
    structure : NoiseStructure, optional
        Free parameters (default: full ``Q`` and ``R``), the same linear
        coordinates as :func:`cramer_rao_bound`.

    Returns
    -------
    CramerRaoBound

    Raises
    ------
    ModelError
        For a time-varying or continuous model, an unstable ``F`` without
        ``P0``, a log larger than :data:`MAX_EXACT_SIZE` outputs, a singular
        covariance of the log or a singular Fisher information.

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, exact_cramer_rao_bound
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> bound = exact_cramer_rao_bound(model, 0.5, 1.0, 401, P0=0.1)
    >>> bound.parameter_names
    ('Q[0,0]', 'R[0,0]')
    >>> [round(float(v), 4) for v in bound.variances]
    [0.0088, 0.0133]
    """
    model.require_discrete("the exact Cramér-Rao bound")
    model.require_time_invariant("the exact Cramér-Rao bound")
    n_samples = check_count(n_samples, "n_samples")
    p = model.n_outputs
    size = n_samples * p
    if size > MAX_EXACT_SIZE:
        raise ModelError(
            f"the exact Cramér-Rao bound builds the {size} x {size} covariance of the whole log "
            f"(n_samples = {n_samples} times {p} output(s)), above the limit of "
            f"{MAX_EXACT_SIZE}; use cramer_rao_bound (Whittle), which is accurate for long "
            "stationary logs, or a shorter n_samples."
        )
    Q_arr = as_covariance(Q, "Q", model.n_noise)
    R_arr = as_covariance(R, "R", p)
    resolved = resolve_noise_structure(structure, model.n_noise, p)
    P, dP = _state_covariances(model, Q_arr, P0, resolved, n_samples)
    sigma = _log_covariance(model.F, model.H, P, n_samples)
    sigma.reshape(n_samples, p, n_samples, p)[np.arange(n_samples), :, np.arange(n_samples)] += (
        R_arr
    )
    try:
        factor = scipy.linalg.cho_factor(sigma, lower=True, check_finite=False)
    except np.linalg.LinAlgError as exc:
        raise ModelError(
            "the covariance of the log is singular at these Q, R and P0 (some combination of "
            "the measurements is noise-free), so the Fisher information does not exist; "
            "give R (or P0) positive definite."
        ) from exc
    inverse = scipy.linalg.cho_solve(factor, np.eye(size), check_finite=False)
    products = [inverse @ _log_covariance(model.F, model.H, d, n_samples) for d in dP]
    for E in resolved.R.basis:  # d Sigma = I_N kron E: a block-diagonal product
        products.append((inverse.reshape(size, n_samples, p) @ E).reshape(size, size))
    k = len(products)
    fisher = np.empty((k, k))
    for i in range(k):
        for j in range(i + 1):
            fisher[i, j] = fisher[j, i] = 0.5 * float(
                np.einsum("ab,ba->", products[i], products[j])
            )
    if not np.all(np.isfinite(fisher)):
        raise ModelError(
            "the exact Fisher information is not finite (F^k overflows over the log); "
            "use a stable F or a shorter n_samples."
        )
    try:
        covariance = np.asarray(np.linalg.inv(fisher), dtype=np.float64)
    except np.linalg.LinAlgError as exc:
        raise ModelError(
            "the exact Fisher information is singular: the free parameters "
            f"{resolved.names} are not identifiable from {n_samples} samples; fix some "
            "entries (NoiseStructure) or use a longer log."
        ) from exc
    return CramerRaoBound(covariance, fisher, resolved.names)


def _state_covariances(
    model: LinearModel,
    Q: FloatArray,
    P0: ArrayLike | None,
    resolved: ResolvedStructure,
    n_samples: int,
) -> tuple[FloatArray, FloatArray]:
    """``P_k`` ``(N, n, n)`` and its derivatives ``(k_Q, N, n, n)`` in the Q parameters."""
    F, G, n = model.F, model.G, model.n_states
    forcing = np.concatenate([(G @ Q @ G.T)[None], G @ resolved.Q.basis @ G.T])
    if P0 is None:
        if spectral_radius(F) >= 1.0:
            raise ModelError(
                "the stationary initial covariance (P0 omitted) needs a stable F; pass the "
                "covariance P0 of the initial state for an unstable model."
            )
        T, U = scipy.linalg.schur(F, output="real")
        solved = RealSchurStein(T, U).solve(forcing)  # X = F X F^T + W for each W
        solved = 0.5 * (solved + np.swapaxes(solved, -1, -2))
        stacked = np.broadcast_to(solved[:, None], (len(solved), n_samples, n, n))
        return np.asarray(stacked[0]), np.asarray(stacked[1:])
    P0_arr = as_covariance(P0, "P0", n)
    out = np.empty((len(forcing), n_samples, n, n))
    out[0, 0] = P0_arr
    out[1:, 0] = 0.0
    with np.errstate(all="ignore"):  # a diverging P_k is caught as a non-finite bound
        for step in range(1, n_samples):
            out[:, step] = F @ out[:, step - 1] @ F.T + forcing
    return out[0], out[1:]


def _log_covariance(F: FloatArray, H: FloatArray, P: FloatArray, n_samples: int) -> FloatArray:
    """The ``(N p, N p)`` matrix with blocks ``H F^(k-l) P_l H^T`` (``k >= l``), mirrored."""
    p = H.shape[0]
    powers = power_stack(H, F, n_samples)  # H F^d, (N, p, n)
    right = P @ H.T  # P_l H^T, (N, n, p)
    out = np.empty((n_samples, p, n_samples, p))
    rows = np.arange(n_samples)
    with np.errstate(all="ignore"):
        for lag in range(n_samples):
            count = n_samples - lag
            blocks = powers[lag] @ right[:count]  # (count, p, p): block (l + lag, l)
            out[rows[:count] + lag, :, rows[:count], :] = blocks
            if lag:
                out[rows[:count], :, rows[:count] + lag, :] = np.swapaxes(blocks, 1, 2)
    return out.reshape(n_samples * p, n_samples * p)
