"""Fixed-gain innovation sequences (the filter kernels CM and the diagnostics run on)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ._arguments import as_initial_state, as_inputs, check_filter_gain
from ._linalg import FloatArray, SchurForm, right_multiply
from ._model import LinearModel
from ._validation import as_time_series

__all__ = ["innovation_chunk", "innovations"]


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
    return innovation_chunk(model, z, L, u, start)[0]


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
