"""The fixed-gain innovation filter through missing samples, and lag sums over observed pairs.

A missing entry of ``z[k]`` (NaN) does not correct the state: the filter updates with the
observed part of the vector (``x[k|k] = x[k|k-1] + L M_k e[k]``, ``M_k`` the diagonal mask
of observed entries) and predicts open-loop through a fully missing step. The same
recursion runs time-varying models (``F_k``, ``H_k``, ... with a leading time axis) and
time-varying gains ``L_k``. Gap-free, time-invariant logs never come here: they keep the
vectorised kernels of :mod:`filterpy_noisecov._filters`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg.lapack

from ._arguments import closed_loop_matrix
from ._innovations import filtered_innovations
from ._linalg import FloatArray, power_stack
from ._model import LinearModel

__all__ = [
    "MaskedLagSums",
    "ObservedPattern",
    "gapped_innovations",
    "masked_lag_sums",
    "step_matrix",
]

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
        observed = ~np.isnan(z)
        return cls(observed, np.where(observed, z, 0.0))

    @property
    def any_missing(self) -> bool:
        return not bool(self.observed.all())

    @property
    def n_observed(self) -> int:
        """Observed scalar entries (all runs)."""
        return int(np.count_nonzero(self.observed))

    def same_for_all_runs(self) -> bool:
        """True for one log, or a batch whose runs all miss the same entries."""
        obs = self.observed
        return obs.ndim == 2 or bool(np.all(obs == obs[:1]))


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


def _superposed(
    model: LinearModel, pattern: ObservedPattern, L: FloatArray, u: FloatArray, x0: FloatArray
) -> FloatArray | None:
    """The gapped filter as the gap-free one on a completed log (None if too costly).

    The gapped filter equals the gap-free filter run on the log with each missing entry
    replaced by the filter's own prediction of it (its innovation is then zero, so it
    corrects nothing). The gap-free innovations are affine in those values ``y``:
    ``e = e0 + T y`` with ``T`` the filter's impulse response ``delta - H Fbar^(t-1) F L``,
    so ``e_missing = 0`` is a unit lower-triangular system, banded because the response
    decays: solved once per run (LAPACK ``tbtrs``), then the completed log is filtered.
    Exact up to the cut of the response (``||Fbar^t|| < 1e-17``).
    """
    z, observed = pattern.filled, pattern.observed
    horizon = _response_horizon(closed_loop_matrix(model, L))
    if horizon is None:
        return None
    powers = power_stack(np.eye(model.n_states), closed_loop_matrix(model, L), horizon)
    # response[t - 1] = H Fbar^(t-1) F L: how z at step k moves e at step k + t.
    response = model.H @ powers[:horizon] @ (model.F @ L)
    lead = z.shape[:-2]
    runs_obs = observed.reshape(-1, *observed.shape[-2:])
    completed = z.copy()
    flat_completed = completed.reshape(-1, *z.shape[-2:])
    e0 = filtered_innovations(model, z, L, u, x0).reshape(-1, *z.shape[-2:])
    for r in range(runs_obs.shape[0]):
        steps, entries = np.nonzero(~runs_obs[r])
        if steps.size == 0:
            continue
        y = _missing_values(response, steps, entries, -e0[r, steps, entries])
        if y is None:
            return None
        flat_completed[r, steps, entries] = y
    e = filtered_innovations(model, completed, L, u, x0)
    e[~observed] = 0.0
    return e.reshape(*lead, *z.shape[-2:]) if lead else e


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


def _missing_values(
    response: FloatArray, steps: np.ndarray, entries: np.ndarray, rhs: FloatArray
) -> FloatArray | None:
    """Solve ``(I + N) y = rhs`` for the banded strictly lower ``N`` of the missing entries."""
    horizon = response.shape[0]
    # Band width: the most missing entries within `horizon` steps before any missing entry.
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
        later = np.flatnonzero(ok)
        band_t[later, o] = -response[lag[later] - 1, entries[later + o], entries[later]]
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
    return e


@dataclass(frozen=True, eq=False)
class MaskedLagSums:
    """``sum_k e[k+j] e[k]^T`` over the observed pairs with ``k >= burn_in``, and their counts,
    for the whole log and for contiguous batches of it (for batch-means standard errors).

    ``sums`` and ``counts`` are ``(..., n_lags, p, p)``; ``batch_sums`` and
    ``batch_counts`` ``(..., n_batches, n_lags, p, p)``, the batches split by the
    earlier sample of each pair.
    """

    sums: FloatArray
    counts: FloatArray
    batch_sums: FloatArray
    batch_counts: FloatArray

    @property
    def autocovariance(self) -> FloatArray:
        """The sample autocovariances over the observed pairs (NaN where no pair exists)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.asarray(np.where(self.counts > 0, self.sums / self.counts, np.nan))


def masked_lag_sums(
    e: FloatArray, observed: BoolArray, n_lags: int, burn_in: int, n_batches: int
) -> MaskedLagSums:
    """Lag sums of innovations ``e`` (zero at missing entries) over the observed pairs."""
    n_samples = e.shape[-2]
    weights = observed.astype(np.float64)
    edges = np.linspace(burn_in, n_samples, n_batches + 1).astype(np.intp)
    lead, p = e.shape[:-2], e.shape[-1]
    batch_sums = np.zeros((*lead, n_batches, n_lags, p, p))
    batch_counts = np.zeros_like(batch_sums)
    for j in range(n_lags):
        later, earlier = e[..., burn_in + j :, :], e[..., burn_in : n_samples - j, :]
        w_later, w_earlier = (
            weights[..., burn_in + j :, :],
            weights[..., burn_in : n_samples - j, :],
        )
        starts = np.minimum(edges[:-1] - burn_in, max(n_samples - j - burn_in - 1, 0))
        if later.shape[-2] == 0:
            continue
        products = later[..., :, None] * earlier[..., None, :]  # (..., pairs, p, p)
        pairs = w_later[..., :, None] * w_earlier[..., None, :]
        # The pairs of batch b start at its first earlier sample (empty batches sum nothing).
        sums = np.add.reduceat(products, starts, axis=-3)
        counts = np.add.reduceat(pairs, starts, axis=-3)
        empty = np.append(starts[1:] <= starts[:-1], False)
        sums[..., empty, :, :] = 0.0
        counts[..., empty, :, :] = 0.0
        batch_sums[..., j, :, :] = sums
        batch_counts[..., j, :, :] = counts
    return MaskedLagSums(
        batch_sums.sum(axis=-4), batch_counts.sum(axis=-4), batch_sums, batch_counts
    )
