"""CM on Dask arrays: one task graph per pass, on whatever scheduler is active.

A ``dask.array`` log ``(N, p)`` chunked along time is filtered chunk by chunk in parallel
(:mod:`._time_split`: zero-start end states, a prefix scan, then each chunk from its true
start); the chunks' statistics join in a tree, and the logs of a fleet (a list of such
arrays) merge in a tree. Only statistics travel: per chunk ``O(n_lags p^2)`` lag sums
and at most :data:`~._statistics.MAX_STORED_BATCHES` batch sums, plus ``2 (n_lags - 1)``
innovations; the data stay where the scheduler loaded them (Zarr, ``.npy`` memory maps,
``from_delayed`` on the workers). ``dask.compute`` runs the graph, so the threaded
scheduler, processes or a ``distributed.Client`` all work unchanged.

A log with a missing entry has a time-varying filter and design: its chunks stream in
order through :meth:`CMStatistics.update` instead (exact, out of core, not parallel in
time; other logs stay parallel). An ``(n_runs, N, p)`` array keeps in-memory CM's
meaning: one estimate per run, each block of runs estimated by the in-memory code.

The core imports dask only here, and only when given a dask object.
"""

from __future__ import annotations

import importlib
import itertools
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from .._innovations import ObservedPattern
from .._linalg import FloatArray
from .._model import LinearModel
from .._result import CMEstimate
from .._threads import blas_limited
from .._validation import data_scale
from ..exceptions import DataError, DimensionError, ModelError
from ._cm_checks import check_start
from ._cm_gaps import _stacked, observed_rms
from ._registry import Data
from ._statistics_parts import _Config, _OpenLog, _pairs_merged, _Pool

if TYPE_CHECKING:  # the accumulator imports this module to take dask arrays
    from ._statistics import CMStatistics
from ._time_split import (
    Segment,
    batch_length_for,
    boundary_states,
    checked_chunk,
    joined,
    segment,
    zero_start_end,
)

__all__ = ["HEAD_ROWS", "batched_dask", "is_dask_array", "is_dask_data", "stream_dask"]

#: Rows of each log read up front for the start-up check and the data's scale.
HEAD_ROWS = 4096


def _module(name: str) -> Any:
    """A dask module, imported on first use (the core never imports dask otherwise)."""
    return importlib.import_module(name)


def is_dask_array(value: object) -> bool:
    """Whether ``value`` is a ``dask.array.Array`` (without importing dask)."""
    return type(value).__module__.split(".")[0] == "dask" and hasattr(value, "__dask_graph__")


def is_dask_data(measurements: object) -> bool:
    """A dask array, or a list (tuple) of logs with at least one."""
    if is_dask_array(measurements):
        return True
    return isinstance(measurements, (list, tuple)) and any(map(is_dask_array, measurements))


def _as_log(value: Any, name: str, p: int) -> Any:
    """A 2-D dask log ``(N, p)`` with its outputs in one chunk."""
    da = _module("dask.array")

    log = value if is_dask_array(value) else da.asarray(np.asarray(value, dtype=np.float64))
    if log.ndim == 1 and p == 1:
        log = log[:, None]
    if log.ndim != 2 or log.shape[1] != p:
        raise DimensionError(
            f"{name} has shape {log.shape}, but a log is (n_samples, {p}) (n_outputs = {p}); "
            "a dask array of several logs is (n_runs, N, p), or pass a list of logs."
        )
    if log.dtype.kind not in "fiub":
        raise DataError(f"{name} has dtype {log.dtype}; measurements are real numbers.")
    return log if log.numblocks[1] == 1 else log.rechunk({1: -1})  # no task per log


def _aligned_inputs(model: LinearModel, inputs: Any, log: Any, name: str) -> Any:
    """Inputs as a dask array chunked like the log along time (None without B/D)."""
    da = _module("dask.array")

    if not model.n_inputs:
        return None
    if inputs is None:
        raise ModelError(f"the model has known inputs (B or D): give inputs for {name}.")
    u = inputs if is_dask_array(inputs) else da.asarray(np.asarray(inputs, dtype=np.float64))
    if u.ndim == 1 and model.n_inputs == 1:
        u = u[:, None]
    if u.shape != (log.shape[0], model.n_inputs):
        raise DimensionError(
            f"inputs of {name} have shape {u.shape}, but the log needs "
            f"({log.shape[0]}, {model.n_inputs}) (one row per sample, m = {model.n_inputs})."
        )
    return u.rechunk((log.chunks[0], -1))


# --- tasks (plain functions of plain data: they run on any worker; the passes over data
# hold the BLAS to one thread there too, see _threads) ----------------------------------


