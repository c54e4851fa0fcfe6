"""The pieces of :class:`~._statistics.CMStatistics`: its checked configuration, the pool
of closed logs, the open log, and the batch sums of lag products.

They are plain data with small methods, shared by the accumulator, its file form
(:mod:`._statistics_files`) and the time-parallel split (:mod:`._time_split`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .._filters import InnovationFilter
from .._gain import burn_in_for
from .._innovations import MAX_POWER_ELEMENTS, ObservedPattern, filter_horizon
from .._linalg import FloatArray, power_stack
from .._model import LinearModel, NoiseStructure, ResolvedStructure
from .._validation import check_count, readonly
from ._cm_gaps import BATCH_MEMORIES, MAX_BATCHES
from ._design_tv import RecursionState, continued_lag_sums
from ._memo import gain_facts

__all__ = [
    "FILE_FORMAT",
    "FILE_VERSION",
    "MAX_STORED_BATCHES",
    "MAX_STREAM_BURN_IN",
    "column_range",
]

#: Batches of lag products held per log and for the closed logs (neighbours merge beyond).
MAX_STORED_BATCHES = 2 * MAX_BATCHES
#: The default burn-in of a stream, ``||Fbar^b|| <= 0.01``, is at most this many samples.
MAX_STREAM_BURN_IN = 100_000
#: What :meth:`CMStatistics.save` writes, and the version of its layout.
FILE_FORMAT = "filterpy_noisecov.CMStatistics"
FILE_VERSION = 1


@dataclass(frozen=True, eq=False)
class _Config:
    """What does not change while statistics accumulate (checked once)."""

    model: LinearModel
    filter_gain: FloatArray
    n_lags: int
    burn_in: int
    structure: NoiseStructure | None
    resolved: ResolvedStructure
    rank_rtol: float
    batch_length: int
    kernel: InnovationFilter = field(repr=False)  # CM's gap-free kernel (re-started per chunk)
    horizon: int | None = None  # of the gap-free filter: see end_state
    powers: FloatArray | None = field(default=None, repr=False)  # Fbar^0 .. Fbar^horizon

    @classmethod
    def of(
        cls,
        model: LinearModel,
        L: FloatArray,
        lags: int,
        burn_in: int | None,
        structure: NoiseStructure | None,
        resolved: ResolvedStructure,
        rtol: float,
    ) -> _Config:
        """The configuration of checked pieces: the default burn-in (the filter's memory
        unless given), the batch length and the gap-free kernel's pieces."""
        facts = gain_facts(model, L)
        memory = burn_in_for(facts.closed_loop, 0, cap=MAX_STREAM_BURN_IN)
        burn = memory if burn_in is None else check_count(burn_in, "burn_in", minimum=0)
        length = max(BATCH_MEMORIES * max(memory, 1), 4 * lags, 16)
        horizon = filter_horizon(model, L)
        powers = None  # for end_state, when small
        if horizon is not None and (horizon + 1) * model.n_states**2 <= MAX_POWER_ELEMENTS:
            powers = power_stack(np.eye(model.n_states), facts.closed_loop, horizon + 1)
        gain = readonly(np.array(L, dtype=np.float64))
        return cls(
            model,
            gain,
            lags,
            burn,
            structure,
            resolved,
            rtol,
            length,
            facts.kernel,
            horizon,
            powers,
        )

    @property
    def Q_cols(self) -> FloatArray:
        """Q basis and known part, the columns of the time-varying design (as in CM)."""
        return np.concatenate([self.resolved.Q.basis, self.resolved.Q.offset[None]])

    @property
    def R_cols(self) -> FloatArray:
        return np.concatenate([self.resolved.R.basis, self.resolved.R.offset[None]])

    @property
    def n_cols(self) -> int:
        return self.resolved.n_parameters + 2

    def zeros(self, *lead: int) -> FloatArray:
        """``(*lead, n_lags, p, p)`` zeros."""
        p = self.model.n_outputs
        return np.zeros((*lead, self.n_lags, p, p))


