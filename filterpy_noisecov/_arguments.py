"""Model-aware argument checks (inputs, initial states, filter gains), done once at the boundary.

These take a :class:`~filterpy_noisecov.LinearModel`, so they live above
``_model`` (the model-free checks in ``_validation`` are what ``_model`` uses).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from ._linalg import FloatArray, spectral_radius
from ._model import LinearModel
from ._validation import as_float_array, as_matrix, as_time_series
from .exceptions import DataError, DimensionError, UnstableFilterError

__all__ = ["as_initial_state", "as_inputs", "check_filter_gain", "closed_loop_matrix"]


def as_inputs(model: LinearModel, inputs: ArrayLike | None, measurements: FloatArray) -> FloatArray:
    """Validate known inputs against the model and the measurement array's time axes."""
    if model.n_inputs == 0:
        if inputs is not None:
            raise DimensionError(
                "inputs were given but the model has no known inputs; build the LinearModel "
                "with B (and D) to use them."
            )
        return np.zeros((*measurements.shape[:-1], 0))
    if inputs is None:
        raise DimensionError(
            f"the model has {model.n_inputs} known input(s) (B/D) but inputs is None; pass "
            f"inputs of shape ({measurements.shape[-2]}, {model.n_inputs}), time-first."
        )
    u = as_time_series(inputs, "inputs", model.n_inputs, channel_name="n_inputs")
    if u.shape[-2] != measurements.shape[-2] or (
        u.ndim == 3 and (measurements.ndim != 3 or u.shape[0] != measurements.shape[0])
    ):
        raise DimensionError(
            f"inputs has shape {u.shape} but measurements has shape {measurements.shape}; "
            "both need the same runs and samples: inputs (..., n_samples, n_inputs)."
        )
    return np.asarray(np.broadcast_to(u, (*measurements.shape[:-1], model.n_inputs)))


def as_initial_state(model: LinearModel, x0: ArrayLike | None, lead: tuple[int, ...]) -> FloatArray:
    """Initial state of shape ``(n,)`` or one per run ``(n_runs, n)``; default zeros."""
    if x0 is None:
        return np.zeros(model.n_states)
    arr = as_float_array(x0, "x0")
    if arr.ndim == 2 and arr.shape[1] == 1 and arr.shape[0] == model.n_states:
        arr = arr[:, 0]  # a filterpy-style (n, 1) column
    ok = arr.shape == (model.n_states,) or (len(lead) == 1 and arr.shape == (*lead, model.n_states))
    if not ok:
        want = f"({model.n_states},)" + (f" or ({lead[0]}, {model.n_states})" if lead else "")
        raise DimensionError(f"x0 has shape {arr.shape} but should be {want}.")
    if not np.all(np.isfinite(arr)):
        raise DataError("x0 contains NaN or infinite values; all entries must be finite.")
    return arr


def closed_loop_matrix(model: LinearModel, filter_gain: FloatArray) -> FloatArray:
    """Prediction-error dynamics ``Fbar = F - K_p H = F (I - L H)``."""
    return np.asarray(model.F @ (np.eye(model.n_states) - filter_gain @ model.H))


def check_filter_gain(
    model: LinearModel,
    filter_gain: ArrayLike,
    *,
    radius: Callable[[FloatArray], float] | None = None,
) -> FloatArray:
    """Validate a filter-form gain's shape and the stability of ``F - K_p H``.

    ``radius`` computes ``rho(F - K_p H)`` of the checked gain (default: from
    scratch); callers that remember it per gain pass their own.
    """
    model.require_time_invariant("a fixed-gain innovation filter")
    L = as_matrix(filter_gain, "filter_gain", (model.n_states, model.n_outputs), allow_scalar=True)
    rho = spectral_radius(closed_loop_matrix(model, L)) if radius is None else radius(L)
    if rho >= 1.0:
        if not np.any(L):
            raise UnstableFilterError(
                f"the K = 0 predictor needs a stable F, but rho(F) = {rho:.6g} >= 1; "
                "pass a stabilising filter_gain, or Q0 and R0 so the steady-state gain is used."
            )
        raise UnstableFilterError(
            f"the innovation filter is unstable: rho(F - K_p H) = {rho:.6g} >= 1 with "
            "K_p = F @ filter_gain; pass a stabilising filter-form gain (e.g. from "
            "steady_state_gain(model, Q0, R0).filter_gain)."
        )
    return L
