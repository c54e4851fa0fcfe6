"""Argument checking done once, at the public boundary.

Each helper returns a fresh float64 array (never a view of the caller's data)
and raises an error whose message names the argument, the expected and the
received value, and how to fix it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ._linalg import FloatArray
from .exceptions import CovarianceError, DataError, DimensionError

__all__ = [
    "DATA_RANGE",
    "SYMMETRY_RTOL",
    "FloatArray",
    "as_covariance",
    "as_float_array",
    "as_matrix",
    "as_time_series",
    "batch_size",
    "check_count",
    "check_finite",
    "check_informative",
    "data_scale",
    "readonly",
    "root_mean_square",
    "short_repr",
]


#: Relative tolerance used to decide that a matrix is symmetric.
SYMMETRY_RTOL = 1e-9


def as_float_array(
    value: ArrayLike, name: str, *, copy: bool = True, allow_missing: bool = False
) -> FloatArray:
    """Copy ``value`` into a float64 array, refusing anything that is not real numbers.

    With ``copy=False`` a float64 ndarray comes back as a read-only view (no copy
    of a long log; the read-only flag guarantees the caller's data cannot be
    written through it); anything else is converted into a new array.

    Refused with a message naming ``name``: None, text, mappings, ragged
    nesting, booleans, complex numbers (never silently made real), objects such
    as None inside a list, and numpy masked arrays with masked entries (also as
    the items of a list; an unmasked masked array is used as is).
    With ``allow_missing``, masked entries and None become NaN (missing) instead,
    and so does a whole step of a list that is None (or a scalar NaN) among
    steps that are vectors or ``(p, 1)`` columns: a log ``[z0, None, z2]``
    becomes ``[z0, NaN, z2]``. A missing value is never replaced by a number.
    """
    if value is None:
        raise DimensionError(f"{name} is None; expected a numeric array.")
    if isinstance(value, (str, bytes, dict, set, frozenset)):
        raise DimensionError(
            f"{name} is a {type(value).__name__} ({short_repr(value)}); expected a numeric array "
            "(numbers, or nested lists of numbers)."
        )
    if isinstance(value, np.ma.MaskedArray):
        value = _unmasked(value, name, allow_missing)
    elif isinstance(value, (list, tuple)):
        value = _steps_filled(value, name, allow_missing)
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise DimensionError(
            f"{name} could not be read as an array ({exc}); pass a numeric array with the same "
            "length in every row."
        ) from exc
    _refuse_non_real(raw, name)
    kind = raw.dtype.kind
    if not copy and type(raw) is np.ndarray and raw.dtype == np.float64:
        view = raw.view()
        view.flags.writeable = False
        return np.asarray(view)
    try:
        array = np.array(raw, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise DimensionError(
            f"{name} could not be converted to a float array ({exc}); pass a numeric array "
            "(numbers only; mark a missing value as NaN)."
        ) from exc
    if kind == "O" and not allow_missing and np.any(np.isnan(array)) and _holds_none(raw):
        raise DataError(
            f"{name} contains None (a missing value); missing samples are not supported yet "
            "here: estimate with method='mle', which takes them, or on a gap-free stretch of "
            "the log."
        )
    return array


def _steps_filled(items: list[object] | tuple[object, ...], name: str, allow_missing: bool) -> Any:
    """A list of steps with its masked items read (masks kept, never their hidden data) and,
    with ``allow_missing``, each missing step (None, or a scalar NaN among vector steps) as
    NaN shaped like the other steps."""
    masked = [k for k, item in enumerate(items) if isinstance(item, np.ma.MaskedArray)]
    missing = [k for k, item in enumerate(items) if item is None]
    if not masked and not missing:
        return items
    if missing and not allow_missing and len(missing) < len(items):
        raise DataError(
            f"{name}[{missing[0]}] is None (a missing step; {len(missing)} in all); missing "
            "samples are not supported yet here: for measurements, estimate with method='mle', "
            f"which takes them, or on a gap-free stretch of the log, e.g. {name}[:{missing[0]}]."
        )
    out: list[Any] = list(items)
    for k in masked:
        out[k] = _unmasked(out[k], f"{name}[{k}]", allow_missing)
    shapes = set()
    for item in out:
        if item is not None and not _is_scalar_nan(item):
            try:
                shapes.add(np.shape(item))
            except ValueError:  # a ragged step: np.asarray names the problem below
                return out
    if len(shapes) != 1 or () in shapes:
        return out  # all missing, ragged, or scalar steps (numpy turns None into NaN itself)
    filler = np.full(shapes.pop(), np.nan)
    if allow_missing:
        missing = [k for k, item in enumerate(out) if item is None or _is_scalar_nan(item)]
    for k in missing:
        out[k] = filler
    return out


def _is_scalar_nan(item: object) -> bool:
    return isinstance(item, (float, np.floating)) and bool(np.isnan(item))


def _unmasked(value: np.ma.MaskedArray, name: str, allow_missing: bool) -> np.ndarray:
    """The data of a masked array: masked entries as NaN (missing) or refused."""
    mask = np.ma.getmaskarray(value)
    if allow_missing and np.any(mask):
        return np.asarray(np.ma.filled(np.ma.asarray(value, dtype=np.float64), np.nan))
    if np.any(mask):
        first = tuple(int(i) for i in np.argwhere(mask)[0])
        raise DataError(
            f"{name} is a masked array with {int(mask.sum())} masked entries (first at index "
            f"{first}); masked (missing) samples are not supported yet here: estimate with "
            "method='mle', which takes them, or on an unmasked stretch of the log."
        )
    return np.asarray(np.ma.getdata(value))


def _refuse_non_real(raw: np.ndarray, name: str) -> None:
    """Complex, boolean, text and date arrays are not measurements."""
    kind = raw.dtype.kind
    if kind == "c":
        raise DataError(
            f"{name} holds complex numbers ({raw.dtype}); expected real numbers: take the real "
            "part yourself if that is what you mean."
        )
    if kind == "b":
        raise DimensionError(f"{name} is a boolean array; expected real numbers.")
    if kind in "USMm":
        raise DimensionError(f"{name} holds {raw.dtype} values; expected real numbers.")


def _holds_none(raw: np.ndarray) -> bool:
    return any(item is None for item in raw.ravel())


def short_repr(value: object, limit: int = 40) -> str:
    """``repr(value)``, cut to ``limit`` characters so a hostile input cannot flood a message."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _shape_text(shape: Sequence[int | None]) -> str:
    inner = ", ".join("any" if s is None else str(s) for s in shape)
    return f"({inner},)" if len(shape) == 1 else f"({inner})"


