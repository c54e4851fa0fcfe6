"""Reading model and data files for the command line, trusting nothing they declare.

Model files (JSON or NPZ) and data files (CSV, NPY or NPZ) may come from anywhere,
so the readers

* never unpickle (object arrays are refused);
* read and check an NPY header (dtype, shape, declared size against
  :data:`MAX_DATA_BYTES`, bytes actually present) before reading any data, check
  an NPZ member's uncompressed size before decompressing it, and never read NPZ
  members they do not need;
* limit JSON model files to :data:`MAX_JSON_BYTES` and check every value to be a
  rectangular numeric matrix, level by level (no recursion, at most 3 levels);
* stream CSV files line by line, with one fixed number of columns;
* accept only real numbers (int or float arrays): complex, boolean, text,
  structured and date arrays are refused; infinite values are refused
  everywhere, NaN is refused in models and in known inputs but passed on
  unchanged in measurements, as is an empty CSV output field (a missing
  sample: the estimators decide whether they take gaps).

Every problem raises one :class:`FileFormatError` whose one-line message names the
file, the key or position, what was expected and what was found, and the fix.
"""

from __future__ import annotations

import json
import math
import re
import zipfile
import zlib
from array import array
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.lib import format as npy_format

from ._linalg import FloatArray
from ._model import LinearModel
from ._validation import short_repr
from .exceptions import FileFormatError, NoiseCovError

__all__ = [
    "MAX_DATA_BYTES",
    "MAX_JSON_BYTES",
    "MODEL_KEYS",
    "FileFormatError",
    "read_data",
    "read_model",
]

#: Largest array a data file (or an NPZ model file) may hold, counted as the
#: float64 array the reader builds (8 bytes a value): 2 GiB, about 268 million
#: values. A 1 KiB NPY header can declare terabytes and a zip member can inflate
#: a thousandfold, so declared sizes are checked against this before reading;
#: it is also the cap on a CSV file's size. Raise it for bigger trusted logs.
MAX_DATA_BYTES = 2 * 1024**3

#: Largest JSON model file, in bytes. Parsed JSON costs up to ~16 bytes of Python
#: objects per byte of text ("1," becomes a 24-byte float and an 8-byte list slot),
#: so 64 MiB bounds parsing near 1 GiB; real models are a few KiB (large
#: time-varying matrices belong in an NPZ model file).
MAX_JSON_BYTES = 64 * 1024**2

MODEL_KEYS = ("F", "H", "G", "B", "D", "Q0", "R0", "filter_gain", "dt")

# Most dimensions of each model matrix: F, H, G, B, D may carry a time axis.
_MATRIX_NDIM = {"F": 3, "H": 3, "G": 3, "B": 3, "D": 3, "Q0": 2, "R0": 2, "filter_gain": 2}
_MATRIX_HINT = (
    "a model matrix is a number, a list of rows, or (F, H, G, B and D only) a list of "
    "matrices, one per time step"
)
_START_KEYS = ("Q0", "R0", "filter_gain")
_NPY_HEADER_READERS = {
    (1, 0): npy_format.read_array_header_1_0,
    (2, 0): npy_format.read_array_header_2_0,
}
# The zip methods numpy.savez (stored) and numpy.savez_compressed (deflated) write.
_ZIP_METHODS = (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)
_READ_CHUNK = 1 << 24  # bytes per read() while filling an array's buffer
# A CSV field that starts like a number (sign, point, digit) is never a header name.
_NUMBER_START = re.compile(r"[+-]?\.?\d")


# --- model files ---------------------------------------------------------------------------


