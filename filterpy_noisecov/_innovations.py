"""Fixed-gain innovation sequences (the filter kernels CM and the diagnostics run on)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ._gain import check_filter_gain
from ._linalg import FloatArray, SchurForm, right_multiply
from ._model import LinearModel
from ._validation import as_float_array, as_time_series
from .exceptions import DimensionError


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
        raise DimensionError("x0 contains NaN or infinite values.")
    return arr


def innovations(
    model: LinearModel,
    measurements: ArrayLike,
    *,
    filter_gain: ArrayLike,
    inputs: ArrayLike | None = None,
    x0: ArrayLike | None = None,
) -> FloatArray:
    """Innovations ``e[k] = z[k] - H x[k|k-1] - D u[k]`` of a fixed-gain filter.

    The filter runs ``x[k|k] = x[k|k-1] + L e[k]``,
    ``x[k+1|k] = F x[k|k] + B u[k]`` from the prior ``x[0|-1] = x0``, i.e. the
    first innovation is ``z[0] - H x0 - D u[0]`` (filterpy's
    ``update_steadystate`` then ``predict_steadystate``). The whole log is
    processed as one linear recursion (Schur form plus ``lfilter``), with no
    Python loop over samples, and a leading batch axis runs many logs at once.

    Parameters
    ----------
    model : LinearModel
    measurements : (N, p) or (n_runs, N, p) array_like
    filter_gain : (n, p) array_like
        Filter-form gain ``L``; ``F - F L H`` must be stable.
    inputs : (N, m) or (n_runs, N, m) array_like, optional
        Known inputs; required when the model has ``B``/``D``.
    x0 : (n,) or (n_runs, n) array_like, optional
        Prior state estimate ``x[0|-1]``; zeros by default.

    Returns
    -------
    ndarray
        Innovations with the shape of ``measurements``.

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel, innovations
    >>> e = innovations(LinearModel([[0.9]], [[1.0]]), np.ones((3, 1)), filter_gain=[[0.5]])
    >>> e[:, 0]
    array([1.   , 0.55 , 0.3475])
    """
    model.require_discrete("the innovation filter")
    z = as_time_series(measurements, "measurements", model.n_outputs, channel_name="n_outputs")
    L = check_filter_gain(model, filter_gain)
    u = as_inputs(model, inputs, z)
    start = as_initial_state(model, x0, z.shape[:-2])
    return fixed_gain_innovations(model, z, L, u, start)


def fixed_gain_innovations(
    model: LinearModel,
    z: FloatArray,
    filter_gain: FloatArray,
    u: FloatArray,
    x0: FloatArray,
    schur: SchurForm | None = None,
) -> FloatArray:
    """Unchecked kernel of :func:`innovations` (arguments already validated)."""
    return innovation_chunk(model, z, filter_gain, u, x0, schur)[0]


def innovation_chunk(
    model: LinearModel,
    z: FloatArray,
    filter_gain: FloatArray,
    u: FloatArray,
    x0: FloatArray,
    schur: SchurForm | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Innovations of one stretch of data and the prior state after it (to continue)."""
    Kp = model.F @ filter_gain
    Fbar = model.F - Kp @ model.H
    schur = SchurForm(Fbar) if schur is None else schur
    drive = right_multiply(z, Kp.T)
    if model.n_inputs:
        drive = drive + right_multiply(u, (model.B - Kp @ model.D).T)
    x_prior = schur.recursion(drive, x0)
    e = z - right_multiply(x_prior, model.H.T)
    if model.n_inputs:
        e = e - right_multiply(u, model.D.T)
    x_next = x_prior[..., -1, :] @ Fbar.T + drive[..., -1, :]
    return np.asarray(e), np.asarray(x_next)


#: Elements (runs x samples x states) per chunk of the streamed innovation filter.
CHUNK_ELEMENTS = 2**20


def streamed_autocovariance(
    model: LinearModel,
    z: FloatArray,
    filter_gain: FloatArray,
    u: FloatArray,
    x0: FloatArray,
    n_lags: int,
    burn_in: int,
) -> FloatArray:
    """Sample autocovariances of the innovations without holding them all in memory.

    The log is filtered in time chunks (the state carried across), and the
    lagged products are accumulated with the last ``n_lags - 1`` innovations of
    the previous chunk, so the working memory is ``O(chunk * n)`` on top of the
    data. Equal to ``lagged_products(innovations[burn_in:], n_lags)``.
    """
    n_samples = z.shape[-2]
    lead = z.shape[:-2]
    runs = int(np.prod(lead)) if lead else 1
    chunk = max(256, CHUNK_ELEMENTS // max(runs * max(model.n_states, model.n_outputs), 1))
    Kp = model.F @ filter_gain
    schur = SchurForm(model.F - Kp @ model.H)
    p = model.n_outputs
    sums = np.zeros((*lead, n_lags, p, p))
    prev = np.zeros((*lead, 0, p))
    state = x0
    for start in range(0, n_samples, chunk):
        stop = min(start + chunk, n_samples)
        e, state = innovation_chunk(
            model, z[..., start:stop, :], filter_gain, u[..., start:stop, :], state, schur
        )
        if stop <= burn_in:
            continue
        kept = e[..., max(burn_in - start, 0) :, :]
        ext = np.concatenate([prev, kept], axis=-2)
        offset = prev.shape[-2]
        for j in range(n_lags):
            first = max(offset, j)
            later = ext[..., first:, :]
            earlier = ext[..., first - j : ext.shape[-2] - j, :]
            sums[..., j, :, :] += np.swapaxes(later, -1, -2) @ earlier
        prev = ext[..., ext.shape[-2] - (n_lags - 1) :, :] if n_lags > 1 else ext[..., :0, :]
    kept_total = n_samples - burn_in
    return np.asarray(sums / (kept_total - np.arange(n_lags))[:, None, None])