def as_matrix(
    value: ArrayLike,
    name: str,
    shape: tuple[int | None, int | None],
    *,
    allow_scalar: bool = False,
) -> FloatArray:
    """Return ``value`` as a finite 2-D float array of the given shape.

    ``None`` entries of ``shape`` accept any size. A scalar is accepted only
    when ``allow_scalar`` is true and the expected shape is ``(1, 1)``.
    """
    array = as_float_array(value, name)
    if array.ndim == 0 and allow_scalar and shape in ((1, 1), (None, None)):
        array = array.reshape(1, 1)
    if array.ndim != 2:
        raise DimensionError(
            f"{name} has {array.ndim} dimension(s) (shape {array.shape}) but should be a "
            f"2-D array of shape {_shape_text(shape)}."
        )
    for axis, want in enumerate(shape):
        if want is not None and array.shape[axis] != want:
            raise DimensionError(
                f"{name} has shape {array.shape} but should be {_shape_text(shape)}."
            )
    check_finite(array, name)
    return array


def check_finite(array: FloatArray, name: str) -> None:
    """Raise :class:`DataError` if ``array`` holds NaN or infinite values."""
    if not np.all(np.isfinite(array)):
        bad = int(np.count_nonzero(~np.isfinite(array)))
        raise DataError(
            f"{name} contains {bad} NaN or infinite value(s); all entries must be finite."
        )