@blas_limited
def _end_task(config: _Config, z: Any, u: Any, where: str) -> FloatArray:
    chunk, inputs = checked_chunk(config, z, u, where)
    return zero_start_end(config, chunk, inputs)


@blas_limited
def _segment_task(
    config: _Config,
    z: Any,
    u: Any,
    states: list[FloatArray],
    index: int,
    start: int,
    burn_in: int,
    batch_length: int,
    scale: float,
    where: str,
    check: bool = False,
) -> Segment | None:
    chunk, inputs = checked_chunk(config, z, u, where)
    if check and not np.isnan(chunk).any():  # a log's first chunk: in-memory CM's check
        check_start(config.model, chunk, inputs, states[0], float(np.sqrt(np.mean(chunk**2))))
    return segment(config, chunk, inputs, states[index], start, burn_in, batch_length, scale)


def _join_task(config: _Config, *parts: Segment | None) -> Segment | None:
    out = parts[0]
    for part in parts[1:]:
        out = joined(config, out, part)
    return out


def _pooled_task(config: _Config, *parts: tuple[float, _Pool] | None) -> tuple[float, _Pool] | None:
    """Closed logs' statistics added; (scale, pool) pairs, rescaled as merge does."""
    out: tuple[float, _Pool] | None = None
    for part in parts:
        if part is None:
            return None
        if out is None:
            out = part
            continue
        scale, pool = out
        out = (scale, pool.plus(part[1].rescaled(scale / part[0])))
    return out


def _closed_task(config: _Config, seg: Segment | None, scale: float) -> tuple[float, _Pool] | None:
    if seg is None:
        return None
    if seg.offset or seg.start:
        raise ValueError(f"a whole log starts at sample 0, batch 0, not {seg.start}, {seg.offset}")
    return (scale, seg.log.closed(config))


def _tree(combine: Callable[..., Any], config: Any, parts: list[Any], fan_in: int = 8) -> Any:
    """Delayed ``combine(config, *group)`` over groups of ``fan_in``, level by level (in
    order: combine need not be commutative)."""
    dask = _module("dask")

    task = dask.delayed(combine, pure=True)
    while len(parts) > 1:
        parts = [task(config, *parts[i : i + fan_in]) for i in range(0, len(parts), fan_in)]
    return parts[0]


# --- one log's graph ------------------------------------------------------------------------


def _log_graph(
    config: _Config,
    config_d: Any,
    z: Any,
    u: Any,
    x0: FloatArray,
    offset: int,
    burn_in: int,
    batch_length: int,
    scale: Any,
    name: str,
    check_start_of_log: bool = False,
) -> Any:
    """Delayed :class:`Segment` of log ``z`` from prior state ``x0`` at sample ``offset``
    (None when it has a missing entry); ``check_start_of_log``: refuse an ``x0`` far from
    the first measurement, as in-memory CM does."""
    dask = _module("dask")

    lengths = [int(c) for c in z.chunks[0]]
    bounds = np.concatenate([[0], np.cumsum(lengths)]).astype(int)
    z_blocks = z.to_delayed(optimize_graph=False).ravel()
    u_blocks = (
        u.to_delayed(optimize_graph=False).ravel() if u is not None else [None] * len(lengths)
    )
    if len(lengths) == 1:
        states: Any = [x0]
    else:
        horizon, ends = config.horizon, []
        end = dask.delayed(_end_task, pure=True)
        for c in range(len(lengths) - 1):
            a, b = int(bounds[c]), int(bounds[c + 1])
            lo = a if horizon is None else max(a, b - horizon)
            tail_u = None if u is None else u[lo:b]
            ends.append(end(config_d, z[lo:b], tail_u, f"{name}[{lo}:{b}]"))
        zero = np.zeros(config.model.n_states)
        states = dask.delayed(boundary_states, pure=True)(config_d, x0, [*ends, zero], lengths)
    seg = dask.delayed(_segment_task, pure=True)
    parts = [
        seg(
            config_d,
            z_blocks[c],
            u_blocks[c],
            states,
            c,
            offset + int(bounds[c]),
            burn_in,
            batch_length,
            scale,
            f"{name}[{bounds[c]}:{bounds[c + 1]}]",
            check_start_of_log and c == 0,
        )
        for c in range(len(lengths))
    ]
    return _tree(_join_task, config_d, parts)


def _heads(logs: Sequence[Any]) -> list[FloatArray]:
    """The first :data:`HEAD_ROWS` rows of every log, read in one compute."""
    dask = _module("dask")

    return [np.asarray(h, dtype=np.float64) for h in dask.compute(*[z[:HEAD_ROWS] for z in logs])]


