"""One way to run an estimator on one log or on a batch of logs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._linalg import FloatArray

__all__ = ["Batch"]


@dataclass(frozen=True, eq=False)
class Batch:
    """A single log seen as a batch of one, or a batch as it is.

    Estimators compute on ``runs`` (always with a leading run axis) and give
    every per-run result back through :meth:`pick`, which drops the run axis
    again for a single log.

    Attributes
    ----------
    original : ndarray
        The array as given.
    runs : ndarray
        The same with a leading run axis.
    single : bool
        True when ``original`` had no run axis.
    """

    original: FloatArray
    runs: FloatArray
    single: bool

    @classmethod
    def of(cls, array: FloatArray, base_ndim: int = 2) -> Batch:
        """Batch an array whose single-log form has ``base_ndim`` dimensions."""
        single = array.ndim == base_ndim
        return cls(array, array[None] if single else array, single)

    @property
    def n_runs(self) -> int:
        """Number of runs (1 for a single log)."""
        return int(self.runs.shape[0])

    def pick(self, array: np.ndarray[Any, np.dtype[Any]]) -> np.ndarray[Any, np.dtype[Any]]:
        """A per-run result with the run axis dropped again for a single log."""
        return array[0] if self.single else array