def as_covariance(
    value: ArrayLike,
    name: str,
    size: int,
    *,
    positive_definite: bool = False,
) -> FloatArray:
    """Return a symmetric PSD (or PD) ``(size, size)`` matrix, symmetrised.

    A scalar is accepted when ``size == 1``. Asymmetry beyond
    :data:`SYMMETRY_RTOL` relative to the largest entry is an error, as is a
    negative (or, with ``positive_definite``, non-positive) eigenvalue.
    """
    matrix = as_matrix(value, name, (size, size), allow_scalar=size == 1)
    scale = float(np.max(np.abs(matrix))) if matrix.size else 0.0
    asym = float(np.max(np.abs(matrix - matrix.T))) if matrix.size else 0.0
    if asym > SYMMETRY_RTOL * max(scale, np.finfo(float).tiny):
        raise CovarianceError(
            f"{name} is not symmetric: max |{name} - {name}.T| = {asym:.3g} "
            f"(largest entry {scale:.3g}); pass a symmetric matrix, e.g. ({name} + {name}.T) / 2."
        )
    matrix = 0.5 * (matrix + matrix.T)
    min_eig = float(np.linalg.eigvalsh(matrix)[0]) if size else 0.0
    tol = 1e-12 * max(scale, np.finfo(float).tiny)
    if positive_definite and min_eig <= tol:
        raise CovarianceError(
            f"{name} must be positive definite but its smallest eigenvalue is {min_eig:.3g}; "
            "pass a positive definite matrix (measurement noise cannot be exactly zero here)."
        )
    if min_eig < -tol:
        raise CovarianceError(
            f"{name} must be positive semidefinite but its smallest eigenvalue is {min_eig:.3g}; "
            "pass a covariance matrix."
        )
    return np.asarray(matrix, dtype=np.float64)


def as_time_series(
    value: ArrayLike,
    name: str,
    n_channels: int,
    *,
    channel_name: str,
    allow_missing: bool = False,
    check_values: bool = True,
) -> FloatArray:
    """Return measurements/inputs as ``(n_samples, c)`` or ``(n_runs, n_samples, c)``.

    A 1-D array is accepted as ``(n_samples, 1)`` only when ``n_channels == 1``.
    Non-finite values are refused (the caller cannot use missing samples),
    except with ``allow_missing``: then NaN, None and masked entries (and None
    steps of a list of columns) are missing samples, NaN in the result, and
    only infinities are refused. Inputs (``channel_name="n_inputs"``) are
    never missing.
    A float64 array is not copied: the result is a read-only view of it.
    ``check_values=False`` leaves the values unchecked, for a caller that checks them in
    a pass over the data it makes anyway.
    """
    array = as_float_array(value, name, copy=False, allow_missing=allow_missing)
    if array.ndim == 1 and n_channels == 1:
        array = array[:, None]
    if _is_column_log(value, array.shape, n_channels):
        array = array[:, :, 0]  # a filterpy-style log: a list of (p, 1) columns
    if array.ndim not in (2, 3) or array.shape[-1] != n_channels:
        raise DimensionError(
            f"{name} has shape {array.shape} but should be (n_samples, {n_channels}) or "
            f"(n_runs, n_samples, {n_channels}) with {n_channels} = {channel_name}; "
            "data are time-first (transpose a (signals, time) array)."
        )
    if array.ndim == 3 and array.shape[0] == 0:
        raise DataError(f"{name} holds a batch of 0 runs; pass at least one log.")
    if array.shape[-2] == 0:
        raise DataError(f"{name} holds 0 samples; pass a log.")
    if not check_values:  # the caller checks the values in a pass it makes anyway
        return array
    if allow_missing:
        if any(np.isinf(b).any() for b in _time_blocks(array.reshape(-1, *array.shape[-2:]))):
            raise _non_finite_error(array, name, channel_name)
        return array
    if not all(np.isfinite(b).all() for b in _time_blocks(array.reshape(-1, *array.shape[-2:]))):
        raise _non_finite_error(array, name, channel_name)
    return array


