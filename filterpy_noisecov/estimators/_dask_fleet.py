"""CM's pass over dask logs: one log, or a fleet (a list), pooled in one task graph.

Logs in one chunk are grouped, several per task, so that the scheduler's cost per task
(about a millisecond on ``distributed``) does not swamp the filtering of short logs;
each group feeds its logs through one :class:`CMStatistics`, gaps included. A log in
several time chunks gets the exact time-parallel graph of :mod:`._dask_cm`. The groups'
and logs' statistics then add up in a tree (:func:`~._dask_cm._pooled_task`). A log
in several chunks with a missing entry is streamed in order afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .._arguments import as_initial_state
from .._linalg import FloatArray
from .._model import LinearModel
from .._result import CMEstimate
from .._validation import as_time_series, root_mean_square
from ..exceptions import DataError, ModelError
from ._cm_checks import check_start
from ._dask_cm import (
    HEAD_ROWS,
    _aligned_inputs,
    _as_log,
    _closed_task,
    _head_scale,
    _log_graph,
    _module,
    _pooled_task,
    _streamed,
    _tree,
    is_dask_array,
)
from ._fleet import burn_ins, per_log_entries, pooled_estimate
from ._memo import default_lags
from ._registry import Data
from ._statistics import CMStatistics
from ._statistics_parts import _Config, _OpenLog, _Pool
from ._time_split import Segment, batch_length_for

__all__ = ["GROUP_SAMPLES", "DaskFleet", "DaskPass"]

#: Samples of single-chunk logs filtered per task (short logs are grouped up to this).
GROUP_SAMPLES = 2**20

Part = tuple[float, _Pool] | None


@dataclass(frozen=True, eq=False)
class DaskFleet:
    """Dask logs (one, or a list) with their inputs and starts; no data read yet."""

    logs: tuple[Any, ...]
    inputs: tuple[Any, ...]
    starts: tuple[FloatArray, ...]
    single: bool
    holders: tuple[str | None, ...]  # the worker holding each single-chunk log, if known

    @classmethod
    def of(cls, model: LinearModel, data: Data) -> DaskFleet:
        """Check the shapes of every log, its inputs and ``x0`` (the values are checked in
        the tasks that read them)."""
        model.require_time_invariant("dask arrays (CM over chunks)")
        single = is_dask_array(data.measurements)
        entries = [data.measurements] if single else list(data.measurements)  # type: ignore[arg-type]
        n, p = len(entries), model.n_outputs
        names = _names(n, single)
        x0s = [data.x0] if single else per_log_entries(data.x0, "x0", n)
        us = [data.inputs] if single else per_log_entries(data.inputs, "inputs", n)
        logs = [_as_log(z, name, p) for z, name in zip(entries, names, strict=True)]
        for z, name in zip(logs, names, strict=True):
            if z.shape[0] == 0:
                raise DataError(f"{name} has no samples.")
        inputs = [
            _aligned_inputs(model, u, z, name) for u, z, name in zip(us, logs, names, strict=True)
        ]
        starts = [as_initial_state(model, x0, ()) for x0 in x0s]
        holders = _holders(entries)
        return cls(tuple(logs), tuple(inputs), tuple(starts), single, holders)

    @property
    def shortest(self) -> int:
        return int(min(z.shape[0] for z in self.logs))

    @property
    def any_missing(self) -> bool:
        """Unknown before the pass reads the data: CM's retry with the reporting share of
        each output, for a gain that diverges through gaps, does not apply."""
        return False

    def reporting_share(self) -> FloatArray:  # pragma: no cover - any_missing is False
        raise NotImplementedError


def _holders(entries: list[Any]) -> tuple[str | None, ...]:
    """The ``distributed`` worker holding each single-chunk log already in memory there
    (None: not persisted, several chunks, or no client): tasks then group the logs that
    sit together, so that grouping moves no data between workers."""
    none: tuple[str | None, ...] = (None,) * len(entries)
    try:
        client = _module("distributed").default_client()
    except (ImportError, ValueError):
        return none
    keys = [_single_key(z) for z in entries]
    try:
        who = client.who_has([z for z, k in zip(entries, keys, strict=True) if k is not None])
    except Exception:  # a client that cannot answer only loses the locality
        return none
    return tuple((sorted(who.get(k) or [None])[0] if k is not None else None) for k in keys)


def _single_key(z: Any) -> Any:
    """The one key of a dask array in a single chunk (None otherwise or for NumPy)."""
    if not is_dask_array(z) or z.npartitions != 1:
        return None
    return z.__dask_keys__()[0][0] if z.ndim == 2 else z.__dask_keys__()[0]


def _names(n: int, single: bool) -> list[str]:
    return ["measurements"] if single else [f"measurements[{i}]" for i in range(n)]


def _group_task(
    config: _Config,
    logs: list[Any],
    inputs: list[Any],
    starts: list[FloatArray],
    burns: list[int],
    names: list[str],
    per_log: bool,
) -> list[Part]:
    """Single-chunk logs through one accumulator (each its own with ``per_log``)."""
    stats = CMStatistics._of_config(config)
    out: list[Part] = []
    for z, u, start, burn, name in zip(logs, inputs, starts, burns, names, strict=True):
        if per_log:
            stats = CMStatistics._of_config(config)
        values = as_time_series(
            z, name, config.model.n_outputs, channel_name="n_outputs", allow_missing=True
        )
        known = None if u is None else np.asarray(u, dtype=np.float64)
        rms = root_mean_square(values)
        if np.isfinite(rms):  # complete: in-memory CM's start-up check
            u0 = np.zeros((values.shape[0], 0)) if known is None else known
            check_start(config.model, values, u0, start, rms)
        if stats._scale is None:
            stats._scale = _head_scale(values[:HEAD_ROWS])
        stats.new_log(start, burn_in=burn)
        try:
            stats.update(values, known)
        except DataError as exc:
            raise DataError(f"{name}: {exc}") from None
        refuse_dead_output(stats._log, name)
        if per_log:
            out.append(_closed_part(stats))
    return out if per_log else [_closed_part(stats)]


def refuse_dead_output(log: _OpenLog, name: str) -> None:
    """A log with an output that never changed is refused where it is read, by its name
    (the pooled statistics of a task graph do not keep the logs' order)."""
    constant = np.flatnonzero((log.low == log.high) & (log.seen >= 2))
    if constant.size:
        j = int(constant[0])
        raise DataError(
            f"output {j} of {name} is constant ({log.low[j]:g}) over its observed samples: a "
            "dead or saturated sensor carries no noise to estimate; leave that log out, or "
            "drop that output (its row of H)."
        )


def _closed_part(stats: CMStatistics) -> Part:
    stats._close_open_log()
    return (1.0 if stats._scale is None else stats._scale, stats._pool)


def _scale_task(head: Any, name: str) -> float:
    """The data's scale from a log's first rows (checked: they are read here first)."""
    rows = as_time_series(head, name, head.shape[-1], channel_name="n_outputs", allow_missing=True)
    return _head_scale(rows) or 1.0


@dataclass(frozen=True, eq=False)
class DaskPass:
    """One pooled CM pass over dask logs for a given gain (the interface of CM's passes)."""

    model: LinearModel
    fleet: DaskFleet
    lags: int
    fixed_burn: int | None
    options: Any
    refining: bool
    recorded: dict[str, Any]

    @classmethod
    def of(
        cls,
        model: LinearModel,
        fleet: DaskFleet,
        options: Any,
        refining: bool,
        recorded: dict[str, Any],
    ) -> DaskPass:
        lags = default_lags(model) if recorded["n_lags"] is None else recorded["n_lags"]
        per_log = options.per_log
        if not isinstance(per_log, (bool, np.bool_)):
            raise ModelError(f"per_log must be True or False, got {per_log!r}.")
        if fleet.single and per_log:
            raise ModelError(
                "per_log=True applies to a list of logs; a single dask log has no other estimate."
            )
        recorded = recorded | {"n_lags": lags}
        if not fleet.single:
            recorded = recorded | {"per_log": bool(per_log)}
        return cls(model, fleet, lags, options.burn_in, options, refining, recorded)

    def __call__(self, gain: FloatArray, source: str) -> CMEstimate:
        """The pooled estimate with filter gain ``gain`` (and each log's, with per_log)."""
        o = self.options
        template = CMStatistics(
            self.model,
            filter_gain=gain,
            n_lags=self.lags,
            burn_in=self.fixed_burn,
            structure=o.structure,
            rank_rtol=self.recorded["rank_rtol"],
        )
        burns = self._burn_ins(gain)
        per_log = bool(self.recorded.get("per_log", False))
        parts = self._parts(template._config, burns, per_log)
        stats = [_as_statistics(template, part) for part in parts]
        pooled = stats[0]
        for more in stats[1:]:
            pooled = pooled.merge(more)
        burn_record = self.fixed_burn if self.fixed_burn is not None else _burn_record(burns)
        recorded = self.recorded | {"gain": source, "burn_in": burn_record}
        return pooled_estimate(pooled, stats if per_log else [], burns, o.constraint, recorded)

    def _parts(self, config: _Config, burns: list[int], per_log: bool) -> list[Part]:
        """Every log's statistics (per_log), or the pooled ones, from one task graph."""
        dask = _module("dask")
        fleet = self.fleet
        config_d = dask.delayed(config)
        names = _names(len(fleet.logs), fleet.single)
        order: list[list[int]] = []  # the logs behind each delayed part, in order
        delayed: list[Any] = []
        group_task = dask.delayed(_group_task, pure=True)
        group: list[int] = []

        def close_group() -> None:
            if group:
                pick = [[fleet.logs[i].to_delayed(optimize_graph=False).ravel()[0] for i in group]]
                pick += [[_block(fleet.inputs[i]) for i in group]]
                args = (
                    [fleet.starts[i] for i in group],
                    [burns[i] for i in group],
                    [names[i] for i in group],
                )
                delayed.append(group_task(config_d, *pick, *args, per_log))
                order.append(list(group))
                group.clear()

        single = [i for i, z in enumerate(fleet.logs) if len(z.chunks[0]) == 1]
        for holder in dict.fromkeys(fleet.holders[i] for i in single):  # where data sit
            size = 0
            for i in (i for i in single if fleet.holders[i] == holder):
                group.append(i)
                size += fleet.logs[i].shape[0]
                if size >= GROUP_SAMPLES:
                    close_group()
                    size = 0
            close_group()
        for i, z in enumerate(fleet.logs):
            if len(z.chunks[0]) == 1:
                continue
            scale = dask.delayed(_scale_task, pure=True)(z[:HEAD_ROWS], f"{names[i]}[:{HEAD_ROWS}]")
            length = batch_length_for(config, z.shape[0], burns[i])
            seg = _log_graph(
                config, config_d, z, fleet.inputs[i], fleet.starts[i], 0, burns[i], length,
                scale, names[i], check_start_of_log=True,
            )  # fmt: skip
            delayed.append(dask.delayed(_listed_part, pure=True)(config_d, seg, scale, names[i]))
            order.append([i])
        if per_log:
            computed = dask.compute(*delayed)
            parts: list[Part] = [None] * len(fleet.logs)
            for members, result in zip(order, computed, strict=True):
                for i, part in zip(members, result, strict=True):
                    parts[i] = part
        else:
            flat = [dask.delayed(_first, pure=True)(config_d, d) for d in delayed]
            parts = [dask.compute(_tree(_pooled_task, config_d, flat))[0]]
        if any(part is None for part in parts):  # a chunked log with gaps: streamed in order
            parts = self._streaming_gapped(config, burns, parts, order, per_log)
        return parts

    def _streaming_gapped(
        self,
        config: _Config,
        burns: list[int],
        parts: list[Part],
        order: list[list[int]],
        per_log: bool,
    ) -> list[Part]:
        """The statistics again, the chunked logs with gaps streamed chunk by chunk (their
        filter is time-varying); the others from the graph, recomputed (rare)."""
        dask = _module("dask")
        fleet = self.fleet
        config_d = dask.delayed(config)
        names = _names(len(fleet.logs), fleet.single)
        each: list[Part] = []
        for i, (z, u, start) in enumerate(zip(fleet.logs, fleet.inputs, fleet.starts, strict=True)):
            if len(z.chunks[0]) == 1:
                zs, us = dask.compute([z], [u])
                grouped = _group_task(config, zs, us, [start], [burns[i]], [names[i]], True)
                each.append(grouped[0])
                continue
            scale = float(
                dask.compute(dask.delayed(_scale_task)(z[:HEAD_ROWS], f"{names[i]}[:{HEAD_ROWS}]"))[
                    0
                ]
            )
            length = batch_length_for(config, z.shape[0], burns[i])
            seg = _log_graph(config, config_d, z, u, start, 0, burns[i], length, scale, names[i])
            (part,) = dask.compute(dask.delayed(_closed_task)(config_d, seg, scale))
            if part is None:
                stats = CMStatistics._of_config(config)
                stats.new_log(start, burn_in=burns[i])
                _streamed(stats, z, u)
                part = _closed_part(stats)
            each.append(part)
        return each if per_log else [_pooled_task(config, *each)]

    def _burn_ins(self, gain: FloatArray) -> list[int]:
        lengths = [int(z.shape[0]) for z in self.fleet.logs]
        return burn_ins(self.model, gain, lengths, self.fixed_burn)


def _block(u: Any) -> Any:
    return None if u is None else u.to_delayed(optimize_graph=False).ravel()[0]


def _listed_part(config: _Config, seg: Segment | None, scale: float, name: str) -> list[Part]:
    if seg is not None:
        refuse_dead_output(seg.log, name)
    return [_closed_task(config, seg, scale)]


def _first(config: _Config, parts: list[Part]) -> Part:
    """A group's parts pooled (or one chunked log's part)."""
    return _pooled_task(config, *parts)


def _burn_record(burns: list[int]) -> int | tuple[int, ...]:
    return burns[0] if len(burns) == 1 else tuple(burns)


def _as_statistics(template: CMStatistics, part: Part) -> CMStatistics:
    if part is None:  # _parts streams every log with gaps again before this
        raise ValueError("a log's statistics are missing")
    stats = template._empty_like()
    stats._scale, stats._pool = part
    return stats