@dataclass(frozen=True, eq=False)
class _Pool:
    """Statistics of closed logs; every field adds across logs (in the accumulator's units).

    ``dead`` is ``(log, output, value)`` of the first log with an output that never
    changed (NaN: none).
    """

    batch_sums: FloatArray  # (B, n_lags, p, p)
    batch_counts: FloatArray  # (B, n_lags, p, p)
    batch_first: np.ndarray  # (B,) bool: the batch starts a log
    expected: FloatArray  # (cols, n_lags, p, p): expected sums of the logs with gaps
    gap_free_pairs: FloatArray  # (n_lags,): pairs of each lag in the gap-free logs
    n_samples: int = 0
    n_dropped: int = 0
    n_logs: int = 0
    n_gapped: int = 0
    n_missing: int = 0
    dead: FloatArray = field(default_factory=lambda: np.full(3, np.nan))

    @classmethod
    def empty(cls, config: _Config) -> _Pool:
        return cls(
            config.zeros(0),
            config.zeros(0),
            np.zeros(0, dtype=bool),
            config.zeros(config.n_cols),
            np.zeros(config.n_lags),
        )

    @property
    def sums(self) -> FloatArray:
        return np.asarray(self.batch_sums.sum(axis=0))

    @property
    def counts(self) -> FloatArray:
        return np.asarray(self.batch_counts.sum(axis=0))

    def plus(self, other: _Pool) -> _Pool:
        """The statistics of both (other's logs after this one's)."""
        dead = self.dead
        if np.isnan(dead[0]) and not np.isnan(other.dead[0]):
            dead = other.dead + np.array([self.n_logs, 0.0, 0.0])
        return _Pool(
            np.concatenate([self.batch_sums, other.batch_sums]),
            np.concatenate([self.batch_counts, other.batch_counts]),
            np.concatenate([self.batch_first, other.batch_first]),
            self.expected + other.expected,
            self.gap_free_pairs + other.gap_free_pairs,
            self.n_samples + other.n_samples,
            self.n_dropped + other.n_dropped,
            self.n_logs + other.n_logs,
            self.n_gapped + other.n_gapped,
            self.n_missing + other.n_missing,
            dead,
        ).coarsened(MAX_STORED_BATCHES)

    def coarsened(self, most: int) -> _Pool:
        """Neighbouring batches merged until at most ``most`` are left."""
        sums, counts, first = self.batch_sums, self.batch_counts, self.batch_first
        if sums.shape[0] <= most:
            return self
        while sums.shape[0] > most:
            sums, counts = _pairs_merged(sums), _pairs_merged(counts)
            first = first[::2]
        return replace(self, batch_sums=sums, batch_counts=counts, batch_first=first)

    def rescaled(self, factor: float) -> _Pool:
        """In units ``factor`` times as large (a power of two: exact)."""
        if factor == 1.0:
            return self
        return replace(self, batch_sums=self.batch_sums / factor**2)


def _pairs_merged(batches: FloatArray) -> FloatArray:
    """Batches ``2i`` and ``2i + 1`` summed (an odd last one kept)."""
    if batches.shape[0] % 2:
        batches = np.concatenate([batches, np.zeros_like(batches[:1])])
    return np.asarray(batches[0::2] + batches[1::2])


