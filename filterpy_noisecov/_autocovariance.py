"""Sample and theoretical autocovariances of innovation sequences.

Convention: ``C[j] = E[e[k+j] e[k]^T]`` (the later sample on the left), so
``C[-j] = C[j]^T``. Arrays are ``(n_lags, p, p)`` with lag 0 first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ._arguments import check_filter_gain, closed_loop_matrix
from ._filters import InnovationFilter, innovation_filter
from ._innovations import BoolArray, ObservedPattern, chunk_length
from ._linalg import FloatArray, SchurForm, power_stack, spectral_norms
from ._model import LinearModel
from ._stein import rhs_block_size
from ._threads import blas_limited
from ._validation import as_covariance, as_float_array, check_count, data_scale
from .exceptions import DataError, DimensionError

__all__ = [
    "AutocovarianceMap",
    "MaskedLagSums",
    "check_lags",
    "lagged_products",
    "lagged_sums",
    "masked_lag_sums",
    "sample_autocovariance",
    "streamed_autocovariance",
    "theoretical_autocovariance",
]


def check_lags(n_lags: object, name: str = "n_lags") -> int:
    """Validate a lag count (an integer >= 1)."""
    return check_count(n_lags, name, hint=f" (lags 0..{name}-1)")


def sample_autocovariance(
    innovations: ArrayLike,
    n_lags: int,
    *,
    burn_in: int = 0,
) -> FloatArray:
    """Sample autocovariances ``C_hat[j] = 1/(N_d - j) sum_k e[k+j] e[k]^T``.

    The first ``burn_in`` innovations are dropped, leaving ``N_d`` samples;
    no mean is removed (innovations are zero-mean by construction). NaN marks
    a missing innovation: each lag then averages over the pairs that exist
    (NaN where none does). The cost
    is ``O(N_d p^2 n_lags)`` with one matrix product per lag.

    Parameters
    ----------
    innovations : (N, p) or (n_runs, N, p) array_like
    n_lags : int
        Number of lags ``0 .. n_lags - 1``; at most ``N_d``.
    burn_in : int, default 0
        Innovations dropped at the start of each log.

    Returns
    -------
    (n_lags, p, p) or (n_runs, n_lags, p, p) ndarray

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import sample_autocovariance
    >>> sample_autocovariance(np.array([[1.0], [2.0], [3.0]]), 2)[:, 0, 0]
    array([4.66666667, 4.        ])
    """
    e = as_float_array(innovations, "innovations")
    if e.ndim == 1:
        e = e[:, None]
    if e.ndim not in (2, 3):
        raise DimensionError(
            f"innovations has shape {e.shape} but should be (n_samples, p) or "
            "(n_runs, n_samples, p)."
        )
    lags = check_lags(n_lags)
    burn_in = check_count(burn_in, "burn_in", minimum=0)
    kept = e[..., burn_in:, :]
    n_kept = kept.shape[-2]
    if n_kept < lags:
        raise DataError(
            f"{n_kept} innovations remain after burn_in = {burn_in}, fewer than n_lags = {lags}; "
            "use a longer log, fewer lags or a shorter burn-in."
        )
    if np.isinf(kept).any():
        raise DataError(
            "innovations contain infinite values; mark a missing innovation as NaN (it is "
            "then left out of every lag product)."
        )
    missing = np.isnan(kept)
    if missing.all():
        raise DataError(
            f"innovations has no observed value after burn_in = {burn_in} (all NaN); pass "
            "a log with innovations."
        )
    if missing.any():  # the average over the pairs that exist
        pattern = ObservedPattern.of(kept)
        scale = data_scale(pattern.filled, float(np.sqrt(np.mean(kept[~missing] ** 2))))
        sums = masked_lag_sums(pattern.filled / scale, pattern.observed, lags, 0, 1)
        return sums.autocovariance * scale**2
    scale = data_scale(kept)  # exact power of two: products of data near 1e154 stay finite
    return lagged_products(kept / scale, lags) * scale**2


def lagged_products(e: FloatArray, n_lags: int) -> FloatArray:
    """Unchecked kernel of :func:`sample_autocovariance` (no burn-in)."""
    n_kept = e.shape[-2]
    return np.asarray(lagged_sums(e, 0, n_lags) / (n_kept - np.arange(n_lags))[:, None, None])


def lagged_sums(e: FloatArray, offset: int, n_lags: int) -> FloatArray:
    """``sum_k e[k+j] e[k]^T`` over the pairs whose later sample lies at or after ``offset``.

    ``e[..., :offset, :]`` are the last samples of a previous stretch, carried
    so that pairs across the boundary count once (streaming in chunks).
    """
    n = e.shape[-2]
    out = np.empty((*e.shape[:-2], n_lags, e.shape[-1], e.shape[-1]))
    for j in range(n_lags):
        first = max(offset, j)
        out[..., j, :, :] = np.swapaxes(e[..., first:, :], -1, -2) @ e[..., first - j : n - j, :]
    return out


def _boundary_sums(prev: FloatArray, e: FloatArray, n_lags: int) -> FloatArray:
    """The pairs of :func:`lagged_sums` whose later sample is in ``e`` and earlier in ``prev``
    (the last samples of the previous chunk), without concatenating the two."""
    n_prev, n_e = prev.shape[-2], e.shape[-2]
    out = np.zeros((*e.shape[:-2], n_lags, e.shape[-1], e.shape[-1]))
    for j in range(1, n_lags):
        lo, hi = max(0, j - n_prev), min(j, n_e)  # later samples e[lo:hi] pair with prev
        if hi > lo:
            earlier = prev[..., n_prev + lo - j : n_prev + hi - j, :]
            out[..., j, :, :] = np.swapaxes(e[..., lo:hi, :], -1, -2) @ earlier
    return out


@blas_limited
def streamed_autocovariance(
    model: LinearModel,
    z: FloatArray,
    filter_gain: FloatArray,
    u: FloatArray,
    x0: FloatArray,
    n_lags: int,
    burn_in: int,
    *,
    kernel: InnovationFilter | None = None,
) -> FloatArray:
    """Sample autocovariances of the innovations without holding them all in memory.

    The log is filtered in time chunks (the state carried across), and the
    lagged products are accumulated with the last ``n_lags - 1`` innovations of
    the previous chunk, so the working memory is ``O(chunk * n)`` on top of the
    data. Equal to ``lagged_products(innovations[burn_in:], n_lags)``.
    ``kernel`` is the model's :func:`innovation_filter` for this gain when the
    caller already has it.
    """
    n_samples = z.shape[-2]
    lead = z.shape[:-2]
    if kernel is None:
        kernel = innovation_filter(model, filter_gain)
    chunk = chunk_length(kernel, z)
    p = model.n_outputs
    sums = np.zeros((*lead, n_lags, p, p))
    prev = np.zeros((*lead, 0, p))
    state = kernel.start(x0)
    for start in range(0, n_samples, chunk):
        stop = min(start + chunk, n_samples)
        e, state = kernel.run(z[..., start:stop, :], u[..., start:stop, :], state)
        if stop <= burn_in:
            continue
        kept = e[..., max(burn_in - start, 0) :, :]
        sums += lagged_sums(kept, 0, n_lags)
        if prev.shape[-2]:
            sums += _boundary_sums(prev, kept, n_lags)
        if n_lags > 1:  # carry the last n_lags - 1 innovations into the next chunk
            tail = kept[..., max(kept.shape[-2] - (n_lags - 1), 0) :, :]
            prev = np.concatenate([prev, tail], axis=-2)[..., -(n_lags - 1) :, :]
    kept_total = n_samples - burn_in
    return np.asarray(sums / (kept_total - np.arange(n_lags))[:, None, None])


class AutocovarianceMap:
    """The linear map ``(Q, R) -> (C[0], ..., C[n_lags-1])`` of a fixed-gain filter.

    With ``Fbar = F - K_p H`` and ``P = Fbar P Fbar^T + G Q G^T + K_p R K_p^T``::

        C[0] = H P H^T + R
        C[j] = H Fbar^j P H^T - H Fbar^(j-1) K_p R,   j >= 1

    One real Schur form ``Fbar = U T U^T`` serves every Stein solve. The
    solutions are computed a bounded block of matrices at a time and reduced at
    once to their lags ``(H Fbar^j U) Y (U^T H^T)`` in Schur coordinates, so
    mapping ``k`` matrices costs ``O(k n^3)``, never forms an ``n^2 x n^2``
    matrix and never holds ``k`` solutions of size ``n x n``.
    """

    def __init__(self, model: LinearModel, filter_gain: FloatArray, n_lags: int) -> None:
        self.model = model
        self.n_lags = n_lags
        self.filter_gain = filter_gain
        self.predictor_gain = model.F @ filter_gain
        self.closed_loop = closed_loop_matrix(model, filter_gain)
        self.schur = SchurForm(self.closed_loop)
        n, p = model.n_states, model.n_outputs
        obs = power_stack(model.H, self.closed_loop, n_lags)  # H Fbar^j, j = 0..n_lags-1
        self.observability = obs
        self.direct = obs[: max(n_lags - 1, 0)] @ self.predictor_gain  # H Fbar^(j-1) K_p
        U = self.schur.real.U
        self._left = obs.reshape(n_lags * p, n) @ U  # H Fbar^j U, all lags stacked
        self._right = U.T @ model.H.T
        self._reach = float(spectral_norms(obs).sum() * spectral_norms(model.H[None])[0])
        self._direct_reach = 1.0 + float(spectral_norms(self.direct).sum()) if n_lags > 1 else 1.0

    def __call__(
        self, process: FloatArray, measurement: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Contributions of a ``(k1, g, g)`` stack of ``Q``s and a ``(k2, p, p)`` stack of ``R``s.

        Returns ``(k1, n_lags, p, p)`` and ``(k2, n_lags, p, p)`` arrays.
        """
        C_Q, C_R, _ = self.contributions(process, measurement)
        return C_Q, C_R

    def contributions(
        self, process: FloatArray, measurement: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Like ``__call__``, plus the size each contribution would have if nothing cancelled.

        The third array, ``(k1 + k2,)``, bounds the Frobenius norm of each
        stacked contribution by the norms of the pieces it is made of
        (``sum_j ||H Fbar^j|| ||X|| ||H||`` for the Stein solution ``X``, plus the
        direct ``R`` terms). A contribution far below its bound (round-off
        level) comes from a matrix the measurements cannot see.
        """
        p = self.model.n_outputs
        k1 = process.shape[0]
        flat, bounds = self.stacked(process, measurement)
        C = flat.reshape(-1, self.n_lags, p, p)
        return C[:k1], C[k1:], bounds

    def stacked(
        self, process: FloatArray, measurement: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`contributions` as one ``(k1 + k2, n_lags * p * p)`` array (lags in C order)
        and the bounds, computed in blocks of right-hand sides."""
        model, n, p = self.model, self.model.n_states, self.model.n_outputs
        k1, k2 = process.shape[0], measurement.shape[0]
        out = np.empty((k1 + k2, self.n_lags * p * p))
        bounds = np.empty(k1 + k2)
        U = self.schur.real.U
        groups = (
            (U.T @ model.G, process, 0, False),
            (U.T @ self.predictor_gain, measurement, k1, True),
        )
        for factor, thetas, offset, direct in groups:
            step = rhs_block_size(n, thetas.shape[0])
            for first in range(0, thetas.shape[0], step):
                block = np.asarray(thetas[first : first + step], dtype=np.float64)
                rows = slice(offset + first, offset + first + block.shape[0])
                Y = self.schur.real.solve_schur(_schur_sources(factor, block))
                out[rows] = self._lags(Y)
                bounds[rows] = np.sqrt(np.einsum("cir,cir->r", Y, Y)) * self._reach
                if direct:  # R also enters directly (not only through the state)
                    self._add_direct(out[rows], block)
                    bounds[rows] += np.linalg.norm(block, axis=(1, 2)) * self._direct_reach
        return out, bounds

    def _lags(self, Y: FloatArray) -> FloatArray:
        """``vec C[j] = vec (H Fbar^j U) Y_r (U^T H^T)`` of each Schur-coordinate solution,
        ``(m, n_lags * p * p)``."""
        n, m = Y.shape[0], Y.shape[-1]
        p = self.model.n_outputs
        # (Y_r U^T H^T)[i, a] for all r: columns of Y are the leading axis.
        right = (self._right.T @ Y.reshape(n, n * m)).reshape(p, n, m)
        lags = self._left @ np.ascontiguousarray(right.transpose(1, 0, 2)).reshape(n, p * m)
        return np.asarray(lags.reshape(-1, m).T)

    def _add_direct(self, rows: FloatArray, measurement: FloatArray) -> None:
        """The direct ``R`` terms: ``+R`` at lag 0, ``-H Fbar^(j-1) K_p R`` at lag ``j``."""
        p, lags = self.model.n_outputs, self.n_lags
        C = rows.reshape(-1, lags, p, p)
        C[:, 0] += measurement
        if lags > 1:
            direct = self.direct.reshape((lags - 1) * p, p)
            C[:, 1:] -= (direct @ measurement).reshape(-1, lags - 1, p, p)


def _schur_sources(factor: FloatArray, theta: FloatArray) -> FloatArray:
    """Sources ``V_r = B_u theta_r B_u^T`` (``B_u = U^T B``) in Schur coordinates, as an
    ``(n, n, m)`` array with ``V[c, i, r] = V_r[i, c]``.

    Basis matrices with at most two nonzero entries (diagonal and symmetric
    bases: rank one or two) are built from outer products of columns of ``B_u``
    in ``O(n^2)`` each; other matrices by two matrix products.
    """
    n, g = factor.shape
    m = theta.shape[0]
    flat = theta.reshape(m, g * g)
    if m and g and int(np.count_nonzero(flat, axis=1).max()) <= 2:
        run, entry = np.nonzero(flat)
        slot = np.arange(run.size) - np.searchsorted(run, run)
        a, b = np.zeros((2, m), dtype=np.intp), np.zeros((2, m), dtype=np.intp)
        weight = np.zeros((2, m))
        a[slot, run], b[slot, run] = entry // g, entry % g
        weight[slot, run] = flat[run, entry]
        V = np.empty((n, n, m))  # C order: the Stein kernel works on it in place
        np.multiply((factor[:, b[0]] * weight[0])[:, None, :], factor[:, a[0]][None, :, :], out=V)
        if np.any(weight[1]):  # diagonal bases are rank one: one outer product each
            V += (factor[:, b[1]] * weight[1])[:, None, :] * factor[:, a[1]][None, :, :]
        return np.asarray(V)
    half = (theta.reshape(m * g, g) @ factor.T).reshape(m, g, n)  # theta_r B_u^T
    V = np.ascontiguousarray(half.transpose(2, 0, 1)).reshape(n * m, g) @ factor.T
    return np.ascontiguousarray(V.reshape(n, m, n).transpose(0, 2, 1))


def theoretical_autocovariance(
    model: LinearModel,
    Q: ArrayLike,
    R: ArrayLike,
    *,
    filter_gain: ArrayLike,
    n_lags: int,
) -> FloatArray:
    """Population autocovariances of the innovations of a fixed-gain filter.

    Parameters
    ----------
    model : LinearModel
    Q : (g, g) array_like
        True process-noise covariance.
    R : (p, p) array_like
        True measurement-noise covariance.
    filter_gain : (n, p) array_like
        Filter-form gain ``L`` (``F - F L H`` stable); zeros give the K = 0
        predictor (needs a stable ``F``).
    n_lags : int
        Number of lags ``0 .. n_lags - 1``.

    Returns
    -------
    (n_lags, p, p) ndarray

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, theoretical_autocovariance
    >>> C = theoretical_autocovariance(LinearModel([[0.9]], [[1.0]]), 0.5, 1.0,
    ...                                filter_gain=[[0.0]], n_lags=2)
    >>> C[:, 0, 0]  # Q / (1 - 0.81) + R, then 0.9 Q / (1 - 0.81)
    array([3.63157895, 2.36842105])
    """
    model.require_discrete("theoretical autocovariances")
    L = check_filter_gain(model, filter_gain)
    Q_arr = as_covariance(Q, "Q", model.n_noise)
    R_arr = as_covariance(R, "R", model.n_outputs)
    mapping = AutocovarianceMap(model, L, check_lags(n_lags))
    C_Q, C_R = mapping(Q_arr[None], R_arr[None])
    return np.asarray(C_Q[0] + C_R[0])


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
    """Lag sums of innovations ``e`` (zero at missing entries) over the observed pairs.

    The pairs of each lag are cut into ``n_batches`` runs of consecutive earlier samples
    holding about as many observed samples each: of equal length (one small matrix product
    per batch) when that balances them, else cut where the observed samples are (a log
    whose data bunch in time would otherwise leave batches empty and understate the
    spread of the batch means).
    """
    n_samples = e.shape[-2]
    weights = observed.astype(np.float64)
    lead, p = e.shape[:-2], e.shape[-1]
    batch_sums = np.zeros((*lead, n_batches, n_lags, p, p))
    batch_counts = np.zeros_like(batch_sums)
    n_pairs0 = max(n_samples - burn_in, 0)
    length = max(-(-n_pairs0 // n_batches), 1)  # pairs per batch (lag 0; fewer at lag j)
    edges = _balanced_edges(observed, burn_in, n_batches, length)
    for j in range(n_lags):
        pairs = n_samples - burn_in - j
        if pairs <= 0:
            continue
        for values, out in ((e, batch_sums), (weights, batch_counts)):
            later, earlier = values[..., burn_in + j :, :], values[..., burn_in : n_samples - j, :]
            if edges is None:
                products = np.swapaxes(_batched(later, n_batches, length), -1, -2)
                out[..., j, :, :] = products @ _batched(earlier, n_batches, length)
            else:
                out[..., j, :, :] = _summed_between(later, earlier, edges)
    return MaskedLagSums(
        batch_sums.sum(axis=-4), batch_counts.sum(axis=-4), batch_sums, batch_counts
    )


def _balanced_edges(
    observed: BoolArray, burn_in: int, n_batches: int, length: int
) -> np.ndarray | None:
    """First earlier samples (after the burn-in) of batches with equal numbers of samples
    of the least observed output, or None when batches of equal length are balanced within
    a factor of two."""
    per_output = observed.reshape(-1, *observed.shape[-2:])[:, burn_in:].sum(axis=0)
    if per_output.size == 0:
        return None
    seen = per_output[:, int(np.argmin(per_output.sum(axis=0)))]
    if seen.size == 0 or n_batches == 1:
        return None
    total = np.cumsum(seen)
    per_batch = np.add.reduceat(seen, np.arange(0, seen.size, length))
    if per_batch.min() >= 0.5 * per_batch.mean():
        return None
    targets = total[-1] * np.arange(n_batches) / n_batches
    edges = np.searchsorted(total, targets, side="right")
    edges[0] = 0  # the first batch also holds the pairs before that output's first sample
    return np.asarray(edges)


def _summed_between(later: FloatArray, earlier: FloatArray, edges: np.ndarray) -> FloatArray:
    """``sum later[k] earlier[k]^T`` over the pairs of each batch (batches start at the
    sorted ``edges``; an empty batch, or one past the last pair, sums to zero)."""
    products = later[..., :, None] * earlier[..., None, :]  # (..., pairs, p, p)
    out = np.zeros((*products.shape[:-3], edges.size, *products.shape[-2:]))
    inside = int(np.count_nonzero(edges < products.shape[-3]))
    if inside:
        sums = np.add.reduceat(products, edges[:inside], axis=-3)
        empty = np.append(edges[1:inside] <= edges[: inside - 1], False)  # equal next start
        sums[..., empty, :, :] = 0.0
        out[..., :inside, :, :] = sums
    return out


def _batched(values: FloatArray, n_batches: int, length: int) -> FloatArray:
    """``(..., P, p)`` rows as ``(..., n_batches, length, p)``, padded with zero rows."""
    rows = values.shape[-2]
    padded = np.zeros((*values.shape[:-2], n_batches * length, values.shape[-1]))
    padded[..., :rows, :] = values
    return padded.reshape(*values.shape[:-2], n_batches, length, values.shape[-1])
