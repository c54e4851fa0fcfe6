"""Streaming, mergeable sufficient statistics of the correlation method (CM).

CM needs, from the data, only the lag sums ``sum_k e[k+j] e[k]^T`` of the innovations
of one fixed-gain filter and the number of pairs behind them: a log can be filtered in
chunks (the filter's state and the last ``n_lags - 1`` innovations carried across), and
the sums of disjoint logs add. :class:`CMStatistics` holds exactly that, plus what the
gaps of a log with missing samples need:

* the **time-varying design** of the gap pattern (:mod:`._design_tv`): its expected lag
  sums are a recursion along the log, carried across chunks
  (:func:`~._design_tv.continued_lag_sums`) and summed across logs. A log that has had
  no missing entry so far costs nothing here: its recursion starts (from the log's
  start, which is gap-free for a known number of steps) at its first gap;
* **batch sums** of the lag products over batches of a fixed number of pairs (at least
  four filter memories), for batch-means standard errors: a stream cannot split a log
  it has not seen into equal parts, but it can close a batch every ``length`` pairs,
  and merge neighbouring batches (doubling ``length``) whenever more than
  :data:`MAX_STORED_BATCHES` are held.

Memory is ``O(n_lags p^2)`` for the sums, ``O(k n^2 n_lags)`` for the recursion (``k``
parameters) and ``O(MAX_STORED_BATCHES n_lags p^2)`` for the batches, whatever the
length or number of logs.

Pooling. For gap-free logs the estimate is the stationary design with the pooled
sums over the pooled counts, which for one log is the in-memory CM; once any log
has had a missing entry, the pooled time-varying design (gap-free logs contribute the
stationary expectations times their pairs).
"""

from __future__ import annotations

import os
from dataclasses import replace
from typing import IO, Any

import numpy as np
from numpy.typing import ArrayLike

from .._arguments import as_initial_state, as_inputs, check_filter_gain
from .._autocovariance import AutocovarianceMap, check_lags
from .._innovations import (
    ObservedPattern,
    continued_gapped_innovations,
    end_state,
)
from .._linalg import FloatArray, project_psd
from .._model import (
    LinearModel,
    NoiseStructure,
    ResolvedStructure,
    check_model,
)
from .._result import CMEstimate
from .._validation import as_time_series, check_count, data_scale
from ..exceptions import DataError, DimensionError, FileFormatError, ModelError
from ._cm_gaps import (
    MAX_BATCHES,
    MIN_BATCHES,
    _check_stable_on_pattern,
    _gap_free_bounds,
    _pattern_design,
    observed_rms,
)
from ._dask_cm import is_dask_array, stream_dask
from ._design import DEFAULT_RANK_RTOL, check_rank_rtol
from ._memo import _resolved, array_key, cached_design, default_lags, gain_facts, model_key
from ._solve import Constraint, check_constraint, solve_cm

__all__ = [
    "FILE_FORMAT",
    "FILE_VERSION",
    "MAX_STORED_BATCHES",
    "MAX_STREAM_BURN_IN",
    "CMStatistics",
]

from ._statistics_files import arrays_of, from_arrays, where
from ._statistics_parts import (
    FILE_FORMAT,
    FILE_VERSION,
    MAX_STORED_BATCHES,
    MAX_STREAM_BURN_IN,
    _Config,
    _OpenLog,
    _Pool,
    column_range,
)