@dataclass(eq=False)
class _OpenLog:
    """The log being streamed: the filter's state, the carried tail and its statistics.

    ``x`` is the prior estimate ``x[k|k-1]`` of the next sample in the caller's units;
    the tail, the sums and the batches are in the accumulator's (scaled) units.
    """

    x: FloatArray
    burn_in: int
    batch_length: int
    tail_e: FloatArray
    tail_w: FloatArray
    batch_sums: FloatArray
    batch_counts: FloatArray
    recursion: RecursionState
    expected: FloatArray
    steps: int = 0
    gapped: bool = False
    n_missing: int = 0
    low: FloatArray = field(default_factory=lambda: np.zeros(0))
    high: FloatArray = field(default_factory=lambda: np.zeros(0))
    seen: FloatArray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def start(cls, config: _Config, x0: FloatArray, burn_in: int) -> _OpenLog:
        p = config.model.n_outputs
        return cls(
            x0,
            burn_in,
            config.batch_length,
            np.zeros((0, p)),
            np.zeros((0, p)),
            config.zeros(0),
            config.zeros(0),
            RecursionState.zero(config.model, 1, config.n_cols, config.n_lags),
            config.zeros(config.n_cols),
            low=np.full(p, np.inf),
            high=np.full(p, -np.inf),
            seen=np.zeros(p),
        )

    def closed(self, config: _Config) -> _Pool:
        """This log as the statistics of one closed log."""
        counts = self.batch_counts
        if self.gapped:
            pairs, expected = np.zeros(config.n_lags), self.expected
        else:
            pairs, expected = counts.sum(axis=0)[:, 0, 0], config.zeros(config.n_cols)
        first = np.zeros(counts.shape[0], dtype=bool)
        first[:1] = True
        constant = np.flatnonzero((self.low == self.high) & (self.seen >= 2))
        dead = np.full(3, np.nan)
        if constant.size:
            dead = np.array([0, constant[0], self.low[constant[0]]], dtype=np.float64)
        return _Pool(
            self.batch_sums.copy(),
            counts.copy(),
            first,
            expected.copy(),
            pairs,
            self.steps,
            min(self.burn_in, self.steps),
            1 if self.steps else 0,
            int(self.gapped),
            self.n_missing,
            dead,
        )

    def start_gaps(self, config: _Config) -> None:
        """The log's first gap: its time-varying recursion over the gap-free steps so far."""
        if self.gapped:
            return
        self.gapped = True
        if self.steps:
            every = np.ones((self.steps, config.model.n_outputs), dtype=bool)
            self.expected, self.recursion = continued_lag_sums(
                config.model,
                config.filter_gain,
                every,
                config.Q_cols,
                config.R_cols,
                config.n_lags,
                self.burn_in,
            )

    def add_design(self, config: _Config, observed: np.ndarray) -> None:
        """The expected lag sums of the next stretch of the pattern."""
        sums, self.recursion = continued_lag_sums(
            config.model,
            config.filter_gain,
            observed,
            config.Q_cols,
            config.R_cols,
            config.n_lags,
            self.burn_in,
            self.recursion,
        )
        self.expected = self.expected + sums

    def add_pairs(self, config: _Config, e: FloatArray, w: FloatArray | None) -> None:
        """The lag products of the innovations ``e`` (zero where missing, weights ``w``;
        None: every entry observed) of the next stretch, paired with the carried tail,
        into the batches."""
        lags, burn = config.n_lags, self.burn_in
        start, c = self.steps, e.shape[0]
        self._make_room(start + c - 1 - burn)
        ext_e = np.concatenate([self.tail_e, e]) if self.tail_e.shape[0] else e
        complete = w is None and bool(np.all(self.tail_w == 1.0))
        ext_w = None
        if not complete:
            ext_w = np.concatenate([self.tail_w, np.ones_like(e) if w is None else w])
        origin = start - self.tail_e.shape[0]  # the log's index of ext_e[0]
        for j in range(lags):
            k0, k1 = max(start - j, burn, origin), start + c - j  # earlier samples [k0, k1)
            if k1 <= k0:
                continue
            a, b = k0 - origin, k1 - origin
            first, sums = _batch_products(
                ext_e[a + j : b + j], ext_e[a:b], k0 - burn, self.batch_length
            )
            if ext_w is None:
                counts = _batch_rows(b - a, k0 - burn, self.batch_length)[:, None, None]
            else:
                _, counts = _batch_products(
                    ext_w[a + j : b + j], ext_w[a:b], k0 - burn, self.batch_length
                )
            self._grow(first + sums.shape[0])
            self.batch_sums[first : first + sums.shape[0], j] += sums
            self.batch_counts[first : first + sums.shape[0], j] += counts
        keep = max(lags - 1, 0)
        self.tail_e = ext_e[ext_e.shape[0] - min(keep, ext_e.shape[0]) :].copy()
        if ext_w is None:
            self.tail_w = np.ones_like(self.tail_e)
        else:
            self.tail_w = ext_w[ext_w.shape[0] - min(keep, ext_w.shape[0]) :].copy()

    def add_range(self, low: FloatArray, high: FloatArray, seen: FloatArray) -> None:
        """The observed range of each output so far (a constant one is a dead sensor)."""
        self.low, self.high = np.fmin(self.low, low), np.fmax(self.high, high)
        self.seen = self.seen + seen

    def _make_room(self, last_earlier: int) -> None:
        """Double the batch length until the batches up to ``last_earlier`` (pairs after the
        burn-in) number at most :data:`MAX_STORED_BATCHES`."""
        if last_earlier < 0:
            return
        while last_earlier // self.batch_length + 1 > MAX_STORED_BATCHES:
            self.batch_sums = _pairs_merged(self.batch_sums)
            self.batch_counts = _pairs_merged(self.batch_counts)
            self.batch_length *= 2

    def _grow(self, size: int) -> None:
        more = size - self.batch_sums.shape[0]
        if more > 0:
            pad = np.zeros((more, *self.batch_sums.shape[1:]))
            self.batch_sums = np.concatenate([self.batch_sums, pad])
            self.batch_counts = np.concatenate([self.batch_counts, pad])


def column_range(pattern: ObservedPattern) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Smallest and largest observed value and the observed count of each output.

    Column by column: numpy's reductions along axis 0 of a narrow ``(N, p)`` array are
    an order of magnitude slower than over each contiguous-strided column.
    """
    p = pattern.observed.shape[-1]
    low, high, seen = np.full(p, np.inf), np.full(p, -np.inf), np.zeros(p)
    complete = bool(pattern.observed.all())
    for j in range(p):
        column = pattern.filled[:, j]
        if not complete:
            column = column[pattern.observed[:, j]]
        if column.size:
            low[j], high[j], seen[j] = column.min(), column.max(), column.size
    return low, high, seen


def _batch_products(
    later: FloatArray, earlier: FloatArray, start: int, length: int
) -> tuple[int, FloatArray]:
    """``sum_r later[r]^T earlier[r]`` over the rows of each batch of ``length`` rows of a
    grid on which row 0 sits at position ``start``: the first batch and ``(nb, p, p)``."""
    rows, p = later.shape
    first = start // length
    head = min(rows, (first + 1) * length - start)
    parts = [(later[:head].T @ earlier[:head])[None]]
    full = (rows - head) // length
    stop = head + full * length
    if full:
        grid_later = later[head:stop].reshape(full, length, p)
        parts.append(np.swapaxes(grid_later, 1, 2) @ earlier[head:stop].reshape(full, length, p))
    if rows > stop:
        parts.append((later[stop:].T @ earlier[stop:])[None])
    return first, np.concatenate(parts)


def _batch_rows(rows: int, start: int, length: int) -> FloatArray:
    """The rows of each batch that :func:`_batch_products` sums (every pair observed)."""
    first = start // length
    head = min(rows, (first + 1) * length - start)
    full = (rows - head) // length
    rest = rows - head - full * length
    return np.array([head] + [length] * full + ([rest] if rest else []), dtype=np.float64)
