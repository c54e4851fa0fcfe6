"""Reading model and data files for the command line (never with pickle)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ._linalg import FloatArray
from ._model import LinearModel
from .exceptions import NoiseCovError

MODEL_KEYS = ("F", "H", "G", "B", "D", "Q0", "R0", "filter_gain", "dt")


class FileFormatError(NoiseCovError):
    """A model or data file cannot be read or has the wrong content."""


def _load_npz(path: Path) -> dict[str, Any]:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"cannot read {path} as NPZ without pickle: {exc}") from exc


def read_model(path: str | Path) -> tuple[LinearModel, dict[str, FloatArray]]:
    """Model file (JSON or NPZ) with F, H and optional G, B, D, dt, Q0, R0, filter_gain."""
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f"model file {p} does not exist.")
    if p.suffix.lower() == ".json":
        try:
            raw = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise FileFormatError(f"cannot read {p} as JSON: {exc}") from exc
        if not isinstance(raw, dict):
            raise FileFormatError(f"{p} must hold a JSON object with keys F, H, ...")
    elif p.suffix.lower() == ".npz":
        raw = _load_npz(p)
    else:
        raise FileFormatError(f"model file {p} must end in .json or .npz.")
    unknown = sorted(set(raw) - set(MODEL_KEYS))
    if unknown:
        raise FileFormatError(f"{p}: unknown key(s) {unknown}; allowed: {list(MODEL_KEYS)}.")
    if "F" not in raw or "H" not in raw:
        raise FileFormatError(f"{p} must define F and H.")
    try:
        dt = raw.get("dt")
        model = LinearModel(
            raw["F"],
            raw["H"],
            G=raw.get("G"),
            B=raw.get("B"),
            D=raw.get("D"),
            dt=None if dt is None else float(np.asarray(dt)),
        )
    except (NoiseCovError, TypeError, ValueError) as exc:
        raise FileFormatError(f"{p}: {exc}") from exc
    extras = {
        k: np.asarray(raw[k], dtype=np.float64) for k in ("Q0", "R0", "filter_gain") if k in raw
    }
    return model, extras


def read_data(path: str | Path, model: LinearModel) -> tuple[FloatArray, FloatArray | None]:
    """Data file: CSV (columns: outputs, then known inputs; an optional header line),
    NPY (outputs) or NPZ (``z`` and optional ``u``). Returns time-first arrays."""
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f"data file {p} does not exist.")
    suffix = p.suffix.lower()
    u: FloatArray | None = None
    if suffix == ".csv":
        try:
            text = p.read_text().splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise FileFormatError(f"cannot read {p}: {exc}") from exc
        rows = [line for line in text if line.strip()]
        if rows and not _numeric(rows[0]):
            rows = rows[1:]  # a header
        try:
            table = np.array(
                [[float(x) for x in line.split(",")] for line in rows], dtype=np.float64
            )
        except ValueError as exc:
            raise FileFormatError(f"{p}: not a numeric CSV ({exc}).") from exc
        p_out, m = model.n_outputs, model.n_inputs
        if table.ndim != 2 or table.shape[1] != p_out + m:
            raise FileFormatError(
                f"{p} has {table.shape[1] if table.ndim == 2 else 0} columns but the model needs "
                f"{p_out} output column(s) then {m} input column(s)."
            )
        z, u = table[:, :p_out], (table[:, p_out:] if m else None)
    elif suffix == ".npy":
        try:
            z = np.asarray(np.load(p, allow_pickle=False), dtype=np.float64)
        except (OSError, ValueError) as exc:
            raise FileFormatError(f"cannot read {p} as NPY without pickle: {exc}") from exc
    elif suffix == ".npz":
        raw = _load_npz(p)
        if "z" not in raw:
            raise FileFormatError(f"{p} must hold an array named 'z' (and optionally 'u').")
        z = np.asarray(raw["z"], dtype=np.float64)
        u = None if "u" not in raw else np.asarray(raw["u"], dtype=np.float64)
    else:
        raise FileFormatError(f"data file {p} must end in .csv, .npy or .npz.")
    return z, u


def _numeric(line: str) -> bool:
    try:
        [float(x) for x in line.split(",")]
    except ValueError:
        return False
    return True