class CMStatistics:
    """Sufficient statistics of the correlation method, accumulated from streamed logs.

    Feed each log in chunks of any size with :meth:`update` (the fixed-gain filter's
    state and the last ``n_lags - 1`` innovations carry across calls), start the next
    log with :meth:`new_log`, combine accumulators of other logs with :meth:`merge`, and
    solve with :meth:`estimate` at any time. The estimate equals the in-memory
    :func:`estimate_cm` on the same data (same gain, lags and burn-in) to round-off.
    What is held does not grow with the data (``O(n_lags p^2)``, plus the time-varying
    design's recursion and a bounded number of batch sums for logs with gaps), and
    :meth:`save` / :meth:`load` keep it in a small ``.npz`` file, open log included, so a
    stream can resume in another process.

    Parameters
    ----------
    model : LinearModel
        Discrete-time, time-invariant model.
    filter_gain : (n, p) array_like
        Filter-form gain ``L`` of the innovation filter (``F - F L H`` stable); e.g.
        ``steady_state_gain(model, Q0, R0).filter_gain``, or zeros for the K = 0
        predictor. One gain for all the data: statistics of different gains do not pool.
    n_lags : int, optional
        Lags ``0 .. n_lags - 1``; default :func:`default_n_lags` (a slow sensor, which
        pairs with itself only at long lags, may need more: the in-memory default
        extends them from the gap pattern, which a stream does not know in advance).
    burn_in : int, optional
        Innovations dropped at the start of each log. The default is the smallest ``b``
        with ``||Fbar^b||_2 <= 0.01`` (at most :data:`MAX_STREAM_BURN_IN`), **not**
        capped at 10 % of the log as the in-memory default is (a stream does not know
        the log's length): for a log shorter than ten times it, pass
        ``burn_in=default_burn_in(model, L, n_samples)`` to match ``estimate_cm``.
        :meth:`new_log` can set it per log.
    structure : NoiseStructure, optional
        Which entries of ``Q`` and ``R`` are free (default: both full). Fixed here: the
        design of logs with gaps is accumulated per parameter.
    rank_rtol : float, default 1e-9
        Threshold of the identifiability test, made here (an unidentifiable structure is
        refused before any data are read) and again by :meth:`estimate`.

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import CMStatistics, LinearModel, estimate_cm, simulate
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> z = simulate(model, 0.5, 1.0, 20_000, rng=0)
    >>> stats = CMStatistics(model, filter_gain=[[0.2]])
    >>> for chunk in np.array_split(z, 7):
    ...     stats.update(chunk)
    >>> streamed = stats.estimate()
    >>> in_memory = estimate_cm(model, z, filter_gain=[[0.2]], burn_in=stats.burn_in)
    >>> bool(np.allclose(streamed.Q, in_memory.Q, rtol=1e-10))
    True
    """

    def __init__(
        self,
        model: LinearModel,
        *,
        filter_gain: ArrayLike,
        n_lags: int | None = None,
        burn_in: int | None = None,
        structure: NoiseStructure | None = None,
        rank_rtol: float = DEFAULT_RANK_RTOL,
    ) -> None:
        check_model(model)
        for need in (model.require_discrete, model.require_noise_inputs):
            need("the correlation method")
        model.require_time_invariant("CMStatistics (a fixed-gain filter over streamed chunks)")
        L = check_filter_gain(
            model, filter_gain, radius=lambda gain: gain_facts(model, gain).spectral_radius
        )
        lags = default_lags(model) if n_lags is None else check_lags(n_lags)
        rtol = check_rank_rtol(rank_rtol)
        resolved = _resolved(structure, model.n_noise, model.n_outputs)
        resolved.require_free_parameters()
        cached_design(model, L, lags, structure, rtol)  # refuses an unidentifiable structure
        self._config = _Config.of(model, L, lags, burn_in, structure, resolved, rtol)
        self._scale: float | None = None
        self._pool = _Pool.empty(self._config)
        self._log = _OpenLog.start(self._config, np.zeros(model.n_states), self.burn_in)

    # --- what the statistics are of ---------------------------------------------------

    @property
    def model(self) -> LinearModel:
        """The model."""
        return self._config.model

    @property
    def filter_gain(self) -> FloatArray:
        """The innovation filter's filter-form gain (read-only)."""
        return self._config.filter_gain

    @property
    def n_lags(self) -> int:
        """Lags ``0 .. n_lags - 1`` accumulated."""
        return self._config.n_lags

    @property
    def burn_in(self) -> int:
        """The default burn-in of each log (see the class docstring)."""
        return self._config.burn_in

    @property
    def structure(self) -> ResolvedStructure:
        """The parametrisation of ``Q`` and ``R`` that :meth:`estimate` fits."""
        return self._config.resolved

    @property
    def n_logs(self) -> int:
        """Logs with at least one sample, the open one included."""
        return self._pool.n_logs + (1 if self._log.steps else 0)

    @property
    def n_samples(self) -> int:
        """Samples of every log, the open one included."""
        return self._pool.n_samples + self._log.steps

    def __repr__(self) -> str:
        gapped = self._pool.n_gapped + int(self._log.gapped)
        return (
            f"CMStatistics({self.n_logs} log(s), {self.n_samples} samples, {gapped} with "
            f"gaps; n_lags={self.n_lags}, burn_in={self.burn_in})"
        )

    # --- accumulating -----------------------------------------------------------------

    def update(self, measurements: ArrayLike, inputs: ArrayLike | None = None) -> None:
        """Add the next chunk of the open log.

        Parameters
        ----------
        measurements : (N, p) array_like
            The next ``N`` samples of the log (``N = 0`` is allowed). NaN (or None, or a
            masked entry) marks a missing sample: the filter does not correct with it,
            and the log's statistics switch to the time-varying design of its gaps.
        inputs : (N, m) array_like, optional
            The known inputs of those samples (required when the model has ``B``/``D``).
        """
        config = self._config
        p = config.model.n_outputs
        if is_dask_array(measurements):  # a task graph (_dask_cm)
            stream_dask(self, measurements, inputs)
            return
        if _empty_chunk(measurements, p):
            return
        z = as_time_series(
            measurements, "measurements", p, channel_name="n_outputs", allow_missing=True
        )
        if z.ndim != 2:
            raise DimensionError(
                f"measurements has shape {z.shape}, but update takes one chunk of one log, "
                f"(n_samples, {p}); feed the logs of a batch one at a time, with new_log() "
                "between them."
            )
        u = as_inputs(config.model, inputs, z)
        if config.model.n_inputs and not np.all(np.isfinite(u)):
            raise DataError(
                "inputs contain NaN or infinite values; known inputs must be known at every step."
            )
        if np.isnan(z).any():
            pattern = ObservedPattern.of(z)
        else:  # a complete chunk: nothing to fill (z is only read)
            pattern = ObservedPattern(np.ones(z.shape, dtype=bool), z)
        if self._scale is None and pattern.n_observed:
            self._scale = data_scale(pattern.filled, observed_rms(pattern))
        self._advance(pattern, u)

    def _advance(self, pattern: ObservedPattern, u: FloatArray) -> None:
        """Filter the chunk from the open log's state and add its statistics."""
        config, log = self._config, self._log
        scale = 1.0 if self._scale is None else self._scale
        observed = pattern.observed
        scaled = ObservedPattern(observed, pattern.filled / scale) if scale != 1.0 else pattern
        x = log.x / scale
        if log.gapped or not observed.all():
            log.start_gaps(config)
            with np.errstate(over="ignore", invalid="ignore"):
                e, x_next = continued_gapped_innovations(
                    config.model, scaled, config.filter_gain, u / scale, x
                )
            log.add_design(config, observed)
        else:  # CM's kernel from the carried estimate, which its end state continues
            kernel, z = config.kernel, scaled.filled
            with np.errstate(over="ignore", invalid="ignore"):
                e, _ = kernel.run(z, u / scale, kernel.start(x))
                x_next = end_state(
                    config.model, z, config.filter_gain, u / scale, x, config.horizon, config.powers
                )
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(x_next))):
            raise DataError(
                "the innovations of this chunk overflow: the filter diverged (x0 far from the "
                "state of the first measurement, or a gain that is unstable through the gaps)."
            )
        complete = not log.gapped  # a chunk without gaps in a log without any so far
        log.add_pairs(config, np.asarray(e), None if complete else observed.astype(np.float64))
        log.x = np.asarray(x_next) * scale
        log.steps += observed.shape[0]
        log.n_missing += int(observed.size - np.count_nonzero(observed))
        log.add_range(*column_range(pattern))

    def new_log(self, x0: ArrayLike | None = None, *, burn_in: int | None = None) -> None:
        """Close the open log; the next chunks belong to a new one.

        The filter restarts from ``x0``, the burn-in applies again and no pair spans the
        two logs. Calling it before any data only sets how the first log starts.

        Parameters
        ----------
        x0 : (n,) array_like, optional
            Prior state estimate ``x[0|-1]`` of the new log's first sample (zeros).
        burn_in : int, optional
            Innovations dropped at the start of this log (default: the accumulator's).
        """
        config = self._config
        start = as_initial_state(config.model, x0, ())
        burn = config.burn_in if burn_in is None else check_count(burn_in, "burn_in", minimum=0)
        self._close_open_log()
        self._log = _OpenLog.start(config, np.array(start, dtype=np.float64), burn)

    def _close_open_log(self) -> None:
        if self._log.steps:
            self._pool = self._pool.plus(self._log.closed(self._config))
        self._log = _OpenLog.start(
            self._config, np.zeros(self._config.model.n_states), self.burn_in
        )

    def _snapshot(self) -> _Pool:
        """The statistics of every log so far, the open one included (left open)."""
        if not self._log.steps:
            return self._pool
        return self._pool.plus(self._log.closed(self._config))

    def merge(self, other: CMStatistics) -> CMStatistics:
        """The statistics of both accumulators' logs (disjoint data), as a new accumulator.

        Both must be of the same model, gain, lags and structure. Their logs, open ones
        included, are closed in the result; its next :meth:`update` starts a new log (with
        this accumulator's default burn-in). Neither accumulator changes.

        Parameters
        ----------
        other : CMStatistics

        Returns
        -------
        CMStatistics
        """
        _check_mergeable(self, other)
        out = self._empty_like()
        out._scale = self._scale if self._scale is not None else other._scale
        mine, theirs = self._snapshot(), other._snapshot()
        if out._scale is not None and other._scale is not None:
            theirs = theirs.rescaled(out._scale / other._scale)
        out._pool = mine.plus(theirs)
        return out

    def _empty_like(self) -> CMStatistics:
        """A fresh accumulator of the same configuration (no checks repeated)."""
        return CMStatistics._of_config(self._config)

    @classmethod
    def _of_config(cls, config: _Config) -> CMStatistics:
        """A fresh accumulator of a checked configuration."""
        out = object.__new__(cls)
        out._config = config
        out._scale = None
        out._pool = _Pool.empty(config)
        out._log = _OpenLog.start(config, np.zeros(config.model.n_states), config.burn_in)
        return out

    # --- solving ----------------------------------------------------------------------

    def estimate(
        self, *, constraint: Constraint = "psd", rank_rtol: float | None = None
    ) -> CMEstimate:
        """The CM estimate from every log so far (the open one included; it stays open).

        Gap-free logs: the stationary design with the pooled lag sums over the pooled
        counts, and Bartlett standard errors with the pooled number of pairs ``N``. For
        independent logs the pooled sums' covariance is the sum of the logs' covariances,
        each ``N_i`` times Bartlett's per-pair covariance, so the pooled average has
        Bartlett's covariance with ``1 / N``, ``N = sum N_i`` (up to the ``O(n_lags / N_i)``
        pairs each log loses at its end). Once any log had a missing entry: the pooled
        time-varying design of the gap patterns, and batch-means standard errors (NaN,
        with a note, from fewer than 8 batches).

        Parameters
        ----------
        constraint : {"psd", "none"}, default "psd"
            As in :func:`estimate_cm`.
        rank_rtol : float, optional
            Threshold of the identifiability test (default: the accumulator's).

        Returns
        -------
        CMEstimate
            ``n_samples`` counts the samples of every log, ``burn_in`` the innovations
            dropped from all of them and ``n_used`` those used; ``options["n_logs"]``.

        Raises
        ------
        DataError
            Too few innovations for the lags, or an output that never changed in a log.
        IdentifiabilityError
            The gap patterns hide a parameter.
        """
        rtol = self._config.rank_rtol if rank_rtol is None else check_rank_rtol(rank_rtol)
        return self._solve(check_constraint(constraint), rtol, {})

    def _solve(self, constraint: Constraint, rtol: float, recorded: dict[str, Any]) -> CMEstimate:
        """:meth:`estimate` with checked options; ``recorded`` adds to the options the result
        records (a pooled fleet's, and its gain's source)."""
        config = self._config
        pool = self._snapshot()
        _check_pool(pool, config)
        scale2 = 1.0 if self._scale is None else self._scale**2
        used = {
            "n_lags": config.n_lags,
            "burn_in": config.burn_in,
            "constraint": constraint,
            "rank_rtol": rtol,
            "gain": "given filter gain",
            "structure_Q": config.resolved.Q.kind,
            "structure_R": config.resolved.R.kind,
            "n_logs": pool.n_logs,
        } | recorded
        if pool.n_gapped:
            est = _gapped_estimate(config, pool, constraint, rtol, used, scale2)
        else:
            design = cached_design(
                config.model, config.filter_gain, config.n_lags, config.structure, rtol
            )
            est = solve_cm(
                design,
                pool.sums / pool.counts,
                constraint,
                used,
                n_samples=pool.n_samples,
                burn_in=pool.n_dropped,
                scale2=scale2,
                facts=gain_facts(config.model, config.filter_gain),
            )
        if pool.n_logs > 1:
            note = f"pooled statistics of {pool.n_logs} logs ({pool.n_samples} samples in all)"
            est = replace(est, notes=(*est.notes, note))
        return est

    # --- files --------------------------------------------------------------------------

    def save(self, file: str | os.PathLike[str] | IO[bytes]) -> None:
        """Write the statistics (open log included, so a stream can resume) to an ``.npz``.

        Plain arrays only (read back with ``np.load(allow_pickle=False)``), with a format
        name and version (:data:`FILE_FORMAT`, :data:`FILE_VERSION`); numpy adds the
        ``.npz`` suffix to a path without it.

        Parameters
        ----------
        file : str, path or binary file object
        """
        arrays: dict[str, Any] = arrays_of(self)
        np.savez(file, **arrays)

    @classmethod
    def load(cls, file: str | os.PathLike[str] | IO[bytes]) -> CMStatistics:
        """Read statistics written by :meth:`save` (model, gain and structure included).

        Parameters
        ----------
        file : str, path or binary file object

        Returns
        -------
        CMStatistics

        Raises
        ------
        FileFormatError
            Not a statistics file, or one of another file version.
        """
        try:
            data = np.load(file, allow_pickle=False)
        except (OSError, ValueError, EOFError) as err:
            raise FileFormatError(f"{where(file)} is not a CMStatistics file: {err}") from None
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise FileFormatError(
                f"{where(file)} is not a CMStatistics file (an .npy array, not an .npz "
                "archive); write one with CMStatistics.save."
            )
        with data:
            arrays = {key: data[key] for key in data.files}
        return from_arrays(cls, arrays, file)


