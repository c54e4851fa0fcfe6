"""Logs larger than memory for ``noisecov estimate``: ``.npy`` memory maps and Zarr, streamed.

The file is read a chunk of rows at a time into :class:`CMStatistics` (the filter's state
and the last lags carried across chunks), so memory stays at a few chunks whatever the
log's length, and the estimate equals in-memory CM with the same gain, lags and burn-in.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ._files import _check_dtype, _read_npy_header
from ._linalg import FloatArray
from ._model import LinearModel, NoiseStructure
from ._result import CMEstimate
from ._validation import check_count
from .estimators._design import default_burn_in
from .estimators._statistics import CMStatistics
from .exceptions import DataError, DimensionError, FileFormatError, ModelError

__all__ = ["DEFAULT_CHUNK_ROWS", "StreamedLog", "dask_log", "open_streamed_log", "streamed_cm"]

#: Rows read per chunk (2^18: 4 MiB per output column as float64).
DEFAULT_CHUNK_ROWS = 2**18


@dataclass(frozen=True, eq=False)
class StreamedLog:
    """A log on disk: its outputs ``z`` and known inputs ``u`` (array-likes that slice
    lazily: a memory map or Zarr arrays), time-first."""

    path: Path
    z: Any
    u: Any

    @property
    def n_samples(self) -> int:
        return int(self.z.shape[0])

    def chunks(self, rows: int) -> Iterator[tuple[int, int, FloatArray, FloatArray | None]]:
        """``(start, stop, z, u)`` for consecutive chunks of ``rows`` rows (float64 copies)."""
        for a in range(0, self.n_samples, rows):
            b = min(a + rows, self.n_samples)
            z = np.array(self.z[a:b], dtype=np.float64)
            u = None if self.u is None else np.array(self.u[a:b], dtype=np.float64)
            yield a, b, z.reshape(b - a, -1), None if u is None else u.reshape(b - a, -1)


def open_streamed_log(path: str | Path, model: LinearModel) -> StreamedLog:
    """Open a log for streaming, its shape and type checked before any data are read.

    Parameters
    ----------
    path : str or Path
        ``.npy``: the outputs, ``(n_samples, n_outputs)`` (or ``(n_samples,)`` for one
        output), memory-mapped. ``.zarr``: an array of the outputs, or a group with
        ``z`` (outputs) and ``u`` (known inputs, required exactly when the model has
        ``B``/``D``). A model with known inputs needs the Zarr group.
    model : LinearModel

    Returns
    -------
    StreamedLog
    """
    p = Path(path)
    if not p.exists():
        raise FileFormatError(f"the data file {p} does not exist.")
    if p.suffix.lower() == ".npy":
        z, u = _npy_map(p), None
    else:
        z, u = _zarr_arrays(p)
    _check_shape(z, f"{p}", model.n_outputs, "n_outputs")
    if model.n_inputs and u is None:
        raise ModelError(
            f"the model has known inputs (B or D) but {p} holds only outputs; write a Zarr "
            "group with arrays 'z' (outputs) and 'u' (inputs) to stream both."
        )
    if u is not None:
        _check_shape(u, f"{p}/u", model.n_inputs, "n_inputs")
        if u.shape[0] != z.shape[0]:
            raise DimensionError(
                f"{p}: 'u' has {u.shape[0]} samples but 'z' has {z.shape[0]}; every sample "
                "needs its inputs."
            )
    return StreamedLog(p, z, u if model.n_inputs else None)


def _npy_map(p: Path) -> Any:
    with p.open("rb") as handle:
        shape, fortran, dtype = _read_npy_header(handle, str(p))
    _check_dtype(dtype, str(p))
    if fortran and len(shape) == 2 and shape[1] > 1:
        raise FileFormatError(
            f"{p} is stored in Fortran (column-major) order, which streams one column at a "
            "time; save it C-ordered: numpy.save(path, numpy.ascontiguousarray(z))."
        )
    return np.load(p, mmap_mode="r", allow_pickle=False)


def _zarr_arrays(p: Path) -> tuple[Any, Any]:
    try:
        import zarr  # an optional extra
    except ImportError:
        raise ModelError(
            f"reading {p} needs zarr: pip install 'filterpy_noisecov[dask]'."
        ) from None
    try:
        store = zarr.open(str(p), mode="r")
    except Exception as exc:  # zarr's own errors differ between versions
        raise FileFormatError(f"{p} is not a Zarr store: {exc}") from None
    if hasattr(store, "shape"):
        return store, None
    if "z" not in store:
        raise FileFormatError(f"the Zarr group {p} has no array 'z' (the outputs).")
    return store["z"], store["u"] if "u" in store else None


def _check_shape(array: Any, where: str, channels: int, label: str) -> None:
    shape = tuple(array.shape)
    kind = getattr(array, "dtype", np.dtype(np.float64))
    if np.dtype(kind).kind not in "fiu":
        raise FileFormatError(f"{where} holds {kind} values; the log must be int or float.")
    if shape == (shape[0],) and channels == 1:
        return
    if len(shape) != 2 or shape[1] != channels:
        raise DimensionError(
            f"{where} has shape {shape}, but the model needs (n_samples, {channels}) "
            f"({label} = {channels}); a streamed file holds one log, time-first."
        )


def streamed_cm(
    model: LinearModel,
    log: StreamedLog,
    filter_gain: FloatArray,
    *,
    structure: NoiseStructure | None = None,
    n_lags: int | None = None,
    burn_in: int | None = None,
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
    progress: Callable[[int, int, str], None] | None = None,
) -> CMEstimate:
    """CM on a log streamed from disk, one pass with ``filter_gain``.

    The default burn-in is in-memory CM's for the log's length, so the result equals
    ``estimate_cm(model, z, filter_gain=filter_gain)`` on the whole log in memory.
    """
    burn = default_burn_in(model, filter_gain, log.n_samples) if burn_in is None else burn_in
    stats = CMStatistics(
        model, filter_gain=filter_gain, n_lags=n_lags, burn_in=burn, structure=structure
    )
    for a, b, z, u in log.chunks(chunk_rows):
        try:
            stats.update(z, u)
        except DataError as exc:
            raise DataError(f"{log.path} rows {a}..{b - 1}: {exc}") from None
        if progress is not None:
            progress(b, log.n_samples, "samples")
    est = stats.estimate()
    chunks = -(-log.n_samples // chunk_rows)
    note = f"streamed from {log.path.name} in {chunks} chunk(s) of {chunk_rows} rows"
    return replace(est, notes=(*est.notes, note))


class _MappedRows:
    """Rows of an ``.npy`` file, read on indexing (an array-like dask slices lazily:
    ``dask.array.from_array`` of a ``numpy.memmap`` itself copies the whole file into
    memory in current Dask)."""

    def __init__(self, path: Path) -> None:
        mapped = np.load(path, mmap_mode="r", allow_pickle=False)
        self.path, self.shape, self.dtype, self.ndim = path, mapped.shape, mapped.dtype, mapped.ndim

    def __getitem__(self, index: Any) -> np.ndarray:
        return np.array(np.load(self.path, mmap_mode="r", allow_pickle=False)[index])


def dask_log(path: str | Path, *, chunk_rows: int = 2**20) -> Any:
    """A ``dask.array`` of a log on disk, read a chunk of rows at a time.

    For logs larger than memory: give the result to :func:`~filterpy_noisecov.estimate`
    (CM runs on it in parallel, out of core) or to :meth:`CMStatistics.update`.

    Parameters
    ----------
    path : str or Path
        ``.npy`` (memory-mapped; its header checked as ``noisecov estimate`` checks it)
        or a Zarr array (``.zarr``; a group's ``z``), time-first.
    chunk_rows : int, default 2**20
        Samples per chunk of an ``.npy`` file (a Zarr array keeps its own chunks along
        time).

    Returns
    -------
    dask.array.Array

    Examples
    --------
    >>> import numpy as np, tempfile, os
    >>> from filterpy_noisecov import LinearModel, dask_log, estimate, simulate
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> path = os.path.join(tempfile.mkdtemp(), "log.npy")
    >>> np.save(path, simulate(model, 0.5, 1.0, 30_000, rng=2))
    >>> z = dask_log(path, chunk_rows=8192)
    >>> z.numblocks
    (4, 1)
    >>> round(float(estimate(model, z, filter_gain=[[0.2]]).Q[0, 0]), 1)
    0.5
    """
    da: Any = importlib.import_module("dask.array")

    rows = check_count(chunk_rows, "chunk_rows")
    p = Path(path)
    if not p.exists():
        raise FileFormatError(f"the data file {p} does not exist.")
    if p.suffix.lower() == ".npy":
        _npy_map(p)  # header, dtype and order checked before any data are read
        mapped = _MappedRows(p)
        chunks = (rows, *mapped.shape[1:])
        return da.from_array(
            mapped, chunks=chunks, asarray=False, meta=np.empty((0,) * mapped.ndim)
        )
    z, _ = _zarr_arrays(p)
    return da.from_zarr(z)