def _head_scale(head: FloatArray) -> float | None:
    observed = ~np.isnan(head)
    if not observed.any():
        return None
    pattern = ObservedPattern(observed, np.where(observed, head, 0.0))
    return data_scale(pattern.filled, observed_rms(pattern))


def _streamed(stats: CMStatistics, z: Any, u: Any) -> None:
    """``z`` fed to ``stats`` chunk by chunk, in order (a log with gaps)."""
    dask = _module("dask")

    bounds = np.concatenate([[0], np.cumsum(z.chunks[0])]).astype(int)
    for a, b in itertools.pairwise(bounds):
        block = z[a:b] if u is None else (z[a:b], u[a:b])
        values = dask.compute(block)[0]
        if u is None:
            stats.update(np.asarray(values))
        else:
            stats.update(np.asarray(values[0]), np.asarray(values[1]))


def stream_dask(stats: CMStatistics, measurements: Any, inputs: Any = None) -> None:
    """:meth:`CMStatistics.update` with a dask array: the open log continued by it, in
    parallel over its time chunks (in order when it, or the open log, has gaps)."""
    config = stats._config
    z = _as_log(measurements, "measurements", config.model.n_outputs)
    u = _aligned_inputs(config.model, inputs, z, "measurements")
    if z.shape[0] == 0:
        return
    log = stats._log
    if stats._scale is None:
        stats._scale = _head_scale(_heads([z])[0])
    if log.gapped:
        _streamed(stats, z, u)
        return
    dask = _module("dask")

    length = batch_length_for(config, log.steps + z.shape[0], log.burn_in)
    earlier = _coarsened_to(log, length)
    scale = 1.0 if stats._scale is None else stats._scale
    graph = _log_graph(
        config,
        dask.delayed(config),
        z,
        u,
        log.x,
        log.steps,
        log.burn_in,
        length,
        scale,
        "measurements",
    )
    (seg,) = dask.compute(graph)
    if seg is None:
        _streamed(stats, z, u)
        return
    head = np.zeros((0, config.model.n_outputs))
    whole = joined(config, Segment(earlier, 0, head), seg)
    if whole is None or whole.offset:
        raise ValueError("the open log and its continuation did not join from batch 0")
    whole.log.n_missing = log.n_missing
    stats._log = whole.log


def _coarsened_to(log: _OpenLog, length: int) -> _OpenLog:
    """The open log with its batches merged up to ``length`` (a power-of-two multiple)."""
    out = replace(log)
    while out.batch_length < length:
        out.batch_sums = _pairs_merged(out.batch_sums)
        out.batch_counts = _pairs_merged(out.batch_counts)
        out.batch_length *= 2
    return out


# --- (n_runs, N, p): one estimate per run, as in memory -----------------------------------


def batched_dask(
    run: Callable[[LinearModel, Data, Any], CMEstimate],
    model: LinearModel,
    data: Data,
    options: Any,
) -> CMEstimate:
    """In-memory CM on each block of runs of an ``(n_runs, N, p)`` dask array (time in one
    chunk), stacked into one batched estimate."""
    dask = _module("dask")

    z: Any = data.measurements
    z = z.rechunk({1: -1, 2: -1})
    bounds = np.concatenate([[0], np.cumsum(z.chunks[0])]).astype(int)
    task = dask.delayed(_run_block, pure=True)
    parts = []
    for a, b in itertools.pairwise(bounds):
        u = None if data.inputs is None else _rows_of(data.inputs, a, b)
        x0 = None if data.x0 is None else _rows_of(data.x0, a, b)
        parts.append(task(run, model, z[a:b], u, x0, options))
    results: tuple[CMEstimate, ...] = dask.compute(*parts)
    if len(results) == 1:
        return results[0]
    members = [np.arange(a, b) for a, b in itertools.pairwise(bounds)]
    return _stacked(list(zip(members, results, strict=True)), int(bounds[-1]))


def _rows_of(value: Any, a: int, b: int) -> Any:
    array = value if is_dask_array(value) else np.asarray(value)
    return array[a:b] if np.ndim(array) >= 2 else array


@blas_limited
def _run_block(
    run: Callable[[LinearModel, Data, Any], CMEstimate],
    model: LinearModel,
    z: Any,
    u: Any,
    x0: Any,
    options: Any,
) -> CMEstimate:
    u = None if u is None else np.asarray(u)
    x0 = None if x0 is None else np.asarray(x0)
    return run(model, Data(np.asarray(z), u, x0), options)
