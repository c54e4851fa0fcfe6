"""Built-in example problems.

The seed example is the scalar system of Duník, Šimandl & Straka, "Methods for
estimating state and measurement noise covariance matrices: aspects and
comparison", SYSID 2009::

    x[k+1] = 0.9 x[k] + w[k],   z[k] = x[k] + v[k],   k = 0..400,
    x[0] ~ N(20, 0.1),  Q = 0.5,  R = 1,  10^4 Monte Carlo runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from ._linalg import FloatArray
from ._model import LinearModel

__all__ = ["PAPER_TABLE", "SeedExample", "seed_example"]


@dataclass(frozen=True, eq=False)
class SeedExample:
    """The SYSID 2009 experiment: model, true covariances, prior and sizes."""

    model: LinearModel
    Q: FloatArray
    R: FloatArray
    x0: FloatArray
    P0: FloatArray
    n_samples: int
    n_runs: int


def seed_example() -> SeedExample:
    """The scalar example of the SYSID 2009 paper.

    Examples
    --------
    >>> from filterpy_noisecov.examples import seed_example
    >>> ex = seed_example()
    >>> ex.model.F, ex.n_samples, ex.n_runs
    (array([[0.9]]), 401, 10000)
    """
    return SeedExample(
        model=LinearModel([[0.9]], [[1.0]]),
        Q=np.array([[0.5]]),
        R=np.array([[1.0]]),
        x0=np.array([20.0]),
        P0=np.array([[0.1]]),
        n_samples=401,
        n_runs=10_000,
    )


#: The paper's table (slide 18): sample mean and variance of the estimates.
PAPER_TABLE: MappingProxyType[str, dict[str, Any]] = MappingProxyType(
    {
        "3-OM(1, 0.5)": {"mean_Q": 0.57, "mean_R": 0.96, "var_Q": 0.01, "var_R": 0.02},
        "3-OM(2, 2)": {"mean_Q": 1.62, "mean_R": 0.34, "var_Q": 0.04, "var_R": 0.03},
        "CM(K = 0.2)": {"mean_Q": 0.49, "mean_R": 0.99, "var_Q": 0.01, "var_R": 0.01},
        "CM(K = 0)": {"mean_Q": 0.51, "mean_R": 0.99, "var_Q": 0.02, "var_R": 0.02},
        "true": {"mean_Q": 0.5, "mean_R": 1.0, "var_Q": None, "var_R": None},
    }
)
