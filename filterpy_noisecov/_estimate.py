"""The single entry point :func:`estimate`, dispatching on ``method`` through the registry."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ._model import LinearModel
from ._result import NoiseCovEstimate
from ._validation import batch_size
from .estimators import cm as _cm  # noqa: F401 - registers "cm"
from .estimators import mle as _mle  # noqa: F401 - registers "mle"
from .estimators import threeom as _threeom  # noqa: F401 - registers "threeom" and "ekf"
from .estimators._dask_cm import is_dask_data
from .estimators._fleet import fleet_error, is_fleet
from .estimators._registry import Data, get, make_options, methods
from .exceptions import ModelError

__all__ = ["METHODS", "estimate"]

#: The built-in methods; ``estimators._registry.methods()`` also lists those registered later.
METHODS = methods()


def estimate(
    model: LinearModel,
    measurements: ArrayLike,
    *,
    method: str = "cm",
    inputs: ArrayLike | None = None,
    x0: ArrayLike | None = None,
    **options: Any,
) -> NoiseCovEstimate:
    """Estimate the noise covariances ``Q`` and ``R`` of ``model`` from measurements.

    Parameters
    ----------
    model : LinearModel
        The linear model (F, H, and optionally G, B, D).
    measurements : (N, p) or (n_runs, N, p) array_like, or list of (N_i, p)
        Time-first measurement log(s); a leading batch axis gives batched
        results (``Q`` of shape ``(n_runs, g, g)``). A *list* (or tuple) of
        logs of any lengths is a fleet, pooled into one estimate
        (``method="cm"`` only; the list form decides, not the lengths: stack
        equal-length logs into an array for per-run estimates); CM's
        ``per_log=True`` adds each log's own estimate. For CM, ``dask.array``
        logs (or lists of them) run as a task graph on the active Dask
        scheduler, a long log in parallel chunks, exactly (see the docs page
        "Fleets, long logs and Dask" and :func:`dask_log`).
    method : {"cm", "threeom", "ekf"}
        ``"cm"``: correlation method / autocovariance least squares
        (:func:`estimate_cm`), with a given filter gain, the steady-state gain
        of ``(Q0, R0)``, or the K = 0 predictor (``filter_gain`` of zeros).
        ``"threeom"``: the recursive third-order-moment estimator
        (:func:`estimate_threeom`), also for time-varying models.
        ``"ekf"``: the plain augmented EKF, a baseline that cannot learn Q.
        Any method registered with
        :func:`filterpy_noisecov.estimators._registry.register` is accepted.
    inputs : (N, m) or (n_runs, N, m) array_like, optional
        Known inputs (required when the model has ``B``/``D``); for a fleet a
        list with one entry per log.
    x0 : (n,) or (n_runs, n) array_like, optional
        Prior state estimate of the first measurement (zeros); for a fleet a
        list with one entry (or None) per log.
    **options
        The method's options, e.g. ``Q0``, ``R0``, ``structure`` (every
        method) and ``filter_gain``, ``n_lags``, ``refine`` (CM) or ``P0``,
        ``parametrisation`` (3-OM); each is documented with its method's
        function. A name the method does not take raises a ``ModelError``
        that names the method it belongs to.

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
    estimator = get(method)
    if estimator.name != "cm" and is_dask_data(measurements):
        raise ModelError(
            f"measurements is a dask array (or a list with one), which method={estimator.name!r} "
            "does not take: the correlation method (method='cm') runs on dask, chunk by chunk; "
            "for this method load the log into memory first (numpy.asarray(z))."
        )
    fleet = isinstance(model, LinearModel) and is_fleet(measurements, model.n_outputs)
    if fleet and not estimator.fleets:
        raise fleet_error(estimator.name)
    result = estimator.run(model, Data(measurements, inputs, x0), make_options(method, options))
    runs = None if fleet else batch_size(measurements, model.n_outputs)
    _check_shapes(estimator.name, result, model, runs)
    return result


def _check_shapes(
    name: str, result: NoiseCovEstimate, model: LinearModel, runs: int | None
) -> None:
    """A registered estimator's Q and R have the shapes its data ask for (one per run)."""
    batch = () if runs is None else (runs,)
    for label, matrix, size in (("Q", result.Q, model.n_noise), ("R", result.R, model.n_outputs)):
        expected = (*batch, size, size)
        if np.shape(matrix) != expected:
            raise ModelError(
                f"method {name!r} returned {label} of shape {np.shape(matrix)}, expected "
                f"{expected}: the estimator breaks the registry's contract (one (m, m) matrix "
                "per run; see docs/architecture.md)."
            )
