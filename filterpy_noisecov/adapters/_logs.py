"""Reading a filter's log: measurement arrays, lists of columns and filterpy ``Saver``s,
and the prior state the log starts from (shared by the linear and nonlinear tuners)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .._linalg import FloatArray
from .._validation import as_float_array
from ..exceptions import DataError, DimensionError

__all__ = ["as_measurement_log", "filter_dims", "is_saver", "start_of_log"]


def filter_dims(kf: Any) -> tuple[int, int]:
    """``(dim_x, dim_z)`` of a filter, refusing anything but positive integers."""
    dims = []
    for name in ("dim_x", "dim_z"):
        value = getattr(kf, name, getattr(kf, f"_{name}", None))
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise DimensionError(
                f"kf.{name} is {value!r}; expected a positive integer (a filterpy KalmanFilter "
                "sets it on construction)."
            )
        dims.append(int(value))
    return dims[0], dims[1]


def as_measurement_log(
    zs: Any, dim: int, name: str = "zs", *, allow_missing: bool = True
) -> FloatArray:
    """``(N, dim)`` array from an array, a list of ``(dim, 1)`` columns or a filterpy ``Saver``.

    Missing measurements become NaN, whatever their form: a NaN row or entry, a
    masked entry, a ``None`` step of a list, a Saver step whose ``z`` is ``None``
    (filterpy's ``update(None)`` stores ``[[None], ...]``) or an entry ``None``
    of a column. Infinite values are refused. With ``allow_missing=False``
    (control inputs) any missing value is refused, naming the first step.
    """
    if is_saver(zs):
        zs = zs.z
        name = f"{name}.z"
    if isinstance(zs, np.ndarray) and zs.dtype != object:
        arr = as_float_array(zs, name, allow_missing=True)
    else:
        arr = _rows(zs, dim, name)
    given = arr.shape
    if arr.ndim == 3 and arr.shape[2] == 1 and arr.shape[1] == dim:
        arr = arr[:, :, 0]  # (N, dim, 1) columns, as filterpy stores them
    if arr.ndim == 1 and dim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise DimensionError(
            f"{name} has shape {given} but should be one log (n_samples, {dim}) (or a list of "
            f"({dim}, 1) columns); for a batch of logs call estimate(model, {name}, ...) with "
            "model = model_from_filter(kf).model: one estimate per run."
        )
    if arr.shape[0] == 0:
        raise DataError(f"{name} holds 0 steps; pass the log of at least one step.")
    infinite = np.isinf(arr)
    if infinite.any():
        k = int(np.nonzero(infinite.any(axis=1))[0][0])
        raise DataError(
            f"{name} has {int(infinite.sum())} infinite value(s) (first at step {k}); values "
            "must be finite: mark a missing measurement as NaN or None, not as infinity."
        )
    missing = np.isnan(arr)
    if not allow_missing and missing.any():
        k = int(np.nonzero(missing.any(axis=1))[0][0])
        raise DataError(
            f"{name} is missing {int(missing.sum())} value(s) (first at step {k}); control "
            f"inputs cannot be missing (only measurements can): give every step's input, e.g. "
            f"the commanded value, or tune on a stretch where they are known ({name}[:{k}])."
        )
    return arr


def _rows(items: Any, dim: int, name: str) -> FloatArray:
    """A list of measurements (columns, rows, scalars; None for a missing step) as an
    ``(N, dim)`` float array, NaN where a step or an entry is missing."""
    if isinstance(items, (str, bytes, dict)) or not hasattr(items, "__iter__"):
        return as_float_array(items, name, allow_missing=True)
    rows = []
    for k, item in enumerate(items):
        if item is None:
            rows.append(np.full(dim, np.nan))
            continue
        row = as_float_array(item, f"{name}[{k}]", allow_missing=True).reshape(-1)
        if row.size != dim:
            raise DimensionError(
                f"{name}[{k}] has {row.size} value(s) (shape {np.shape(item)}) but each "
                f"measurement needs {dim} (a ({dim}, 1) column, a row of {dim}, or None for a "
                "missing step); a step where only some sensors reported is a full vector with "
                "NaN for the others (a Saver of a filter updated with a smaller H and R records "
                "only the reported part: pass your sensors' log as an (N, "
                f"{dim}) array with NaN instead)."
            )
        rows.append(row)
    if not rows:
        return np.zeros((0, dim))
    return np.array(rows, dtype=np.float64)


def start_of_log(kf: Any, zs: Any) -> tuple[FloatArray, FloatArray]:
    """Prior ``x[0|-1]``, ``P[0|-1]`` of the log's first measurement.

    A filterpy ``Saver`` is filled by running the filter, which leaves ``kf.x``
    at the *last* state; the start of the log is the Saver's first prior. When
    the first measurement is missing, the filter's saved ``x[0]``, ``P[0]`` are
    that prior (``update(None)`` leaves the prior as it is), and they are also
    right for a record saved before any ``predict`` (``Saver(kf, save_current=True)``,
    whose ``x_prior[0]`` is whatever the filter held then, not its start).
    """
    dim_x = filter_dims(kf)[0]
    if not is_saver(zs):
        x0 = as_float_array(getattr(kf, "x", np.zeros(dim_x)), "kf.x").reshape(-1)
        P0 = as_float_array(getattr(kf, "P", np.eye(dim_x)), "kf.P")
        if x0.shape != (dim_x,) or P0.shape != (dim_x, dim_x):
            raise DimensionError(
                f"kf.x has {x0.size} entries and kf.P shape {P0.shape}, but the filter has "
                f"dim_x = {dim_x}: expected ({dim_x}, 1) and ({dim_x}, {dim_x})."
            )
        return x0, P0
    first, x_name, P_name = _first_prior(zs)
    if first is None:
        raise DataError(
            "zs is a Saver without the filter's priors (x_prior): a Saver filled by running the "
            "filter leaves kf.x at the final state, so the start of the log is unknown; save "
            "with Saver(kf) around the filter that produced the log, or pass the measurements "
            "(np.array(saver.z)) with a filter whose x and P are the prior of the first one."
        )
    if first[0] is None:
        raise DataError(
            f"zs.{x_name}[0] is None: the Saver has no prior for its first step; save with "
            "Saver(kf) around the filter's predict/update loop (its priors are what the "
            "log starts from)."
        )
    x0 = as_float_array(first[0], f"zs.{x_name}[0]").reshape(-1)
    if x0.shape != (dim_x,):
        raise DimensionError(f"zs.{x_name}[0] has {x0.size} entries but the filter has {dim_x}.")
    if first[1] is not None:
        P0 = as_float_array(first[1], f"zs.{P_name}[0]")
    else:
        P0 = as_float_array(kf.P, "kf.P")
    return x0, P0


def _first_prior(saver: Any) -> tuple[tuple[Any, Any] | None, str, str]:
    """The Saver's record of the first prior (``x``, ``P`` or None) and the names it has."""
    x_prior, P_prior = getattr(saver, "x_prior", None), getattr(saver, "P_prior", None)
    xs, Ps = getattr(saver, "x", None), getattr(saver, "P", None)
    z = getattr(saver, "z", None)
    first_missing = z is not None and len(z) > 0 and _missing_step(z[0])
    if first_missing and xs is not None and len(xs) > 0:  # the prior, kept by update(None)
        return (xs[0], Ps[0] if Ps is not None and len(Ps) > 0 else None), "x", "P"
    if x_prior is None or len(x_prior) == 0:  # a list, or an array after saver.to_array()
        return None, "x_prior", "P_prior"
    P = P_prior[0] if P_prior is not None and len(P_prior) > 0 else None
    return (x_prior[0], P), "x_prior", "P_prior"


def _missing_step(z: Any) -> bool:
    """A step whose measurement is missing entirely (None, or only None/NaN entries)."""
    if z is None:
        return True
    try:
        values = np.array(z, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return bool(values.size) and bool(np.isnan(values).all())


def is_saver(zs: Any) -> bool:
    """A filterpy ``Saver`` (or anything with its ``z`` record), not an array."""
    return hasattr(zs, "z") and not isinstance(zs, np.ndarray)
