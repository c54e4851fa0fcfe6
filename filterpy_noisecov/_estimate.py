"""The single entry point :func:`estimate`, dispatching on ``method``."""

from __future__ import annotations

from typing import Any

from numpy.typing import ArrayLike

from ._model import LinearModel, NoiseStructure
from ._parametrisation import Parametrisation
from ._result import NoiseCovEstimate
from .estimators.cm import (
    DEFAULT_MAX_ITERATIONS,
    DEFAULT_RANK_RTOL,
    DEFAULT_TOLERANCE,
    Constraint,
    estimate_cm,
)
from .estimators.threeom import Variant, estimate_threeom
from .exceptions import ModelError

#: Methods accepted by :func:`estimate`.
METHODS = ("cm", "threeom", "ekf")

_COMMON = {"Q0", "R0", "inputs", "x0", "structure"}
_OPTIONS = {
    "cm": _COMMON
    | {
        "filter_gain",
        "n_lags",
        "burn_in",
        "constraint",
        "rank_rtol",
        "refine",
        "max_iterations",
        "tolerance",
    },
    "threeom": _COMMON
    | {"P0", "parametrisation", "P_theta0", "P_xtheta0", "Q_theta", "variant", "return_trajectory"},
    "ekf": _COMMON
    | {"P0", "parametrisation", "P_theta0", "P_xtheta0", "Q_theta", "return_trajectory"},
}


def estimate(
    model: LinearModel,
    measurements: ArrayLike,
    *,
    method: str = "cm",
    Q0: ArrayLike | None = None,
    R0: ArrayLike | None = None,
    inputs: ArrayLike | None = None,
    x0: ArrayLike | None = None,
    structure: NoiseStructure | None = None,
    filter_gain: ArrayLike | None = None,
    n_lags: int | None = None,
    burn_in: int | None = None,
    constraint: Constraint | None = None,
    rank_rtol: float | None = None,
    refine: bool | None = None,
    max_iterations: int | None = None,
    tolerance: float | None = None,
    P0: ArrayLike | None = None,
    parametrisation: Parametrisation | None = None,
    P_theta0: ArrayLike | None = None,
    P_xtheta0: ArrayLike | None = None,
    Q_theta: ArrayLike | None = None,
    variant: Variant | None = None,
    return_trajectory: bool | None = None,
) -> NoiseCovEstimate:
    """Estimate the noise covariances ``Q`` and ``R`` of ``model`` from measurements.

    Parameters
    ----------
    model : LinearModel
        The linear model (F, H, and optionally G, B, D).
    measurements : (N, p) or (n_runs, N, p) array_like
        Time-first measurement log(s); a leading batch axis gives batched
        results (``Q`` of shape ``(n_runs, g, g)``).
    method : {"cm", "threeom", "ekf"}
        ``"cm"``: correlation method / autocovariance least squares
        (:func:`estimate_cm`), with a given filter gain, the steady-state gain
        of ``(Q0, R0)``, or the K = 0 predictor (``filter_gain`` of zeros).
        ``"threeom"``: the recursive third-order-moment estimator
        (:func:`estimate_threeom`), also for time-varying models.
        ``"ekf"``: the plain augmented EKF, a baseline that cannot learn Q.
    Q0, R0, inputs, x0, structure
        Initial guesses, known inputs, filter start and free elements; see the
        per-method functions.
    filter_gain, n_lags, burn_in, constraint, rank_rtol, refine, max_iterations, tolerance
        Options of the correlation method (:func:`estimate_cm`).
    P0, parametrisation, P_theta0, P_xtheta0, Q_theta, variant, return_trajectory
        Options of the recursive estimators (:func:`estimate_threeom`).

    Returns
    -------
    NoiseCovEstimate
        A :class:`CMEstimate` or :class:`ThreeOMEstimate`.

    Raises
    ------
    ModelError
        Unknown method, or an option that does not apply to the method.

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
    >>> est3 = estimate(model, z[:200], method="threeom", Q0=1.0, R0=0.5, x0=[20.0], P0=1.0)
    >>> est3.method, est3.Q.shape
    ('threeom', (200, 1, 1))
    """
    given = {
        name: value
        for name, value in {
            "Q0": Q0,
            "R0": R0,
            "inputs": inputs,
            "x0": x0,
            "structure": structure,
            "filter_gain": filter_gain,
            "n_lags": n_lags,
            "burn_in": burn_in,
            "constraint": constraint,
            "rank_rtol": rank_rtol,
            "refine": refine,
            "max_iterations": max_iterations,
            "tolerance": tolerance,
            "P0": P0,
            "parametrisation": parametrisation,
            "P_theta0": P_theta0,
            "P_xtheta0": P_xtheta0,
            "Q_theta": Q_theta,
            "variant": variant,
            "return_trajectory": return_trajectory,
        }.items()
        if value is not None
    }
    if not isinstance(method, str) or method not in _OPTIONS:
        raise ModelError(f"method must be one of {METHODS}, got {method!r}.")
    stray = sorted(set(given) - _OPTIONS[method])
    if stray:
        owners = {name: [m for m in METHODS if name in _OPTIONS[m]] for name in stray}
        described = ", ".join(f"{name} (for method={owners[name]})" for name in stray)
        raise ModelError(f"option(s) {described} do not apply to method={method!r}; remove them.")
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
            constraint="psd" if constraint is None else constraint,
            rank_rtol=DEFAULT_RANK_RTOL if rank_rtol is None else rank_rtol,
            refine=False if refine is None else refine,
            max_iterations=DEFAULT_MAX_ITERATIONS if max_iterations is None else max_iterations,
            tolerance=DEFAULT_TOLERANCE if tolerance is None else tolerance,
        )
    if Q0 is None or R0 is None:
        raise ModelError(f"method={method!r} needs initial guesses Q0 and R0.")
    recursive: dict[str, Any] = {
        k: v for k, v in given.items() if k not in ("Q0", "R0") and k in _OPTIONS[method]
    }
    if method == "ekf":
        recursive["variant"] = "ekf"
    return estimate_threeom(model, measurements, Q0=Q0, R0=R0, **recursive)
