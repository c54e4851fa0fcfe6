"""Pooled fleets: one correlation-method estimate from a list of logs of any lengths.

A *list* (or tuple) of 2-D logs ``(N_i, p)`` is a fleet: the logs are independent
stretches of one system, filtered with one gain, and their lag sums pool
(:class:`~._statistics.CMStatistics`, fed one log at a time) into a single estimate from
all the data. The type decides, not the lengths: a list of logs of equal lengths is a
fleet too (pooled), so a result does not change shape when the lengths happen to agree;
an ``(n_runs, N, p)`` array keeps the per-run estimates (``np.stack(logs)``).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import reduce
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._arguments import as_initial_state, as_inputs
from .._linalg import FloatArray
from .._model import LinearModel
from .._result import CMEstimate
from .._validation import as_time_series, root_mean_square
from .._warnings import warn
from ..exceptions import DataError, DimensionError, ModelError, ShortLogWarning
from ._cm_gaps import _reissue_summary, pattern_lags
from ._memo import default_lags, gain_facts
from ._registry import Data
from ._statistics import CMStatistics

__all__ = [
    "Fleet",
    "FleetPass",
    "burn_ins",
    "fleet_error",
    "is_fleet",
    "per_log_entries",
    "pooled_estimate",
]

#: A default burn-in that leaves more than this share of the start-up transient warns.
BURN_IN_WARN = 0.1


def is_fleet(measurements: object, n_outputs: int) -> bool:
    """Whether ``measurements`` is a list (or tuple) of 2-D logs: a pooled fleet.

    A filterpy-style single log, a list of ``(p, 1)`` columns, is not one; neither is a
    list of rows (one log as nested lists) nor an array.
    """
    if not isinstance(measurements, (list, tuple)) or not measurements:
        return False
    try:
        shapes = [np.shape(log) for log in measurements]
    except ValueError:  # a ragged entry: one log that as_time_series will describe
        return False
    if not all(len(shape) == 2 for shape in shapes):
        return False
    return not all(shape == (n_outputs, 1) for shape in shapes)


def fleet_error(method: str) -> ModelError:
    """The error for a list of logs given to a method that does not pool them."""
    return ModelError(
        f"measurements is a list of logs (a pooled fleet), which method={method!r} does not "
        "take (method='cm' pools them into one estimate); for one estimate per log pass "
        "np.stack(logs), an (n_runs, N, p) array of equal-length logs, or loop over the logs."
    )


def per_log_entries(value: ArrayLike | None, name: str, n_logs: int) -> tuple[Any, ...]:
    """One entry per log of a fleet's ``x0`` or ``inputs`` (None: None for every log)."""
    if value is None:
        return (None,) * n_logs
    if isinstance(value, (list, tuple)) and len(value) == n_logs:
        return tuple(value)
    got = (
        f"a {type(value).__name__} of {len(value)} entries"
        if isinstance(value, (list, tuple))
        else f"an array of shape {np.shape(value)}"
    )
    raise DimensionError(
        f"{name} for a list of {n_logs} logs must be a list with one entry per log (or None), "
        f"got {got}; e.g. {name}=[{name}_0, {name}_1, ...]."
    )


@dataclass(frozen=True, eq=False)
class Fleet:
    """The checked logs of a fleet, their inputs and initial states (read-only views)."""

    logs: tuple[FloatArray, ...]
    inputs: tuple[FloatArray, ...]
    starts: tuple[FloatArray, ...]

    @classmethod
    def of(
        cls,
        model: LinearModel,
        data: Data,
        check_start: Callable[[LinearModel, FloatArray, FloatArray, FloatArray, float], None],
    ) -> Fleet:
        """Check every log (2-D, ``p`` outputs; NaN marks a missing sample), its inputs and
        its ``x0`` (``check_start``: the start-up check of a complete log)."""
        model.require_time_invariant("a list of logs (a pooled fleet)")
        entries: Sequence[ArrayLike] = data.measurements  # type: ignore[assignment]
        n_logs, p = len(entries), model.n_outputs
        x0s, us = (
            per_log_entries(data.x0, "x0", n_logs),
            per_log_entries(data.inputs, "inputs", n_logs),
        )
        logs, inputs, starts = [], [], []
        for i, (entry, u_i, x0_i) in enumerate(zip(entries, us, x0s, strict=True)):
            name = f"measurements[{i}]"
            z = as_time_series(entry, name, p, channel_name="n_outputs", allow_missing=True)
            if z.ndim != 2:
                raise DimensionError(
                    f"{name} has shape {z.shape}, but each log of a list is (n_samples, {p}); "
                    "an (n_runs, N, p) array is a batch of its own (estimated per run)."
                )
            u = as_inputs(model, u_i, z)
            if model.n_inputs and not np.all(np.isfinite(u)):
                raise DataError(
                    f"inputs[{i}] contain NaN or infinite values; known inputs must be known "
                    "at every step (only measurements may be missing)."
                )
            start = as_initial_state(model, x0_i, ())
            rms = root_mean_square(z)
            if np.isfinite(rms):
                check_start(model, z, u, start, rms)
            logs.append(z)
            inputs.append(u)
            starts.append(start)
        return cls(tuple(logs), tuple(inputs), tuple(starts))

    @property
    def shortest(self) -> int:
        """Samples of the shortest log."""
        return int(min(z.shape[0] for z in self.logs))

    @property
    def any_missing(self) -> bool:
        return any(bool(np.isnan(z).any()) for z in self.logs)

    def reporting_share(self) -> FloatArray:
        """The share of all the fleet's samples in which each output reports, ``(p,)``."""
        observed = sum(np.count_nonzero(~np.isnan(z), axis=0) for z in self.logs)
        total = sum(z.shape[0] for z in self.logs)
        return np.asarray(observed / total, dtype=np.float64)

    def default_lags(self, model: LinearModel) -> int:
        """The in-memory default of CM, extended as each gapped log's pattern asks."""
        lags = default_lags(model)
        for z in self.logs:
            missing = np.isnan(z)
            if missing.any():
                lags = max(lags, pattern_lags(default_lags(model), ~missing))
        return lags


