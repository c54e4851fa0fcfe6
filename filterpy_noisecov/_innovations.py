"""Fixed-gain innovation sequences (the filter kernels CM and the diagnostics run on).

A missing entry of ``z[k]`` (NaN) does not correct the state: the filter updates with the
observed part of the vector (``x[k|k] = x[k|k-1] + L M_k e[k]``, ``M_k`` the diagonal mask
of observed entries) and predicts open-loop through a fully missing step
(:func:`gapped_innovations`). The same recursion runs time-varying models (``F_k``,
``H_k``, ... with a leading time axis) and time-varying gains ``L_k``. Gap-free,
time-invariant logs keep the vectorised kernels of :mod:`filterpy_noisecov._filters`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg.lapack
from numpy.typing import ArrayLike

from ._arguments import as_initial_state, as_inputs, check_filter_gain, closed_loop_matrix
from ._filters import InnovationFilter, SchurFilter, innovation_filter
from ._linalg import FloatArray, power_stack
from ._model import LinearModel
from ._threads import blas_limited
from ._validation import as_time_series

__all__ = [
    "CHUNK_ELEMENTS",
    "MAX_POWER_ELEMENTS",
    "ObservedPattern",
    "chunk_length",
    "continued_gapped_innovations",
    "end_state",
    "filter_horizon",
    "filtered_innovations",
    "gapped_innovations",
    "innovations",
    "step_matrix",
]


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


BoolArray = np.ndarray[tuple[int, ...], np.dtype[np.bool_]]


@dataclass(frozen=True, eq=False)
class ObservedPattern:
    """Which entries of a ``(..., N, p)`` log were observed.

    ``observed`` is True where a value was measured; ``filled`` is the log with
    its missing entries set to zero (never used as data: every sum that reads it
    is weighted by ``observed``).
    """

    observed: BoolArray
    filled: FloatArray

    @classmethod
    def of(cls, z: FloatArray) -> ObservedPattern:
        """The pattern of a log whose missing entries are NaN."""
        observed = ~np.isnan(z)
        return cls(observed, np.where(observed, z, 0.0))

    @property
    def n_observed(self) -> int:
        """Observed scalar entries (all runs)."""
        return int(np.count_nonzero(self.observed))


def step_matrix(matrix: FloatArray, k: int) -> FloatArray:
    """Step ``k`` of a model matrix that may carry a leading time axis."""
    return matrix[k] if matrix.ndim == 3 else matrix


def gapped_innovations(
    model: LinearModel,
    pattern: ObservedPattern,
    gains: FloatArray,
    u: FloatArray,
    x0: FloatArray,
) -> FloatArray:
    """Innovations of the fixed-gain filter through the gaps (zero at missing entries).

    ``gains`` is the filter-form gain ``L`` ``(n, p)`` or one per step ``(N, n, p)``;
    the filter starts from the prior ``x0`` (``(n,)`` or ``(n_runs, n)``).

    A time-invariant model with a fixed gain runs the gap-free kernels twice
    (:func:`_superposed`); otherwise the recursion takes one step per sample,
    vectorised over runs.
    """
    if not model.is_time_varying and gains.ndim == 2:
        superposed = _superposed(model, pattern, gains, u, x0)
        if superposed is not None:
            return superposed
    return _stepped(model, pattern, gains, u, x0)


#: The impulse response of the gap-free filter is cut where ``||Fbar^t||`` is below this.
RESPONSE_CUT = 1e-17
#: Longest impulse response (steps) and widest band (missing entries) of the superposition.
MAX_RESPONSE = 4096
MAX_BAND = 2048


def continued_gapped_innovations(
    model: LinearModel,
    pattern: ObservedPattern,
    filter_gain: FloatArray,
    u: FloatArray,
    x0: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """:func:`gapped_innovations` of one stretch of a log of a time-invariant model with a
    fixed gain, and the prior estimate ``x[N|N-1]`` after its last sample (the ``x0`` that
    continues the filter over the next stretch: a log streamed in chunks).

    The innovations are those of :func:`gapped_innovations`; the end state is the base
    filter's on the completed log of the superposition (:func:`_superposed`, which equals
    the gapped filter there), by :func:`end_state`; or the step-by-step recursion's when
    the superposition does not apply.
    """
    completion = _completion(model, pattern, filter_gain, u, x0)
    if completion is None:
        return _stepped_with_state(model, pattern, filter_gain, u, x0)
    aug, completed, u_aug, L_base, horizon = completion
    e = filtered_innovations(aug, completed, L_base, u_aug, x0)
    e[~pattern.observed] = 0.0
    return e, end_state(aug, completed, L_base, u_aug, x0, horizon)


def filter_horizon(model: LinearModel, filter_gain: FloatArray) -> int | None:
    """Steps after which the gap-free filter has forgotten its start to below round-off
    (``||Fbar^t||_F <= 1e-17``; None beyond 4096 steps)."""
    return _response_horizon(closed_loop_matrix(model, filter_gain))


#: Most entries of the stack of powers of ``Fbar`` that :func:`end_state` builds (8 MiB).
MAX_POWER_ELEMENTS = 2**20


def end_state(
    model: LinearModel,
    z: FloatArray,
    filter_gain: FloatArray,
    u: FloatArray,
    x0: FloatArray,
    horizon: int | None,
    powers: FloatArray | None = None,
) -> FloatArray:
    """The prior estimate ``x[N|N-1]`` after the gap-free filter ran over one log ``z``
    ``(N, p)`` from ``x0``.

    ``x[N] = Fbar^N x0 + sum_k Fbar^(N-1-k) d[k]`` (``d[k] = K_p z[k] + (B - K_p D) u[k]``)
    over the last ``horizon`` samples only (:func:`filter_horizon`), from zero: the state
    before them enters with ``Fbar^horizon``, below round-off of the state itself.
    ``powers`` (``Fbar^0, Fbar^1, ...``) when the caller has them; the Schur-form
    recursion when the stack would be large (a slow filter, many states).
    """
    if horizon is not None and z.shape[-2] > horizon:
        z, u, x0 = z[-horizon:], u[-horizon:], np.zeros_like(x0)
    steps, n = z.shape[-2], model.n_states
    if powers is None or powers.shape[0] <= steps:
        if (steps + 1) * n * n > MAX_POWER_ELEMENTS:
            return SchurFilter(model, filter_gain).run(z, u, x0)[1]
        powers = power_stack(np.eye(n), closed_loop_matrix(model, filter_gain), steps + 1)
    Kp = model.F @ filter_gain
    drive = z @ Kp.T
    if model.n_inputs:
        drive = drive + u @ (model.B - Kp @ model.D).T
    x = np.einsum("tij,tj->i", powers[:steps], drive[::-1]) + powers[steps] @ x0
    return np.asarray(x)


def _completion(
    model: LinearModel, pattern: ObservedPattern, L: FloatArray, u: FloatArray, x0: FloatArray
) -> tuple[LinearModel, FloatArray, FloatArray, FloatArray, int] | None:
    """The bases :func:`_superposed` tries, in its order: the first completed log that
    works, with its augmented model, inputs and base gain (None if none does)."""
    observed = pattern.observed
    runs_obs = observed.reshape(-1, *observed.shape[-2:])
    majority = runs_obs.mean(axis=(0, 1)) >= 0.5
    for base in (majority, np.ones_like(majority)) if not majority.all() else (majority,):
        if not base.any():
            continue
        out = _completed_on(model, pattern, L, u, x0, base)
        if out is not None:
            return out
    return None


def _superposed(
    model: LinearModel, pattern: ObservedPattern, L: FloatArray, u: FloatArray, x0: FloatArray
) -> FloatArray | None:
    """The gapped filter as a gap-free one on a completed log (None if too costly).

    A *base* filter corrects with the entries observed most of the time (all of them,
    unless a sensor reports less than half the time, like a slow one) and is run by the
    gap-free kernels. Where the log departs from the base, the gapped filter is matched
    exactly: a missing base entry is replaced by the filter's own prediction of it (its
    innovation is then zero, so it corrects nothing), and an observed entry outside the
    base adds its correction ``F L_a e_a`` as a known input. The base innovations are
    affine in those unknowns, through the base filter's impulse response
    ``H Fbar_b^(t-1) F L``, so matching them is a unit lower-triangular system, banded
    because the response decays: solved once per run (LAPACK ``tbtrs``), then the
    completed log is filtered. Exact up to the cut of the response (``||Fbar^t|| < 1e-17``).
    """
    completion = _completion(model, pattern, L, u, x0)
    if completion is None:
        return None
    aug, completed, u_aug, L_base, _ = completion
    e = filtered_innovations(aug, completed, L_base, u_aug, x0)
    e[~pattern.observed] = 0.0
    return e


def _completed_on(
    model: LinearModel,
    pattern: ObservedPattern,
    L: FloatArray,
    u: FloatArray,
    x0: FloatArray,
    base: np.ndarray,
) -> tuple[LinearModel, FloatArray, FloatArray, FloatArray, int] | None:
    """The completed log of :func:`_superposed` with the base filter of the entries
    ``base``: the augmented model, the completed log, its inputs, the base gain (the
    base filter on them is the gapped filter) and that filter's horizon; None when too
    costly."""
    z, observed = pattern.filled, pattern.observed
    L_base = L * base
    horizon = _response_horizon(closed_loop_matrix(model, L_base))
    if horizon is None:
        return None
    powers = power_stack(np.eye(model.n_states), closed_loop_matrix(model, L_base), horizon)
    # response[t - 1] = H Fbar_b^(t-1) F L: how a correction along F L_a at step k moves
    # the base innovations at step k + t.
    response = model.H @ powers[:horizon] @ (model.F @ L)
    outside = np.flatnonzero(~base)  # their corrections enter as extra known inputs
    if outside.size:
        aug = LinearModel(
            model.F,
            model.H,
            G=model.G,
            B=np.hstack([model.B, model.F @ L[:, outside]]),
            D=np.hstack([model.D, np.zeros((model.n_outputs, outside.size))]),
        )
        u = np.concatenate([u, np.zeros((*u.shape[:-1], outside.size))], axis=-1)
    else:
        aug = model
        u = np.array(u)  # written below (the caller's may be a read-only view)
    slot = np.full(model.n_outputs, -1)
    slot[outside] = model.n_inputs + np.arange(outside.size)
    completed = z.copy()
    flat_z = completed.reshape(-1, *z.shape[-2:])
    flat_u = u.reshape(flat_z.shape[0], *u.shape[-2:])
    e0 = filtered_innovations(aug, z, L_base, u, x0).reshape(flat_z.shape)
    for r in range(flat_z.shape[0]):
        departs = observed[r] != base[None, :] if observed.ndim == 3 else observed != base
        steps, entries = np.nonzero(departs)
        if steps.size == 0:
            continue
        # +1: a missing base entry (its value unknown); -1: an observed outside entry
        # (its correction unknown).
        sign = np.where(base[entries], 1.0, -1.0)
        s = _departures(response, steps, entries, sign, -sign * e0[r, steps, entries])
        if s is None:
            return None
        inside = base[entries]
        flat_z[r, steps[inside], entries[inside]] = s[inside]
        if not inside.all():  # (u is the caller's read-only inputs when nothing is outside)
            flat_u[r, steps[~inside], slot[entries[~inside]]] = s[~inside]
    return aug, completed, u, L_base, horizon


def _response_horizon(Fbar: FloatArray) -> int | None:
    """The first ``t`` with ``||Fbar^t||_F <= RESPONSE_CUT`` (None beyond MAX_RESPONSE)."""
    count = 64
    while True:
        powers = power_stack(np.eye(Fbar.shape[0]), Fbar, count + 1)
        with np.errstate(invalid="ignore"):
            small = np.sqrt(np.einsum("kab,kab->k", powers, powers)) <= RESPONSE_CUT
        if small.any():
            return int(np.argmax(small))
        if count >= MAX_RESPONSE:
            return None
        count = min(4 * count, MAX_RESPONSE)


def _departures(
    response: FloatArray, steps: np.ndarray, entries: np.ndarray, sign: FloatArray, rhs: FloatArray
) -> FloatArray | None:
    """Solve ``s_i - sign_i sum_j R(i, j) s_j = rhs_i`` over the earlier departures ``j``
    within the response's reach (``R(i, j) = response[t_i - t_j - 1][a_i, a_j]``):
    unit lower triangular and banded."""
    horizon = response.shape[0]
    # Band width: the most departures within `horizon` steps before any departure.
    first_in_reach = np.searchsorted(steps, steps - horizon, side="left")
    band = int(np.max(np.arange(steps.size) - first_in_reach, initial=0))
    if band > MAX_BAND:
        return None
    m = steps.size
    # LAPACK's lower band layout ab[o, j] = A[j + o, j], built as its Fortran-ordered
    # transpose (tbtrs would copy a C-ordered one).
    band_t = np.zeros((m, band + 1))
    for o in range(1, band + 1):
        lag = steps[o:] - steps[: m - o]
        ok = lag <= horizon  # lag >= 1 too: entries of one step do not interact
        ok &= lag >= 1
        earlier = np.flatnonzero(ok)
        later = earlier + o
        band_t[earlier, o] = (
            -sign[later] * response[lag[earlier] - 1, entries[later], entries[earlier]]
        )
    y, info = scipy.linalg.lapack.dtbtrs(band_t.T, rhs[:, None], uplo="L", diag="U")
    return np.asarray(y[:, 0]) if info == 0 else None


def _stepped(
    model: LinearModel,
    pattern: ObservedPattern,
    gains: FloatArray,
    u: FloatArray,
    x0: FloatArray,
) -> FloatArray:
    """The gapped recursion one step per sample (time-varying models and gains)."""
    return _stepped_with_state(model, pattern, gains, u, x0)[0]


def _stepped_with_state(
    model: LinearModel,
    pattern: ObservedPattern,
    gains: FloatArray,
    u: FloatArray,
    x0: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """:func:`_stepped` and the prior estimate after the last sample."""
    z, observed = pattern.filled, pattern.observed
    lead, (n_samples, _) = z.shape[:-2], z.shape[-2:]
    x = np.broadcast_to(x0, (*lead, model.n_states)).astype(np.float64)
    e = np.empty_like(z)
    F, H, B, D = model.F, model.H, model.B, model.D
    inputs = model.n_inputs > 0
    for k in range(n_samples):
        Fk, Hk, Lk = step_matrix(F, k), step_matrix(H, k), step_matrix(gains, k)
        ek = z[..., k, :] - x @ Hk.T
        if inputs:
            ek -= u[..., k, :] @ step_matrix(D, k).T
        ek *= observed[..., k, :]
        e[..., k, :] = ek
        x = (x + ek @ Lk.T) @ Fk.T
        if inputs:
            x += u[..., k, :] @ step_matrix(B, k).T
    return e, x