def read_model(path: str | Path) -> tuple[LinearModel, dict[str, FloatArray]]:
    """Read a model file (JSON or NPZ) for ``noisecov estimate``.

    Parameters
    ----------
    path : str or Path
        ``.json``: one object whose values are numbers or nested lists of numbers;
        ``.npz``: one int or float array per key. Keys: ``F`` and ``H``
        (required), ``G``, ``B``, ``D`` (optional, see :class:`LinearModel`),
        ``dt`` (a number, or JSON null), and either the starting guesses ``Q0``
        and ``R0`` or a ``filter_gain`` (they are alternatives). Every entry must
        be finite; ``F``, ``H``, ``G``, ``B``, ``D`` are at most 3-D (a leading
        time axis), ``Q0``, ``R0``, ``filter_gain`` at most 2-D. A JSON file is
        at most :data:`MAX_JSON_BYTES`, an NPZ array at most
        :data:`MAX_DATA_BYTES`, and a JSON key may not appear twice.

    Returns
    -------
    model : LinearModel
        The model.
    extras : dict of str to ndarray
        Those of ``Q0``, ``R0`` and ``filter_gain`` the file gives, as float64.

    Raises
    ------
    FileFormatError
        With a one-line message naming the key or the entry at fault.

    Examples
    --------
    >>> import json, tempfile
    >>> from pathlib import Path
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = Path(tmp) / "model.json"
    ...     _ = path.write_text(json.dumps({"F": [[0.9]], "H": [[1.0]], "Q0": [[1.0]]}))
    ...     model, extras = read_model(path)
    >>> model.n_states, sorted(extras)
    (1, ['Q0'])
    """
    p = _existing_file(path, "model")
    suffix = p.suffix.lower()
    if suffix not in (".json", ".npz"):
        raise FileFormatError(f"model file {p} must end in .json or .npz.")
    size = _file_size(p, "model")
    dt: float | None
    if suffix == ".json":
        raw = _read_json_object(p, size)
        _check_model_keys(p, list(raw))
        arrays = {key: _json_matrix(value, key, p) for key, value in raw.items() if key != "dt"}
        dt = _json_dt(raw.get("dt"), p)
    else:
        arrays = _read_npz(p, lambda names: _check_model_keys(p, names))
        dt = _npz_dt(arrays.pop("dt"), p) if "dt" in arrays else None
    for key, value in arrays.items():
        _check_model_array(value, key, p)
    model = _linear_model(p, arrays, dt)
    return model, {key: arrays[key] for key in _START_KEYS if key in arrays}


def _check_model_keys(p: Path, names: list[str]) -> list[str]:
    """Refuse unknown keys, a missing F or H, and a filter gain given with Q0 or R0."""
    unknown = sorted(set(names) - set(MODEL_KEYS))
    if unknown:
        raise FileFormatError(
            f"{p}: unknown key(s) {short_repr(unknown, 200)}; allowed: {list(MODEL_KEYS)}."
        )
    if "F" not in names or "H" not in names:
        raise FileFormatError(f"{p} must define F and H.")
    for guess in ("Q0", "R0"):
        if "filter_gain" in names and guess in names:
            raise FileFormatError(
                f"{p}: filter_gain and {guess} are alternatives, give only one: a filter gain "
                "fixes the innovation filter (one correlation-method pass with that gain), "
                "while Q0 and R0 are starting guesses from which the steady-state gain is "
                "computed."
            )
    return names


def _read_json_object(p: Path, size: int) -> dict[str, Any]:
    """The top-level JSON object of a model file (duplicate keys refused)."""
    if size > MAX_JSON_BYTES:
        raise FileFormatError(
            f"{p} is {_size_text(size)}, over the limit of {_size_text(MAX_JSON_BYTES)} for a "
            "JSON model (MAX_JSON_BYTES in filterpy_noisecov._files); save large, e.g. "
            "time-varying, matrices in an NPZ model file instead."
        )
    text = _read_text(p, "JSON")
    try:
        # Integers are parsed as floats: a 400-digit integer becomes inf (refused later
        # with its position) rather than a Python int that numpy cannot convert.
        raw = json.loads(text, parse_int=float, object_pairs_hook=_unique_keys)
    except _DuplicateKeyError as exc:
        raise FileFormatError(
            f"{p}: key {short_repr(exc.key)} appears twice in one JSON object (JSON readers "
            "silently keep the last); keep only one."
        ) from exc
    except RecursionError as exc:
        raise FileFormatError(
            f"cannot read {p} as JSON: it is nested too deeply for the parser; a model matrix "
            "needs at most 3 levels of lists."
        ) from exc
    except ValueError as exc:
        raise FileFormatError(
            f"cannot read {p} as JSON: {_first_line(exc)}; a model file is one JSON object, "
            'e.g. {"F": [[0.9]], "H": [[1.0]]}.'
        ) from exc
    if not isinstance(raw, dict):
        raise FileFormatError(
            f"{p} must hold a JSON object with keys F, H, ..., not {_describe(raw)}."
        )
    return raw


