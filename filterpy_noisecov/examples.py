"""Built-in example problems and data.

The seed example is the scalar system of Duník, Šimandl & Straka, "Methods for
estimating state and measurement noise covariance matrices: aspects and
comparison", SYSID 2009::

    x[k+1] = 0.9 x[k] + w[k],   z[k] = x[k] + v[k],   k = 0..400,
    x[0] ~ N(20, 0.1),  Q = 0.5,  R = 1,  10^4 Monte Carlo runs.

:func:`nile` is a real series: the annual flow of the Nile, 1871-1970.

Two nonlinear models for filterpy's UKF and EKF, written for a batch of states (the
``vectorized=True`` contract of nonlinear tuning) and for one state alike: a damped
pendulum seen by an angle sensor (:func:`pendulum_fx`, :func:`pendulum_hx`) and the
range and bearing of a target in the plane (:func:`radar_hx`, :func:`radar_jacobian`).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from ._linalg import FloatArray
from ._model import LinearModel

__all__ = [
    "PAPER_TABLE",
    "PENDULUM_DAMPING",
    "PENDULUM_OMEGA2",
    "SeedExample",
    "nile",
    "pendulum_fx",
    "pendulum_hx",
    "radar_hx",
    "radar_jacobian",
    "seed_example",
]

#: ``g / L`` of the example pendulum (1/s^2).
PENDULUM_OMEGA2 = 9.81
#: Its damping rate (1/s).
PENDULUM_DAMPING = 0.02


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


#: Annual flow of the Nile at Aswan, 1871-1970, in 10^8 m^3 (see :func:`nile`).
_NILE = (
    1120, 1160, 963, 1210, 1160, 1160, 813, 1230, 1370, 1140, 995, 935, 1110, 994, 1020, 960,
    1180, 799, 958, 1140, 1100, 1210, 1150, 1250, 1260, 1220, 1030, 1100, 774, 840, 874, 694,
    940, 833, 701, 916, 692, 1020, 1050, 969, 831, 726, 456, 824, 702, 1120, 1100, 832, 764,
    821, 768, 845, 864, 862, 698, 845, 744, 796, 1040, 759, 781, 865, 845, 944, 984, 897, 822,
    1010, 771, 676, 649, 846, 812, 742, 801, 1040, 860, 874, 848, 890, 744, 749, 838, 1050,
    918, 986, 797, 923, 975, 815, 1020, 906, 901, 1170, 912, 746, 919, 718, 714, 740,
)  # fmt: skip


def nile() -> FloatArray:
    """Annual flow of the river Nile at Aswan, 1871-1970 (100 values, 10^8 m^3).

    The series Cobb (1978) analysed for a change point (its level drops around
    1899), and Durbin & Koopman's running example of the local level model
    ``x[k+1] = x[k] + w[k]``, ``z[k] = x[k] + v[k]``. Their maximum
    likelihood estimate with the exact diffuse start of the level is
    ``R = 15099``, ``Q = 1469.1``.

    Returns
    -------
    (100,) ndarray
        A new array on every call: flow of the years 1871 to 1970 in order.

    References
    ----------
    G. W. Cobb, "The problem of the Nile: conditional solution to a changepoint
    problem", Biometrika 65 (1978), 243-251.
    J. Durbin, S. J. Koopman, *Time Series Analysis by State Space Methods*,
    2nd ed., Oxford (2012), ch. 2 (the local level model on this series).

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, estimate
    >>> from filterpy_noisecov.examples import nile
    >>> y = nile()
    >>> y.shape, float(y[0]), float(y[-1])
    ((100,), 1120.0, 740.0)
    >>> import warnings
    >>> with warnings.catch_warnings():
    ...     warnings.simplefilter("ignore")  # 100 samples: Q's standard error is 87 % of Q
    ...     est = estimate(LinearModel([[1.0]], [[1.0]]), y, method="mle")
    >>> round(float(est.R[0, 0])), round(float(est.Q[0, 0]))
    (15099, 1469)
    """
    return np.array(_NILE, dtype=np.float64)


def pendulum_fx(x: FloatArray, dt: float) -> FloatArray:
    """One semi-implicit Euler step of a lightly damped pendulum.

    Parameters
    ----------
    x : (..., 2) ndarray
        Angle (rad) and angular rate (rad/s); any leading batch axes.
    dt : float
        Step (s).

    Returns
    -------
    (..., 2) ndarray

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov.examples import pendulum_fx
    >>> pendulum_fx(np.array([[0.0, 1.0], [0.1, 0.0]]), 0.05).shape
    (2, 2)
    """
    theta, rate = x[..., 0], x[..., 1]
    rate = (1.0 - PENDULUM_DAMPING * dt) * rate - dt * PENDULUM_OMEGA2 * np.sin(theta)
    return np.stack([theta + dt * rate, rate], axis=-1)


def pendulum_hx(x: FloatArray) -> FloatArray:
    """An angle sensor: ``(..., 1)`` from ``(..., 2)`` states.

    Parameters
    ----------
    x : (..., 2) ndarray

    Returns
    -------
    (..., 1) ndarray
    """
    return x[..., :1]


def radar_hx(x: FloatArray) -> FloatArray:
    """Range and bearing of ``(px, vx, py, vy)`` from the origin.

    Parameters
    ----------
    x : (m, 4) ndarray, (4,) or filterpy's (4, 1) column

    Returns
    -------
    ndarray
        ``(m, 2)`` for a batch, ``(2,)`` for one state.

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov.examples import radar_hx
    >>> radar_hx(np.array([3.0, 0.0, 4.0, 0.0])).round(4).tolist()
    [5.0, 0.9273]
    """
    X = np.reshape(x, (-1, 4))
    out = np.stack([np.hypot(X[:, 0], X[:, 2]), np.arctan2(X[:, 2], X[:, 0])], axis=-1)
    return out if np.ndim(x) == 2 and np.shape(x)[1] == 4 else out[0]


def radar_jacobian(x: FloatArray) -> FloatArray:
    """``d (range, bearing) / d state`` of :func:`radar_hx`.

    Parameters
    ----------
    x : (m, 4) ndarray, (4,) or filterpy's (4, 1) column

    Returns
    -------
    ndarray
        ``(m, 2, 4)`` for a batch, ``(2, 4)`` for one state.
    """
    X = np.reshape(x, (-1, 4))
    px, py = X[:, 0], X[:, 2]
    r2 = px**2 + py**2
    r = np.sqrt(r2)
    J = np.zeros((X.shape[0], 2, 4))
    J[:, 0, 0], J[:, 0, 2] = px / r, py / r
    J[:, 1, 0], J[:, 1, 2] = -py / r2, px / r2
    return J if np.ndim(x) == 2 and np.shape(x)[1] == 4 else J[0]
