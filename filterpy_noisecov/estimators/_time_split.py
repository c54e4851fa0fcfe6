"""Exact time-parallel CM statistics of one gap-free log, split into chunks.

The fixed-gain filter is linear, so a log cut into chunks can be filtered chunk by chunk
in parallel without changing a digit of what CM sees:

1. each chunk's end state from a **zero** start, ``s_c`` (only its last ``horizon``
   samples matter: :func:`~.._innovations.end_state`), in parallel;
2. the true chunk-boundary states by a prefix scan of ``x_{c+1} = Fbar^{N_c} x_c + s_c``
   over the chunks (``n x n`` work per chunk);
3. each chunk filtered from its true start state into a :class:`Segment`: its lag sums
   and batch sums on the log's own batch grid, and its first and last ``n_lags - 1``
   innovations, in parallel;
4. segments joined in time order (:func:`joined`, associative, so a tree reduction):
   the pairs that straddle a boundary come from one segment's tail and the next one's
   head.

The result is the open log of :class:`~._statistics.CMStatistics` that the sequential
stream would have reached, to round-off. A chunk with a missing entry makes the filter
time-varying from there on; it returns None and the caller streams that log in order
(the time-varying design of the gaps is a recursion along the log).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .._arguments import as_inputs
from .._innovations import ObservedPattern, end_state
from .._linalg import FloatArray
from .._validation import as_time_series
from ..exceptions import DataError
from ._memo import gain_facts
from ._statistics_parts import (
    MAX_STORED_BATCHES,
    _batch_products,
    _batch_rows,
    _Config,
    _OpenLog,
    column_range,
)

__all__ = [
    "Segment",
    "batch_length_for",
    "boundary_states",
    "checked_chunk",
    "joined",
    "segment",
    "zero_start_end",
]


@dataclass(eq=False)
class Segment:
    """The statistics of samples ``[start, log.steps)`` of one log, filtered from the true
    state at ``start``.

    ``log`` is an open log whose batches sit on the whole log's grid from batch
    ``offset`` on (the earlier batches hold none of its pairs, and are not sent around)
    and whose ``tail_e`` holds the last ``n_lags - 1`` innovations; ``head_e`` holds the
    first ``n_lags - 1`` (scaled units, as the log's).
    """

    log: _OpenLog
    start: int
    head_e: FloatArray
    offset: int = 0

    @property
    def stop(self) -> int:
        return self.log.steps


def batch_length_for(config: _Config, n_samples: int, burn_in: int) -> int:
    """The batch length the stream reaches at the end of a log of ``n_samples`` samples
    (it doubles while more than :data:`MAX_STORED_BATCHES` batches would be held)."""
    length = config.batch_length
    last_earlier = n_samples - 1 - burn_in
    while last_earlier >= 0 and last_earlier // length + 1 > MAX_STORED_BATCHES:
        length *= 2
    return length


def checked_chunk(
    config: _Config, measurements: ArrayLike, inputs: ArrayLike | None, where: str
) -> tuple[FloatArray, FloatArray]:
    """One chunk of measurements ``(N_c, p)`` and its inputs, validated as a log is."""
    p = config.model.n_outputs
    z = as_time_series(measurements, where, p, channel_name="n_outputs", allow_missing=True)
    u = as_inputs(config.model, inputs, z)
    if config.model.n_inputs and not np.all(np.isfinite(u)):
        raise DataError(
            f"inputs of {where} contain NaN or infinite values; known inputs must be known "
            "at every step (only measurements may be missing)."
        )
    return z, u


def zero_start_end(config: _Config, z: FloatArray, u: FloatArray) -> FloatArray:
    """The filter's prior state after chunk ``z`` from a zero start (caller's units; NaN
    when the chunk has a missing entry, which the caller then streams in order)."""
    n = config.model.n_states
    if z.shape[0] == 0:
        return np.zeros(n)
    with np.errstate(over="ignore", invalid="ignore"):
        x = end_state(
            config.model, z, config.filter_gain, u, np.zeros(n), config.horizon, config.powers
        )
    return np.asarray(x, dtype=np.float64)


def boundary_states(
    config: _Config, x0: FloatArray, ends: list[FloatArray], lengths: list[int]
) -> list[FloatArray]:
    """The true prior state at the start of every chunk: ``x_{c+1} = Fbar^{N_c} x_c + s_c``.

    A chunk longer than the filter's horizon forgets its start (``Fbar^{N_c}`` is below
    round-off), as the sequential stream's end state does.
    """
    closed = gain_facts(config.model, config.filter_gain).closed_loop
    horizon = config.horizon
    states = [np.asarray(x0, dtype=np.float64)]
    for end, length in zip(ends[:-1], lengths[:-1], strict=True):
        if horizon is not None and length > horizon:
            states.append(np.asarray(end))
        else:
            states.append(np.linalg.matrix_power(closed, length) @ states[-1] + end)
    return states


def segment(
    config: _Config,
    z: FloatArray,
    u: FloatArray,
    x_start: FloatArray,
    start: int,
    burn_in: int,
    batch_length: int,
    scale: float,
) -> Segment | None:
    """Chunk ``z`` (samples ``start ..`` of its log) filtered from the true state
    ``x_start``: its statistics, or None if it has a missing entry."""
    if np.isnan(z).any() or not np.all(np.isfinite(x_start)):
        return None  # a gap here, or in an earlier chunk's end
    log = _OpenLog.start(config, np.asarray(x_start, dtype=np.float64), burn_in)
    log.batch_length = batch_length
    log.steps = start
    kernel = config.kernel
    zs, us = z / scale, u / scale
    with np.errstate(over="ignore", invalid="ignore"):
        e, _ = kernel.run(zs, us, kernel.start(log.x / scale))
        x_next = end_state(
            config.model, zs, config.filter_gain, us, log.x / scale, config.horizon, config.powers
        )
    e = np.asarray(e)
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(x_next))):
        raise DataError(
            f"the innovations of samples {start}..{start + z.shape[0]} overflow: the filter "
            "diverged (x0 far from the state of the first measurement)."
        )
    log.add_pairs(config, e, None)
    log.x = np.asarray(x_next) * scale
    log.steps = start + z.shape[0]
    log.add_range(*column_range(ObservedPattern(np.ones(z.shape, dtype=bool), z)))
    keep = max(config.n_lags - 1, 0)
    offset = max(start - burn_in, 0) // batch_length  # its pairs' first batch
    log.batch_sums, log.batch_counts = log.batch_sums[offset:], log.batch_counts[offset:]
    return Segment(log, start, e[:keep].copy(), offset)


def joined(config: _Config, a: Segment | None, b: Segment | None) -> Segment | None:
    """The statistics of ``a`` followed directly by ``b`` (None if either is)."""
    if a is None or b is None:
        return None
    if a.stop != b.start:
        raise ValueError(
            f"segments do not touch: one ends at {a.stop}, the next starts at {b.start}"
        )
    keep = max(config.n_lags - 1, 0)
    first, second = a.log, b.log
    offset = min(a.offset, b.offset)
    size = max(a.offset + first.batch_sums.shape[0], b.offset + second.batch_sums.shape[0])
    log = _OpenLog.start(config, second.x, first.burn_in)
    log.batch_length, log.steps = first.batch_length, second.steps
    log.batch_sums, log.batch_counts = config.zeros(size - offset), config.zeros(size - offset)
    for part, at in ((first, a.offset - offset), (second, b.offset - offset)):
        log.batch_sums[at : at + part.batch_sums.shape[0]] += part.batch_sums
        log.batch_counts[at : at + part.batch_counts.shape[0]] += part.batch_counts
    _add_straddling(config, log, first.tail_e, b.head_e, b.start, offset)
    tail = np.concatenate([first.tail_e, second.tail_e])
    log.tail_e = tail[tail.shape[0] - min(keep, tail.shape[0]) :].copy()
    log.tail_w = np.ones_like(log.tail_e)
    log.add_range(first.low, first.high, first.seen)
    log.add_range(second.low, second.high, second.seen)
    head = np.concatenate([a.head_e, b.head_e])[:keep]
    return Segment(log, a.start, head, offset)


def _padded(batches: FloatArray, size: int) -> FloatArray:
    more = size - batches.shape[0]
    if more <= 0:
        return batches
    return np.concatenate([batches, np.zeros((more, *batches.shape[1:]))])


def _add_straddling(
    config: _Config,
    log: _OpenLog,
    tail: FloatArray,
    head: FloatArray,
    boundary: int,
    offset: int,
) -> None:
    """Add the pairs whose earlier innovation is in ``tail`` (just before ``boundary``) and
    whose later one is in ``head`` (from ``boundary`` on), onto the log's batch grid (its
    arrays start at batch ``offset``)."""
    T, H = tail.shape[0], head.shape[0]
    if not T or not H:
        return
    ext = np.concatenate([tail, head])
    origin, burn, length = boundary - T, log.burn_in, log.batch_length
    for j in range(1, config.n_lags):
        k0, k1 = max(boundary - j, burn, origin), min(boundary, boundary + H - j)
        if k1 <= k0:
            continue
        a, b = k0 - origin, k1 - origin
        first, sums = _batch_products(ext[a + j : b + j], ext[a:b], k0 - burn, length)
        counts = _batch_rows(b - a, k0 - burn, length)[:, None, None]
        first -= offset
        need = first + sums.shape[0]
        if need > log.batch_sums.shape[0]:
            log.batch_sums = _padded(log.batch_sums, need)
            log.batch_counts = _padded(log.batch_counts, need)
        log.batch_sums[first:need, j] += sums
        log.batch_counts[first:need, j] += counts