class _DuplicateKeyError(ValueError):
    """A JSON object gives the same key twice."""

    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``object_pairs_hook`` for :func:`json.loads` that refuses a repeated key."""
    result: dict[str, Any] = {}
    for key, value in pairs:
        if key in result:
            raise _DuplicateKeyError(key)
        result[key] = value
    return result


def _json_matrix(value: object, key: str, p: Path) -> FloatArray:
    """A JSON value as a float64 array: a number or rectangular nested lists of numbers.

    The nesting is walked one level at a time (no recursion) and at most
    ``_MATRIX_NDIM[key]`` levels deep, so a hostile file costs no more than its size.
    """
    max_ndim = _MATRIX_NDIM[key]
    level: list[Any] = [value]
    shape: list[int] = []
    while not all(isinstance(item, float) for item in level):  # parse_int=float: no ints
        if not all(isinstance(item, list) for item in level):
            raise _bad_json_entry(level, shape, key, p)
        if len(shape) == max_ndim:
            raise FileFormatError(
                f"{p}: {key} has more than {max_ndim} levels of nested lists; {_MATRIX_HINT}."
            )
        shape.append(_common_length(level, shape, key, p))
        level = [item for row in level for item in row]
    return np.array(level, dtype=np.float64).reshape(shape)


def _common_length(rows: list[list[Any]], shape: list[int], key: str, p: Path) -> int:
    """The length shared by all ``rows`` (one level of a nested list), else an error."""
    width = len(rows[0])
    for index, row in enumerate(rows):
        if len(row) != width:
            raise FileFormatError(
                f"{p}: {key} is ragged: {_position(key, index, shape)} has {len(row)} entries "
                f"but {_position(key, 0, shape)} has {width}; every row must have the same "
                "length."
            )
    return width


def _bad_json_entry(level: list[Any], shape: list[int], key: str, p: Path) -> FileFormatError:
    """The error for the first entry of ``level`` that is neither a number nor a list."""
    for index, item in enumerate(level):
        if not isinstance(item, (float, list)):
            return FileFormatError(
                f"{p}: {key} must be a numeric matrix (a number or nested lists of numbers) but "
                f"{_position(key, index, shape)} is {_describe(item)}; write numbers only, "
                "e.g. [[1.0, 0.0], [0.0, 1.0]]."
            )
    # Only numbers and lists, mixed on one level.
    index = next(i for i, item in enumerate(level) if type(item) is not type(level[0]))
    return FileFormatError(
        f"{p}: {key} is ragged: {_position(key, index, shape)} is {_describe(level[index])} "
        f"but {_position(key, 0, shape)} is {_describe(level[0])}; every row must have the "
        "same length."
    )


def _json_dt(value: object, p: Path) -> float | None:
    """The sampling period of a JSON model: a number or null."""
    if value is None or isinstance(value, float):
        return value
    raise FileFormatError(
        f"{p}: dt must be a number (the sampling period; 0 means continuous time) or null "
        f"(unspecified), but it is {_describe(value)}."
    )


def _npz_dt(value: FloatArray, p: Path) -> float:
    """The sampling period of an NPZ model: an array holding one number."""
    if value.size != 1:
        raise FileFormatError(
            f"{p}: dt must be one number (the sampling period) but array 'dt' has shape "
            f"{value.shape}; save it as a scalar, e.g. numpy.savez(..., dt=0.1)."
        )
    return float(value.reshape(-1)[0])


def _check_model_array(value: FloatArray, key: str, p: Path) -> None:
    """A model matrix has at most ``_MATRIX_NDIM[key]`` dimensions and finite entries."""
    if value.ndim > _MATRIX_NDIM[key]:
        raise FileFormatError(
            f"{p}: {key} has {value.ndim} dimensions (shape {value.shape}) but at most "
            f"{_MATRIX_NDIM[key]}; {_MATRIX_HINT}."
        )
    bad = ~np.isfinite(value)
    if bad.any():
        raise FileFormatError(
            f"{p}: {_first_position(key, bad)} is {_first_value(value, bad)}; model entries "
            "must be finite numbers (a number beyond +-1.8e308, such as 1e400, overflows to "
            "inf)."
        )


def _linear_model(p: Path, arrays: dict[str, FloatArray], dt: float | None) -> LinearModel:
    """The :class:`LinearModel` of checked arrays; its own shape errors name the file."""
    try:
        return LinearModel(
            arrays["F"],
            arrays["H"],
            G=arrays.get("G"),
            B=arrays.get("B"),
            D=arrays.get("D"),
            dt=dt,
        )
    except (NoiseCovError, TypeError, ValueError) as exc:
        raise FileFormatError(f"{p}: {exc}") from exc


# --- data files ----------------------------------------------------------------------------


def read_data(path: str | Path, model: LinearModel) -> tuple[FloatArray, FloatArray | None]:
    """Read a data file for ``noisecov estimate``: time-first outputs and known inputs.

    Parameters
    ----------
    path : str or Path
        One of

        * ``.csv``: UTF-8 text (a byte-order mark is ignored), one sample per line,
          fields separated by commas: the model's output columns, then its known-input
          columns. An empty output field, or ``nan``, is a missing measurement (NaN);
          an empty input field is an error (known inputs cannot be missing). Blank
          lines are skipped, except in a one-column file, where a blank line after the
          first non-blank line (header or data) and before the last is its empty
          field: a missing sample (never dropped, which would shift the rest of the
          log in time; write ``nan`` for missing samples at the very end). The first
          non-blank line is a header, and
          skipped, only when none of its fields looks like a number (none parses as a
          float, e.g. ``nan`` or ``inf``, and none starts with a digit, a sign or a
          point): ``z0,u0`` is a header, ``0x10`` or ``z0,1.0`` is an error. Every
          other line must hold exactly that many numbers. Line and column numbers in
          messages count from 1.
        * ``.npy``: the outputs only, ``(n_samples, n_outputs)``, ``(n_samples,)``
          for one output, or ``(n_runs, n_samples, n_outputs)``.
        * ``.npz``: ``z`` (outputs, as above) and ``u`` (the known inputs, required
          exactly when the model has ``B``/``D``, with as many samples as ``z``);
          other members are ignored and never read.

        NPY/NPZ arrays must be int or float (never object, pickled, complex,
        boolean, text or structured) and at most :data:`MAX_DATA_BYTES` as float64;
        a CSV file is at most :data:`MAX_DATA_BYTES` long. Infinite values (also
        ``1e400``, which overflows) are refused; NaN (missing) is passed on
        unchanged, and the estimator decides whether it takes gaps
        (``--method mle`` does).
    model : LinearModel
        The model the data belong to (its numbers of outputs and inputs).

    Returns
    -------
    z : ndarray
        The outputs, float64.
    u : ndarray or None
        The known inputs, float64, or None when the model has none.

    Raises
    ------
    FileFormatError
        With a one-line message naming the column, row or array at fault.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> from filterpy_noisecov import LinearModel
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = Path(tmp) / "data.csv"
    ...     _ = path.write_text("z0\\n1.5\\n2.5\\n")
    ...     z, u = read_data(path, LinearModel([[0.9]], [[1.0]]))
    >>> z.tolist(), u
    ([[1.5], [2.5]], None)
    """
    p = _existing_file(path, "data")
    suffix = p.suffix.lower()
    if suffix not in (".csv", ".npy", ".npz"):
        raise FileFormatError(f"data file {p} must end in .csv, .npy or .npz.")
    size = _file_size(p, "data")
    if suffix == ".csv":
        table = _read_csv(p, size, model.n_outputs, model.n_inputs)
        n_out = model.n_outputs
        return table[:, :n_out], (table[:, n_out:] if model.n_inputs else None)
    if suffix == ".npy":
        if model.n_inputs:
            raise FileFormatError(
                f"{p}: an NPY data file holds the outputs only, but the model has "
                f"{model.n_inputs} known input(s) (B/D); save z and u together with "
                "numpy.savez, or write a CSV with the input columns after the outputs."
            )
        z, u = _load_npy(p, size), None
    else:
        arrays = _read_npz(p, lambda names: _data_keys(p, names, model.n_inputs))
        z, u = arrays["z"], arrays.get("u")
    _check_series(z, "z", model.n_outputs, "outputs (rows of H)", p)
    if u is not None:
        _check_series(u, "u", model.n_inputs, "known inputs (columns of B/D)", p)
        _check_same_samples(z, u, p)
        gaps = np.isnan(u)
        if gaps.any():
            raise FileFormatError(
                f"{p}: {_first_position('u', gaps)} is NaN ({int(np.count_nonzero(gaps))} NaN "
                "in 'u'); known inputs cannot be missing (only the outputs 'z' can): save the "
                "inputs' values."
            )
    return z, u


def _data_keys(p: Path, names: list[str], n_inputs: int) -> list[str]:
    """The members of a data NPZ file to read: 'z', and 'u' when the model has inputs."""
    if "z" not in names:
        raise FileFormatError(f"{p} must hold an array named 'z' (and optionally 'u').")
    if "u" in names and not n_inputs:
        raise FileFormatError(
            f"{p} holds inputs 'u' but the model has no known inputs (no B or D); remove 'u' "
            "or give B (and D) in the model file."
        )
    if "u" not in names and n_inputs:
        raise FileFormatError(
            f"{p}: the model has {n_inputs} known input(s) (B/D), so the data file needs the "
            f"inputs as 'u', shape (n_samples, {n_inputs}), next to 'z'."
        )
    return ["z", "u"] if n_inputs else ["z"]


def _check_series(values: FloatArray, name: str, n_channels: int, label: str, p: Path) -> None:
    """Time-first ``(..., n_samples, n_channels)`` with samples and no infinite value."""
    if not (
        (values.ndim == 1 and n_channels == 1)
        or (values.ndim in (2, 3) and values.shape[-1] == n_channels)
    ):
        raise FileFormatError(
            f"{p}: {name!r} has shape {values.shape} but should be (n_samples, {n_channels}) "
            f"or (n_runs, n_samples, {n_channels}), {n_channels} being the model's number of "
            f"{label}; data are time-first (transpose a (signals, time) array)."
        )
    if values.size == 0:
        raise FileFormatError(
            f"{p}: {name!r} holds no samples (shape {values.shape}); save the logged data."
        )
    bad = np.isinf(values)
    if bad.any():
        raise FileFormatError(
            f"{p}: {_first_position(name, bad)} is {_first_value(values, bad)} "
            f"({int(np.count_nonzero(bad))} infinite value(s) in {name!r}); infinite samples "
            "are refused (NaN is passed on as it is): fix or remove them."
        )


def _check_same_samples(z: FloatArray, u: FloatArray, p: Path) -> None:
    """Inputs and outputs cover the same samples."""
    n_z, n_u = (a.shape[0] if a.ndim == 1 else a.shape[-2] for a in (z, u))
    if n_z != n_u:
        raise FileFormatError(
            f"{p}: 'u' has {n_u} samples but 'z' has {n_z}; give one row of inputs per row "
            "of outputs."
        )


# --- CSV -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class _CsvLayout:
    """A CSV data file and the columns each of its data lines must have."""

    path: Path
    n_outputs: int
    n_inputs: int

    @property
    def width(self) -> int:
        """Fields per line."""
        return self.n_outputs + self.n_inputs

    def fields(self, text: str) -> list[str]:
        """At most ``width + 1`` pieces: a hostile long line costs no more than its text."""
        return text.split(",", self.width)

    def row(self, number: int, text: str, first: bool) -> list[float]:
        """The numbers of data line ``number`` (``first``: the first non-blank line)."""
        fields = self.fields(text)
        if len(fields) != self.width:
            raise FileFormatError(
                f"{self.path}: line {number} has {text.count(',') + 1} field(s) but the model "
                f"needs {self.width} ({self.n_outputs} output column(s) then {self.n_inputs} "
                "input column(s)); every line must have these columns, separated by commas."
            )
        try:
            row = [
                math.nan if column < self.n_outputs and not field.strip() else float(field)
                for column, field in enumerate(fields)
            ]
        except ValueError:
            raise self._not_a_number(number, fields, first) from None
        gap = next((i for i in range(self.n_outputs, self.width) if math.isnan(row[i])), None)
        if gap is not None:
            raise FileFormatError(
                f"{self.path}: line {number}, column {gap + 1}: {short_repr(fields[gap].strip())} "
                "is a missing value in an input column; known inputs cannot be missing (only "
                "the output columns can): write the input's value."
            )
        if any(map(math.isinf, row)):
            column = next(i for i, x in enumerate(row) if math.isinf(x))
            raise FileFormatError(
                f"{self.path}: line {number}, column {column + 1}: "
                f"{short_repr(fields[column].strip())} is {row[column]}; samples must be finite "
                "(a number beyond +-1.8e308, such as 1e400, overflows to inf): fix or remove "
                "the sample."
            )
        return row

    def _not_a_number(self, number: int, fields: list[str], first: bool) -> FileFormatError:
        """The error for the first field of a line that is not a float."""
        column = next(i for i, field in enumerate(fields) if not _is_float(field))
        token = fields[column].strip()
        where = f"{self.path}: line {number}, column {column + 1}"
        if not token:
            return FileFormatError(
                f"{where} is empty; known inputs cannot be missing (an empty output field is a "
                "missing measurement, an input needs a number): write the input's value."
            )
        hint = (
            " (the first line is skipped as a header only when none of its fields looks "
            "like a number)"
            if first
            else ""
        )
        return FileFormatError(
            f"{where}: {short_repr(token)} is not a number{hint}; write decimal numbers such as "
            "1.5, -2e-3 or nan."
        )


def _read_csv(p: Path, size: int, n_outputs: int, n_inputs: int) -> FloatArray:
    """The ``(n_samples, n_outputs + n_inputs)`` table of a CSV data file, streamed."""
    if size > MAX_DATA_BYTES:
        raise FileFormatError(f"{p} is {_size_text(size)}{_limit_text()}")
    layout = _CsvLayout(p, n_outputs, n_inputs)
    values = array("d")
    try:
        with p.open(encoding="utf-8-sig") as handle:  # -sig: spreadsheets write a BOM
            lines = _nonblank_lines(handle)
            first = next(lines, None)
            previous = None if first is None else first[0]  # header or data line
            if first is not None and not _is_header(layout.fields(first[1])):
                values.extend(layout.row(*first, first=True))
            for number, text in lines:
                if layout.width == 1 and previous is not None:  # blank lines: empty fields
                    values.extend([math.nan] * (number - previous - 1))
                values.extend(layout.row(number, text, first=False))
                previous = number
                if 8 * len(values) > MAX_DATA_BYTES:
                    raise FileFormatError(
                        f"{p} holds more than {len(values)} values by line {number}: "
                        f"{_size_text(8 * len(values))} as float64{_limit_text()}"
                    )
    except UnicodeDecodeError as exc:
        raise _not_utf8(p, "CSV", exc) from exc
    except OSError as exc:
        raise FileFormatError(f"cannot read {p}: {exc.strerror or exc}.") from exc
    if not values:
        raise FileFormatError(
            f"{p} has no data rows (only a header or blank lines); write one sample per line."
        )
    return np.frombuffer(values, dtype=np.float64).reshape(-1, layout.width)


def _nonblank_lines(handle: IO[str]) -> Iterator[tuple[int, str]]:
    """``(line number, stripped text)`` of each non-blank line, numbered from 1."""
    for number, line in enumerate(handle, start=1):
        text = line.strip()
        if text:
            yield number, text


def _is_header(fields: list[str]) -> bool:
    """A header line: none of its fields looks like a number, and not all are empty (a line
    of empty fields is a sample whose measurements are all missing)."""
    if not any(field.strip() for field in fields):
        return False
    return not any(_NUMBER_START.match(field.strip()) or _is_float(field) for field in fields)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


# --- NPY and NPZ ---------------------------------------------------------------------------


def _load_npy(p: Path, size: int) -> FloatArray:
    """The array of an NPY file, checked before its data are read."""
    try:
        with p.open("rb") as handle:
            return _read_npy(handle, size, str(p))
    except OSError as exc:
        raise FileFormatError(f"cannot read {p}: {exc.strerror or exc}.") from exc


def _read_npz(p: Path, choose: Callable[[list[str]], list[str]]) -> dict[str, FloatArray]:
    """The arrays ``choose(member names)`` picks from an NPZ file; the others are not read."""
    try:
        with zipfile.ZipFile(p) as archive:
            members = {_member_key(info.filename): info for info in archive.infolist()}
            return {
                key: _read_member(archive, members[key], f"{p} array {key!r}")
                for key in choose(sorted(members))
            }
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as exc:
        raise FileFormatError(
            f"cannot read {p} as NPZ (a zip of NPY arrays): {_first_line(exc)}; save the "
            "arrays with numpy.savez."
        ) from exc


def _member_key(filename: str) -> str:
    """The array name of an NPZ member: its file name without ``.npy``."""
    return filename[: -len(".npy")] if filename.endswith(".npy") else filename


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo, where: str) -> FloatArray:
    """One NPZ member, its sizes checked before anything is decompressed."""
    if info.flag_bits & 0x1:
        raise FileFormatError(f"{where} is encrypted; save it with numpy.savez (no password).")
    if info.compress_type not in _ZIP_METHODS:
        raise FileFormatError(
            f"{where} uses zip compression method {info.compress_type}; save the data with "
            "numpy.savez or numpy.savez_compressed (stored or deflated members)."
        )
    if info.file_size > MAX_DATA_BYTES:
        raise FileFormatError(
            f"{where} decompresses to {_size_text(info.file_size)} (from "
            f"{_size_text(info.compress_size)} compressed){_limit_text()}"
        )
    with archive.open(info) as handle:
        return _read_npy(handle, info.file_size, where)


def _read_npy(handle: IO[bytes], total_bytes: int, where: str) -> FloatArray:
    """One NPY array from ``handle`` (``total_bytes`` long), checked, as float64."""
    shape, fortran_order, dtype = _read_npy_header(handle, where)
    _check_dtype(dtype, where)
    n_bytes = _declared_bytes(shape, dtype, where)
    available = total_bytes - handle.tell()
    if available < n_bytes:
        raise FileFormatError(
            f"{where} is truncated: its header declares shape {shape} of {dtype}, {n_bytes} "
            f"bytes of data, but only {available} follow the header; the file was cut short, "
            "copy or save it again."
        )
    buffer = _read_exactly(handle, n_bytes, where)
    values = np.frombuffer(buffer, dtype=dtype).reshape(shape, order="F" if fortran_order else "C")
    return np.asarray(values, dtype=np.float64)  # no copy when already native float64


def _read_npy_header(handle: IO[bytes], where: str) -> tuple[tuple[int, ...], bool, np.dtype[Any]]:
    """Shape, Fortran order and dtype of an NPY header; ``handle`` is left at the data."""
    try:
        version = npy_format.read_magic(handle)
    except ValueError as exc:
        raise FileFormatError(
            f"{where} is not an NPY file (it does not start with the NPY magic bytes); save "
            "arrays with numpy.save."
        ) from exc
    read_header = _NPY_HEADER_READERS.get(version)
    if read_header is None:
        raise FileFormatError(
            f"{where} uses NPY format version {version[0]}.{version[1]}; this reader knows "
            "1.0 and 2.0, which numpy.save writes for numeric arrays."
        )
    try:
        shape, fortran_order, dtype = read_header(handle)
    except (ValueError, SyntaxError) as exc:
        raise FileFormatError(
            f"{where} has a damaged NPY header ({_first_line(exc)}); save the array again "
            "with numpy.save."
        ) from exc
    if any(isinstance(n, bool) or n < 0 for n in shape):  # the header parser allows both
        raise FileFormatError(
            f"{where} has a damaged NPY header (shape {short_repr(shape)}); save the array again "
            "with numpy.save."
        )
    return shape, fortran_order, dtype


def _check_dtype(dtype: np.dtype[Any], where: str) -> None:
    """Refuse anything but plain real numbers (int or float), before reading the data."""
    if dtype.hasobject:
        problem = "holds Python objects (dtype object), which cannot be read without pickle"
        fix = "save a plain numeric array (this reader never unpickles, since that can run code)"
    elif dtype.names is not None:
        problem = f"is a structured array with fields {short_repr(list(dtype.names), 80)}"
        fix = "save one plain numeric array, e.g. numpy.column_stack of the fields"
    elif dtype.kind == "c":
        problem = f"holds complex numbers ({dtype})"
        fix = (
            "save numpy.real(array) (take the real part yourself if that is what you mean; "
            "noise covariances are estimated from real data)"
        )
    elif dtype.kind == "b":
        problem, fix = "holds booleans", "save numbers, e.g. array.astype(float)"
    elif dtype.kind in "SU":
        problem, fix = f"holds text ({dtype})", "save numbers, e.g. array.astype(float)"
    elif dtype.kind not in "iuf":
        problem, fix = f"has dtype {dtype}", "save int or float numbers"
    else:
        return
    raise FileFormatError(f"{where} {problem}; expected real numbers (int or float): {fix}.")


def _declared_bytes(shape: tuple[int, ...], dtype: np.dtype[Any], where: str) -> int:
    """Bytes of data an NPY header promises, once its float64 size is within the limit."""
    count = math.prod(shape)  # Python ints: a hostile shape cannot overflow
    in_memory = count * max(dtype.itemsize, 8)
    if in_memory > MAX_DATA_BYTES:
        raise FileFormatError(
            f"{where} declares shape {shape} of {dtype}: {_size_text(in_memory)} in memory"
            f"{_limit_text()}"
        )
    return count * dtype.itemsize


def _read_exactly(handle: IO[bytes], n_bytes: int, where: str) -> bytearray:
    """``n_bytes`` from ``handle`` into one writable buffer (read in chunks, no copies)."""
    buffer = bytearray(n_bytes)
    view = memoryview(buffer)
    filled = 0
    while filled < n_bytes:
        chunk = handle.read(min(_READ_CHUNK, n_bytes - filled))
        if not chunk:  # the file shrank, or a zip member ended early
            raise FileFormatError(
                f"{where} is truncated: {n_bytes} bytes of data expected, {filled} found."
            )
        view[filled : filled + len(chunk)] = chunk
        filled += len(chunk)
    return buffer


# --- shared helpers ------------------------------------------------------------------------


def _existing_file(path: str | Path, role: str) -> Path:
    """``path`` if it names an existing regular file."""
    p = Path(path)
    if p.is_dir():
        raise FileFormatError(f"{role} file {p} is a directory; pass the path of a file.")
    if not p.exists():
        raise FileFormatError(f"{role} file {p} does not exist.")
    if not p.is_file():
        raise FileFormatError(
            f"{role} file {p} is not a regular file (a device, pipe or socket); save the "
            f"{role} to a file first."
        )
    return p


def _file_size(p: Path, role: str) -> int:
    """The size of a non-empty file."""
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise FileFormatError(f"cannot read {role} file {p}: {exc.strerror or exc}.") from exc
    if size == 0:
        raise FileFormatError(
            f"{role} file {p} is empty (0 bytes); was it written completely? Save it again."
        )
    return size


def _read_text(p: Path, kind: str) -> str:
    """The UTF-8 text of a file (a leading byte-order mark is dropped)."""
    try:
        return p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise _not_utf8(p, kind, exc) from exc
    except OSError as exc:
        raise FileFormatError(f"cannot read {p}: {exc.strerror or exc}.") from exc


def _not_utf8(p: Path, kind: str, exc: UnicodeDecodeError) -> FileFormatError:
    """The error for a text file that is not UTF-8 (the byte, not its chunk's offset)."""
    byte = exc.object[exc.start : exc.start + 1].hex()
    return FileFormatError(
        f"cannot read {p} as {kind}: not UTF-8 text (byte 0x{byte}: {exc.reason}); save the "
        "file as UTF-8."
    )


def _limit_text() -> str:
    """The end of a message refusing data over :data:`MAX_DATA_BYTES`."""
    return (
        f", over the limit of {_size_text(MAX_DATA_BYTES)} (MAX_DATA_BYTES in "
        "filterpy_noisecov._files); split the log into smaller files, or raise the limit if "
        "the file is trusted."
    )


def _size_text(n_bytes: int) -> str:
    """``n_bytes`` in binary units with three digits, e.g. ``7.28 TiB``."""
    units = ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB")
    exponent = 0
    while exponent < len(units) - 1 and n_bytes >= 1000 * 1024**exponent:
        exponent += 1
    return f"{n_bytes / 1024**exponent:.3g} {units[exponent]}"


def _position(name: str, flat_index: int, shape: list[int]) -> str:
    """``name[i][j]`` of entry ``flat_index`` of an array of ``shape`` (row-major)."""
    index = np.unravel_index(flat_index, tuple(shape)) if shape else ()
    return name + "".join(f"[{int(i)}]" for i in index)


def _first_position(name: str, bad: np.ndarray[Any, np.dtype[np.bool_]]) -> str:
    """``name[i][j]`` of the first true entry of ``bad`` (row-major order)."""
    return _position(name, int(np.argmax(bad)), list(bad.shape))


def _first_value(values: FloatArray, bad: np.ndarray[Any, np.dtype[np.bool_]]) -> float:
    """The entry of ``values`` at the first true entry of ``bad``."""
    return float(values.reshape(-1)[int(np.argmax(bad))]) if values.ndim else float(values)


def _describe(value: object) -> str:
    """A JSON value as a message names it: ``null``, ``the string 'abc'``, ..."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"the boolean {'true' if value else 'false'}"
    if isinstance(value, str):
        return f"the string {short_repr(value)}"
    if isinstance(value, dict):
        return f"an object with keys {short_repr(list(value))}"
    if isinstance(value, list):
        return "a list"
    return "a number"


def _first_line(exc: BaseException) -> str:
    """An exception's message, first line only (some numpy messages span several)."""
    lines = str(exc).splitlines()
    return lines[0] if lines else type(exc).__name__