def _non_finite_error(array: FloatArray, name: str, channel_name: str) -> DataError:
    """The refusal of NaN (missing) or infinite samples where they cannot be used."""
    n_inf = int(np.count_nonzero(np.isinf(array)))
    n_nan = int(np.count_nonzero(np.isnan(array)))
    bad = np.isinf(array) if n_inf else np.isnan(array)
    first = int(np.nonzero(np.any(bad, axis=-1).reshape(-1, array.shape[-2]))[1].min())
    if n_inf:
        also = f" (and {n_nan} NaN)" if n_nan else ""
        return DataError(
            f"{name} contains {n_inf} infinite value(s){also} (first at sample {first}); "
            "samples must be finite: mark a missing sample as NaN (or None, or masked), not "
            "as infinity."
        )
    if channel_name == "n_inputs":
        return DataError(
            f"{name} contains {n_nan} NaN or missing value(s) (first at sample {first}); known "
            "inputs cannot be missing (only measurements can): fill them in, e.g. with the "
            "commanded value, or estimate on a stretch where they are known."
        )
    return DataError(
        f"{name} contains {n_nan} NaN value(s) (missing samples; first at sample {first}); "
        "missing samples are not supported yet here: estimate with method='mle', which takes "
        "them, or on a gap-free stretch of the log."
    )


def _is_column_log(value: object, shape: tuple[int, ...], n_channels: int) -> bool:
    """``(N, p, 1)``: a list of ``(p, 1)`` columns, not a batch (ambiguous for p = 1 arrays)."""
    columns = n_channels > 1 or isinstance(value, (list, tuple))
    return len(shape) == 3 and tuple(shape[-2:]) == (n_channels, 1) and columns


def batch_size(value: ArrayLike, n_channels: int) -> int | None:
    """How many runs :func:`as_time_series` reads from ``value`` (None: one log), no copy
    (except for a list with missing steps, which is read once to find its shape)."""
    try:
        shape = np.shape(value)
    except ValueError:  # e.g. a list of (p, 1) columns with None steps
        shape = as_float_array(value, "measurements", allow_missing=True).shape
    if len(shape) != 3 or _is_column_log(value, shape, n_channels):
        return None
    return int(shape[0])


#: Samples per block when a whole-log check would otherwise make (N, p) temporaries.
TIME_BLOCK = 2**16


def _time_blocks(lead: FloatArray) -> list[FloatArray]:
    """Views of ``(runs, N, p)`` data in blocks of :data:`TIME_BLOCK` samples."""
    return [lead[:, k : k + TIME_BLOCK] for k in range(0, lead.shape[1], TIME_BLOCK)]


def check_informative(z: FloatArray, name: str, *, finite: bool = False) -> None:
    """Refuse a measurement channel that never changes within a log (a dead sensor).

    A constant channel carries no noise to estimate: its estimate would be
    zero noise, and a filter built on it would trust a dead sensor fully.
    Missing samples (NaN) are left out: a channel constant over its observed
    samples is refused, and so is one that is never observed. ``finite=True``
    says the caller knows every value is finite (a finite RMS), which skips the
    search for missing samples.
    """
    lead = z.reshape(-1, z.shape[-2], z.shape[-1])
    if lead.shape[1] < 2:
        return  # one sample: too short, which the estimators say in their own terms
    if not finite and any(np.isnan(b).any() for b in _time_blocks(lead)):
        _check_informative_with_gaps(lead, name, z.ndim == 3)
        return
    constant = lead[:, 1] == lead[:, 0]  # (runs, channels); a working sensor differs at once
    suspects = _time_blocks(lead) if constant.any() else []  # the rest only if needed
    for block in suspects:
        constant &= np.all(block == lead[:, :1], axis=1)
        if not constant.any():
            break
    if np.any(constant):
        run, channel = (int(i) for i in np.argwhere(constant)[0])
        where = f" in run {run}" if z.ndim == 3 else ""
        raise DataError(
            f"output {channel} of {name} is constant ({lead[run, 0, channel]:g}) over all "
            f"{z.shape[-2]} samples{where}: a dead or saturated sensor carries no noise to "
            "estimate; drop that output (its row of H) or use a log where it works."
        )


