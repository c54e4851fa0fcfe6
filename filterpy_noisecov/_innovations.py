"""Fixed-gain innovation sequences (the filter kernels CM and the diagnostics run on)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ._arguments import as_initial_state, as_inputs, check_filter_gain
from ._filters import InnovationFilter, innovation_filter
from ._linalg import FloatArray
from ._model import LinearModel
from ._threads import blas_limited
from ._validation import as_time_series

__all__ = ["CHUNK_ELEMENTS", "chunk_length", "filtered_innovations", "innovations"]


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
    processed in chunks by linear filters (``lfilter`` on transfer functions for
    small models, the Schur-form recursion otherwise; see
    :mod:`filterpy_noisecov._filters`), with no Python loop over samples and
    bounded temporaries, and a leading batch axis runs many logs at once.

    Missing entries (NaN, None or masked) do not correct the state: the filter
    updates with the observed part of a vector and predicts open-loop through a
    missing step; their innovations are NaN.

    Parameters
    ----------
    model : LinearModel
    measurements : (N, p) or (n_runs, N, p) array_like
        NaN marks a missing entry.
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
    z = as_time_series(
        measurements, "measurements", model.n_outputs, channel_name="n_outputs", allow_missing=True
    )
    L = check_filter_gain(model, filter_gain)
    u = as_inputs(model, inputs, z)
    start = as_initial_state(model, x0, z.shape[:-2])
    missing = np.isnan(z)
    if missing.any():
        from ._gapped_filter import ObservedPattern, gapped_innovations  # it builds on this one

        e = gapped_innovations(model, ObservedPattern.of(z), L, u, start)
        e[missing] = np.nan  # no innovation where nothing was measured
        return e
    return filtered_innovations(model, z, L, u, start)


#: Elements (runs x samples x channels) per chunk of a pass over a log: bounds the
#: temporaries of the filter (32 MiB each) whatever the log's length.
CHUNK_ELEMENTS = 2**22


def chunk_length(kernel: InnovationFilter, z: FloatArray) -> int:
    """Samples per chunk of a pass of ``kernel`` over ``z`` (at least 256)."""
    runs = int(np.prod(z.shape[:-2])) if z.ndim > 2 else 1
    return max(256, CHUNK_ELEMENTS // max(runs * kernel.width, 1))


@blas_limited
def filtered_innovations(
    model: LinearModel, z: FloatArray, filter_gain: FloatArray, u: FloatArray, x0: FloatArray
) -> FloatArray:
    """Innovations of checked arrays, filtered chunk by chunk into one output array."""
    kernel = innovation_filter(model, filter_gain)
    e = np.empty(z.shape)
    state = kernel.start(x0)
    step = chunk_length(kernel, z)
    for begin in range(0, z.shape[-2], step):
        stop = begin + step
        e[..., begin:stop, :], state = kernel.run(
            z[..., begin:stop, :], u[..., begin:stop, :], state
        )
    return e