@dataclass(frozen=True, eq=False)
class FleetPass:
    """One pooled CM pass over a fleet for a given gain (the interface of CM's passes)."""

    model: LinearModel
    fleet: Fleet
    lags: int
    fixed_burn: int | None
    options: Any
    refining: bool
    recorded: dict[str, Any]

    @classmethod
    def of(
        cls,
        model: LinearModel,
        fleet: Fleet,
        options: Any,
        refining: bool,
        recorded: dict[str, Any],
    ) -> FleetPass:
        lags = fleet.default_lags(model) if recorded["n_lags"] is None else recorded["n_lags"]
        burn = options.burn_in  # checked with the recorded options
        per_log = options.per_log
        if not isinstance(per_log, (bool, np.bool_)):
            raise ModelError(f"per_log must be True or False, got {per_log!r}.")
        recorded = recorded | {"n_lags": lags, "per_log": bool(per_log)}
        return cls(model, fleet, lags, burn, options, refining, recorded)

    def __call__(self, gain: FloatArray, source: str) -> CMEstimate:
        """The pooled estimate with filter gain ``gain`` (and each log's, with per_log)."""
        burns = self._burn_ins(gain)
        o = self.options
        template = CMStatistics(
            self.model,
            filter_gain=gain,
            n_lags=self.lags,
            burn_in=self.fixed_burn,
            structure=o.structure,
            rank_rtol=self.recorded["rank_rtol"],
        )
        parts = []
        stats = template
        fleet = self.fleet
        for z, u, start, burn in zip(fleet.logs, fleet.inputs, fleet.starts, burns, strict=True):
            if self.recorded["per_log"]:
                stats = template._empty_like()
                parts.append(stats)
            stats.new_log(start, burn_in=burn)
            stats.update(z, u if self.model.n_inputs else None)
        pooled = reduce(CMStatistics.merge, parts) if parts else template
        burn_record = self.fixed_burn if self.fixed_burn is not None else tuple(burns)
        recorded = self.recorded | {"gain": source, "burn_in": burn_record}
        return pooled_estimate(pooled, parts, burns, o.constraint, recorded)

    def _burn_ins(self, gain: FloatArray) -> list[int]:
        lengths = [z.shape[0] for z in self.fleet.logs]
        return burn_ins(self.model, gain, lengths, self.fixed_burn)


def pooled_estimate(
    pooled: CMStatistics,
    parts: Sequence[CMStatistics],
    burns: Sequence[int],
    constraint: Any,
    recorded: dict[str, Any],
) -> CMEstimate:
    """The pooled statistics solved, with each log's own estimate when ``parts`` holds
    them (its warnings summarised once per kind)."""
    est = pooled._solve(constraint, recorded["rank_rtol"], recorded)
    if not parts:
        return est
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        each = tuple(
            part._solve(constraint, recorded["rank_rtol"], recorded | {"burn_in": burn})
            for part, burn in zip(parts, burns, strict=True)
        )
    _reissue_summary(caught, len(parts))
    return replace(est, per_log=each)


def burn_ins(
    model: LinearModel, gain: FloatArray, lengths: Sequence[int], fixed: int | None
) -> list[int]:
    """Each log's burn-in: the given one, or the in-memory default of its length (with
    one warning for the logs too short for the filter's start-up)."""
    if fixed is not None:
        return [fixed] * len(lengths)
    facts = gain_facts(model, gain)
    burns = [facts.burn_in(int(n)) for n in lengths]
    left = [facts.transient_left(b) for b in burns]
    short = [i for i, share in enumerate(left) if share > BURN_IN_WARN]
    if short:
        worst = max(left)
        warn(
            f"{len(short)} of {len(burns)} logs are short for this filter's start-up (log "
            f"{short[0]} first): the default burn-in (10 % of each log) leaves up to "
            f"{100 * worst:.0f} % of the initial error; the estimate may be biased by x0: "
            "give x0 near each log's first state, a faster filter gain, or burn_in=...",
            ShortLogWarning,
        )
    return burns