def _check_informative_with_gaps(lead: FloatArray, name: str, batched: bool) -> None:
    """:func:`check_informative` over the observed samples of ``(runs, N, p)`` data."""
    shape = (lead.shape[0], lead.shape[2])
    low, high = np.full(shape, np.inf), np.full(shape, -np.inf)
    seen = np.zeros(shape, dtype=np.int64)
    for block in _time_blocks(lead):
        observed = ~np.isnan(block)
        seen += observed.sum(axis=1)
        low = np.minimum(low, np.where(observed, block, np.inf).min(axis=1))
        high = np.maximum(high, np.where(observed, block, -np.inf).max(axis=1))
    for bad, problem in (
        (seen == 0, "has no observed sample (all {n} are missing)"),
        (
            (seen >= 2) & (low == high),
            "is constant ({value:g}) over all its {seen} observed samples",
        ),
    ):
        if bad.any():
            run, channel = (int(i) for i in np.argwhere(bad)[0])
            where = f" in run {run}" if batched else ""
            text = problem.format(n=lead.shape[1], value=low[run, channel], seen=seen[run, channel])
            raise DataError(
                f"output {channel} of {name} {text}{where}: a dead, saturated or missing sensor "
                "carries no noise to estimate; drop that output (its row of H) or use a log "
                "where it works."
            )


#: Data whose RMS lies inside [1 / DATA_RANGE, DATA_RANGE] are used as they are.
DATA_RANGE = 2.0**160
#: Outside [MIN_RMS, MAX_RMS] the covariances of the data (its square) leave float64.
MIN_RMS, MAX_RMS = 1e-150, 1e150


def root_mean_square(z: FloatArray) -> float:
    """RMS of every entry: one pass when the squares stay inside float64, else scaled by the
    largest entry, in time blocks (no ``(N, p)`` temporary for a long log). Non-finite data
    give a non-finite value."""
    if z.size == 0:
        return 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        squares = _sum_of_squares(z)
    if np.isfinite(squares) and squares > 1e-200:  # no overflow, and underflow cannot matter
        return float(np.sqrt(squares / z.size))
    lead = z.reshape(-1, z.shape[-2], z.shape[-1])
    blocks = _time_blocks(lead)
    with np.errstate(over="ignore", invalid="ignore"):
        top = max(max(abs(float(b.max())), abs(float(b.min()))) for b in blocks)
        if top == 0.0 or not np.isfinite(top):
            return float(top)
        unit = 1.0 if 1e-100 < top < 1e100 else top  # squares stay inside float64
        # One block at a time (b / 1.0 would copy the whole log at once if not lazy).
        squares = sum(
            float(np.einsum("rnp,rnp->", b, b)) if unit == 1.0 else float(np.sum((b / unit) ** 2))
            for b in blocks
        )
    return unit * float(np.sqrt(squares / z.size))


def _sum_of_squares(z: FloatArray) -> float:
    """``sum(z**2)`` in one pass with no temporary: the BLAS dot product of a contiguous
    array's flat view (several times einsum's speed), einsum's loop otherwise (``vdot``
    would copy a strided array)."""
    if z.flags.c_contiguous:
        flat = z.reshape(-1)
        return float(np.dot(flat, flat))
    axes = "abcdefghijklmnop"[: z.ndim]
    return float(np.einsum(f"{axes},{axes}->", z, z))


def data_scale(z: FloatArray, rms: float | None = None) -> float:
    """A power of two near the RMS of ``z`` when squares of the data would leave float64.

    The estimators divide the data by it and multiply the covariances back by
    its square: exact in floating point (a power of two), so results do not
    change, and autocovariances of data near 1e154 or 1e-154 no longer
    overflow or underflow. 1.0 for data in the normal range.
    """
    rms = root_mean_square(z) if rms is None else rms
    if rms == 0.0:
        return 1.0
    if 1.0 / DATA_RANGE <= rms <= DATA_RANGE:
        return 1.0
    if not MIN_RMS <= rms <= MAX_RMS:
        raise DataError(
            f"the data's RMS is {rms:.3g}: covariances in these units (its square, {rms:.1g}^2) "
            "are beyond float64; rescale the data (e.g. multiply by a power of ten) and the "
            "estimates back by its square."
        )
    return float(2.0 ** np.round(np.log2(rms)))


def check_count(value: object, name: str, *, minimum: int = 1, hint: str = "") -> int:
    """Validate an integer count ``>= minimum`` (bools are refused) and return it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < minimum:
        kind = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        if minimum == 0:
            kind = "a non-negative integer"
        raise DimensionError(f"{name} must be {kind}{hint}, got {value!r}.")
    return int(value)


def readonly(array: FloatArray) -> FloatArray:
    """Mark ``array`` read-only and return it (used for frozen outputs)."""
    array.flags.writeable = False
    return array
