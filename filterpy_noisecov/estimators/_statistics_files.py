"""The file form of :class:`~._statistics.CMStatistics`: named plain arrays in an ``.npz``.

Everything an accumulator holds (model, gain, structure, the closed logs' pool and the
open log, its time-varying recursion included) as arrays that ``np.load`` reads with
``allow_pickle=False``, with a format name and a version checked on reading.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import numpy as np

from .._model import CovarianceStructure, LinearModel, NoiseStructure
from .._validation import readonly
from ..exceptions import FileFormatError
from ._design_tv import RecursionState
from ._statistics_parts import FILE_FORMAT, FILE_VERSION, _OpenLog, _Pool

if TYPE_CHECKING:  # the accumulator imports this module for save and load
    from ._statistics import CMStatistics

__all__ = ["arrays_of", "from_arrays", "where"]


def arrays_of(stats: CMStatistics) -> dict[str, np.ndarray]:
    """Everything of an accumulator as named plain arrays."""
    config, pool, log = stats._config, stats._pool, stats._log
    model = config.model
    out: dict[str, np.ndarray] = {
        "format": np.array(FILE_FORMAT),
        "version": np.array(FILE_VERSION),
        "dt": np.array(np.nan if model.dt is None else model.dt),
        "filter_gain": config.filter_gain,
        "n_lags": np.array(config.n_lags),
        "burn_in": np.array(config.burn_in),
        "rank_rtol": np.array(config.rank_rtol),
        "scale": np.array(np.nan if stats._scale is None else stats._scale),
    }
    out |= {name: getattr(model, name) for name in ("F", "H", "G", "B", "D")}
    for symbol, part in (("Q", config.resolved.Q), ("R", config.resolved.R)):
        out |= {
            f"{symbol}_basis": part.basis,
            f"{symbol}_offset": part.offset,
            f"{symbol}_names": np.array(part.names, dtype=str),
            f"{symbol}_kind": np.array(part.kind),
        }
    for name in _POOL_FIELDS:
        out[f"pool_{name}"] = np.asarray(getattr(pool, name))
    for name in _LOG_FIELDS:
        out[f"log_{name}"] = np.asarray(getattr(log, name))
    out |= {
        "log_recursion_steps": np.array(log.recursion.steps),
        "log_recursion_P": log.recursion.P,
        "log_recursion_Y": log.recursion.Y,
    }
    return out


_POOL_FIELDS = (
    "batch_sums",
    "batch_counts",
    "batch_first",
    "expected",
    "gap_free_pairs",
    "n_samples",
    "n_dropped",
    "n_logs",
    "n_gapped",
    "n_missing",
    "dead",
)
_LOG_FIELDS = (
    "x",
    "burn_in",
    "batch_length",
    "tail_e",
    "tail_w",
    "batch_sums",
    "batch_counts",
    "expected",
    "steps",
    "gapped",
    "n_missing",
    "low",
    "high",
    "seen",
)
_INTEGERS = {
    "n_samples",
    "n_dropped",
    "n_logs",
    "n_gapped",
    "n_missing",
    "burn_in",
    "batch_length",
    "steps",
}


def from_arrays(
    cls: type[CMStatistics], arrays: dict[str, np.ndarray], file: object
) -> CMStatistics:
    """The accumulator of :func:`arrays_of` (the file's format and version checked)."""
    place = where(file)
    if str(arrays.get("format", "")) != FILE_FORMAT:
        raise FileFormatError(
            f"{place} is not a CMStatistics file (no format entry {FILE_FORMAT!r}); write "
            "one with CMStatistics.save."
        )
    version = int(arrays.get("version", -1))
    if version != FILE_VERSION:
        raise FileFormatError(
            f"{place} holds CMStatistics of file version {version}, but this version of "
            f"filterpy_noisecov reads version {FILE_VERSION}; save the statistics again with "
            "the version that reads them, or accumulate them again."
        )
    try:
        return _rebuilt(cls, arrays)
    except KeyError as missing:
        raise FileFormatError(
            f"{place} lacks the entry {missing} of a CMStatistics file."
        ) from None


def where(file: object) -> str:
    """How messages name ``file``."""
    return repr(os.fspath(file)) if isinstance(file, (str, os.PathLike)) else "the file"


def _rebuilt(cls: type[CMStatistics], a: dict[str, np.ndarray]) -> CMStatistics:
    dt = float(a["dt"])
    model = LinearModel(
        a["F"],
        a["H"],
        G=a["G"],
        B=a["B"] if a["B"].shape[-1] else None,
        D=a["D"] if a["D"].shape[-1] else None,
        dt=None if np.isnan(dt) else dt,
    )
    parts = [
        CovarianceStructure(
            readonly(np.array(a[f"{s}_basis"], dtype=np.float64)),
            readonly(np.array(a[f"{s}_offset"], dtype=np.float64)),
            tuple(str(name) for name in a[f"{s}_names"]),
            str(a[f"{s}_kind"]),
        )
        for s in ("Q", "R")
    ]
    stats = cls(
        model,
        filter_gain=a["filter_gain"],
        n_lags=int(a["n_lags"]),
        burn_in=int(a["burn_in"]),
        structure=NoiseStructure(Q=parts[0], R=parts[1]),
        rank_rtol=float(a["rank_rtol"]),
    )
    scale = float(a["scale"])
    stats._scale = None if np.isnan(scale) else scale
    stats._pool = _Pool(**{name: _field(a[f"pool_{name}"], name) for name in _POOL_FIELDS})
    log = {name: _field(a[f"log_{name}"], name) for name in _LOG_FIELDS}
    recursion = RecursionState(
        int(a["log_recursion_steps"]),
        np.array(a["log_recursion_P"]),
        np.array(a["log_recursion_Y"]),
    )
    stats._log = _OpenLog(recursion=recursion, **log)
    return stats


def _field(value: np.ndarray, name: str) -> Any:
    if name in _INTEGERS:
        return int(value)
    if name == "gapped":
        return bool(value)
    return np.array(value)
