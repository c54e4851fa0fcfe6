"""The single entry point :func:`estimate`, dispatching on ``method``."""

from __future__ import annotations

from numpy.typing import ArrayLike

from ._model import LinearModel, NoiseStructure
from ._result import NoiseCovEstimate
from .estimators.cm import DEFAULT_RANK_RTOL, Constraint, estimate_cm
from .exceptions import ModelError

#: Methods accepted by :func:`estimate`.
METHODS = ("cm",)


def estimate(
    model: LinearModel,
    measurements: ArrayLike,
    *,
    method: str = "cm",
    filter_gain: ArrayLike | None = None,
    Q0: ArrayLike | None = None,
    R0: ArrayLike | None = None,
    inputs: ArrayLike | None = None,
    x0: ArrayLike | None = None,
    n_lags: int | None = None,
    burn_in: int | None = None,
    structure: NoiseStructure | None = None,
    constraint: Constraint = "psd",
    rank_rtol: float = DEFAULT_RANK_RTOL,
) -> NoiseCovEstimate:
    """Estimate the noise covariances ``Q`` and ``R`` of ``model`` from measurements.

    Parameters
    ----------
    model : LinearModel
        The linear model (F, H, and optionally G, B, D).
    measurements : (N, p) or (n_runs, N, p) array_like
        Time-first measurement log(s); a leading batch axis gives batched
        results (``Q`` of shape ``(n_runs, g, g)``).
    method : {"cm"}
        ``"cm"``: correlation method / autocovariance least squares
        (:func:`estimate_cm`), with a given filter gain, the steady-state gain
        of ``(Q0, R0)``, or the K = 0 predictor (``filter_gain`` of zeros).
    filter_gain, Q0, R0, inputs, x0, n_lags, burn_in, structure, constraint, rank_rtol
        See :func:`estimate_cm`.

    Returns
    -------
    NoiseCovEstimate

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel, simulate, estimate
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> z = simulate(model, 0.5, 1.0, 401, x0=[20.0], n_runs=2000, rng=0)
    >>> est = estimate(model, z, filter_gain=[[0.2]], x0=[20.0])
    >>> est.Q.shape
    (2000, 1, 1)
    >>> bool(abs(est.Q.mean() - 0.5) < 0.02)
    True
    """
    if method == "cm":
        return estimate_cm(
            model,
            measurements,
            filter_gain=filter_gain,
            Q0=Q0,
            R0=R0,
            inputs=inputs,
            x0=x0,
            n_lags=n_lags,
            burn_in=burn_in,
            structure=structure,
            constraint=constraint,
            rank_rtol=rank_rtol,
        )
    raise ModelError(f"method must be one of {METHODS}, got {method!r}.")