def _empty_chunk(measurements: ArrayLike, p: int) -> bool:
    """``(0, p)`` (or ``(0,)`` for one output): a chunk with no sample, which adds nothing."""
    try:
        shape = np.shape(measurements)
    except ValueError:  # ragged: as_time_series says what is wrong
        return False
    return shape == (0, p) or (p == 1 and shape == (0,))


def _check_mergeable(mine: CMStatistics, other: object) -> None:
    """Refuse statistics that do not pool: another model, gain, lags or structure."""
    if not isinstance(other, CMStatistics):
        raise ModelError(f"merge takes another CMStatistics, got {type(other).__name__}.")
    a, b = mine._config, other._config
    if model_key(a.model) != model_key(b.model):
        raise ModelError(
            "cannot merge statistics of another model (its F, H, G, B, D or dt differ): the "
            "lag sums of different models do not pool; accumulate each model's logs apart."
        )
    if array_key(a.filter_gain) != array_key(b.filter_gain):
        raise ModelError(
            f"cannot merge statistics of another filter gain: this one has filter_gain "
            f"{a.filter_gain.tolist()}, the other {b.filter_gain.tolist()}; the innovations "
            "of different gains have different autocovariances: filter every log with one gain."
        )
    if a.n_lags != b.n_lags:
        raise ModelError(
            f"cannot merge statistics of different lags: n_lags = {a.n_lags} here, "
            f"{b.n_lags} in the other; accumulate both with the same n_lags."
        )
    if _structure_arrays(a.resolved) != _structure_arrays(b.resolved):
        raise ModelError(
            f"cannot merge statistics of different structures: {a.resolved.names} here, "
            f"{b.resolved.names} in the other; accumulate both with the same structure."
        )


