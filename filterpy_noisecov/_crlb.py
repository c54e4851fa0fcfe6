"""Cramér-Rao bound of (Q, R) from stationary data (Whittle approximation)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from ._linalg import FloatArray, spectral_radius
from ._model import LinearModel, NoiseStructure, resolve_noise_structure
from ._validation import as_covariance, check_count
from .exceptions import ModelError

__all__ = ["MAX_FREQUENCIES", "CramerRaoBound", "cramer_rao_bound"]

#: Frequency grid used for long logs (the integrand is smooth and periodic).
MAX_FREQUENCIES = 8192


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
