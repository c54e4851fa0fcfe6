"""The correlation-method start of nonlinear tuning: CM on the filter's own linearisation.

Linearised along its trajectory, a UKF or EKF with gains ``K_k`` is a time-varying
innovation filter of the model ``x[k+1] = F_k x[k] + G w[k]``, ``z[k] = H_k x[k] + v[k]``:
its prediction errors follow ``eps[k+1] = F_k (I - K_k H_k) eps[k] + G w[k] - F_k K_k v[k]``
and its innovations ``y_k = H_k eps[k] + v[k]`` have autocovariances linear in
``(Q, R)``. The time-varying correlation method of the missing-data case
(:mod:`filterpy_noisecov.estimators._design_tv`) fits them from the filter's logged
innovations in one least-squares solve, without another pass of the filter. The answer
is only as good as the linearisation (and is PSD-constrained), which is why it is a
*start* for the likelihood, not the estimate.
"""

from __future__ import annotations

import warnings

import numpy as np

from .._linalg import FloatArray
from .._model import LinearModel, ResolvedStructure
from ..adapters._nonlinear_pass import Linearisation
from ._cm_gaps import cm_from_gapped_innovations
from ._design import DEFAULT_RANK_RTOL, default_n_lags

__all__ = ["linearised_cm"]


def linearised_cm(
    linearisation: Linearisation,
    innovations: FloatArray,
    noise_input: FloatArray,
    structure: ResolvedStructure,
    run: int = 0,
) -> tuple[FloatArray, FloatArray]:
    """``(Q, R)`` (``Q`` in the coordinates of ``noise_input``) by the time-varying CM on the
    linearisation of parameter set ``run`` and its innovations ``(N, p)`` (NaN: missing).

    Raises whatever the correlation method raises (an unidentifiable structure, too short
    a log, an unstable linearisation); the caller falls back to the filter's own guess.
    """
    F = linearisation.F[run]
    H = linearisation.H[run]
    gains = linearisation.gains[run]
    N = F.shape[0]
    model = LinearModel(F, H, G=noise_input)
    mean_model = LinearModel(F.mean(axis=0), H.mean(axis=0), G=noise_input)
    lags = default_n_lags(mean_model)
    burn = min(max(2 * F.shape[1], 5), N // 10)
    recorded = {
        "gain": "the nonlinear filter's own gains along its trajectory",
        "constraint": "psd",
        "structure_Q": structure.Q.kind,
        "structure_R": structure.R.kind,
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a start: the likelihood reports on the answer
        est = cm_from_gapped_innovations(
            model, innovations, gains, lags, burn, structure, "psd", DEFAULT_RANK_RTOL, recorded
        )
    return np.asarray(est.Q), np.asarray(est.R)