def _structure_arrays(resolved: ResolvedStructure) -> tuple[Any, ...]:
    return tuple(
        (array_key(part.basis), array_key(part.offset), part.names, part.kind)
        for part in (resolved.Q, resolved.R)
    )


def _check_pool(pool: _Pool, config: _Config) -> None:
    """Enough innovations for the lags in every output, no dead sensor, finite sums."""
    lags = config.n_lags
    if pool.n_samples == 0:
        raise DataError("the statistics hold no samples yet; update() them with a log.")
    if not np.isnan(pool.dead[0]):
        log, output, value = int(pool.dead[0]), int(pool.dead[1]), float(pool.dead[2])
        raise DataError(
            f"output {output} of measurements is constant ({value:g}) over its observed "
            f"samples in log {log}: a dead or saturated sensor carries no noise to estimate; "
            "leave that log out, or drop that output (its row of H)."
        )
    observed = np.diagonal(pool.counts[0]) if pool.counts.size else np.zeros(1)
    if np.any(observed < 2 * lags):
        output = int(np.argmin(observed))
        raise DataError(
            f"too few samples for the lags: output {output} has {int(observed[output])} "
            f"innovations after the burn-in ({pool.n_samples} samples, {pool.n_dropped} "
            f"dropped) but n_lags = {lags} needs at least {2 * lags}; feed more data, or use "
            "fewer lags or a shorter burn-in."
        )
    if not pool.n_gapped and np.any(pool.counts.reshape(lags, -1).max(axis=1) == 0):
        lag = int(np.argmin(pool.counts.reshape(lags, -1).max(axis=1)))
        raise DataError(
            f"no pair of innovations at lag {lag}: every log is shorter than its burn-in plus "
            f"{lag} samples; use fewer lags (n_lags <= {lag}) or a shorter burn-in."
        )
    if not np.all(np.isfinite(pool.batch_sums)):
        raise DataError(
            "the lag sums overflowed: the data's scale grew far beyond that of the first "
            "chunk; rescale the data (e.g. to other units) and start again."
        )


def _gapped_estimate(
    config: _Config,
    pool: _Pool,
    constraint: Constraint,
    rtol: float,
    used: dict[str, Any],
    scale2: float,
) -> CMEstimate:
    """The pooled time-varying least squares with batch-means standard errors."""
    model, L, lags = config.model, config.filter_gain, config.n_lags
    C_Q, C_R = AutocovarianceMap(model, L, lags)(config.Q_cols, config.R_cols)
    stationary = np.concatenate([C_Q, C_R])  # the gap-free logs: per pair
    expected = pool.expected + stationary * pool.gap_free_pairs[None, :, None, None]
    counts = pool.counts
    with np.errstate(invalid="ignore", divide="ignore"):
        C = np.where(counts > 0, pool.sums / np.maximum(counts, 1.0), 0.0)
    with np.errstate(over="ignore", invalid="ignore"):
        _check_stable_on_pattern(expected, counts, pool.n_samples)
    bounds = _gap_free_bounds(model, L, config.resolved, lags)
    design = _pattern_design(
        model, L, expected, counts, config.resolved, lags, rtol, pool.n_samples, bounds
    )
    batches = pool.coarsened(MAX_BATCHES)
    enough = batches.batch_sums.shape[0] >= MIN_BATCHES
    rows = C.size  # never Bartlett's formula here: it assumes a gap-free sequence
    cov = _batch_covariance(C, batches, counts) if enough else np.full((rows, rows), np.nan)
    est = solve_cm(
        design,
        C,
        constraint,
        used,
        n_samples=pool.n_samples,
        burn_in=pool.n_dropped,
        scale2=scale2,
        sample_covariance=cov,
    )
    entries = pool.n_samples * model.n_outputs
    notes = (
        f"{entries - pool.n_missing} of {entries} measurement entries observed; CM with the "
        "time-varying design of the gap pattern"
        + ("" if enough else "; the logs are too short for batch-means standard errors"),
    )
    return replace(est, notes=est.notes + notes)


def _batch_covariance(C: FloatArray, batches: _Pool, counts: FloatArray) -> FloatArray:
    """Covariance of the vectorised pooled autocovariances from the batch sums (as
    :func:`~._cm_gaps.batch_means_covariance`; neighbours pair only within a log)."""
    rows = C.size
    terms = batches.batch_sums - C[None] * batches.batch_counts
    d = terms.reshape(terms.shape[0], rows) / np.maximum(counts, 1.0).reshape(rows)
    cov = d.T @ d
    same_log = ~batches.batch_first[1:]
    cross = d[1:][same_log].T @ d[:-1][same_log]
    cov = cov + cross + cross.T
    return np.asarray(project_psd(0.5 * (cov + cov.T)))
