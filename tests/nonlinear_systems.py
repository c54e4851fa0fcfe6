"""Two nonlinear systems for the nonlinear-tuning tests: a pendulum with an angle sensor
(filterpy UKF) and a constant-velocity target seen by a range-bearing radar (filterpy EKF).

Every function takes a stack of states ``(..., n)`` (the last axis the state), so the
same code serves filterpy's own per-point calls and the vectorised passes; the EKF's
functions also take filterpy's ``(n, 1)`` column.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from filterpy_noisecov.examples import pendulum_fx, pendulum_hx, radar_hx

DT = 0.05


@dataclass(frozen=True)
class Pendulum:
    """Process noise on the rate only (``Q = q G G^T``), an angle sensor with variance ``r``."""

    q: float = 2e-3
    r: float = 4e-3
    x0: tuple[float, float] = (1.2, 0.0)

    @property
    def Q(self) -> np.ndarray:
        return np.diag([0.0, self.q])

    @property
    def R(self) -> np.ndarray:
        return np.array([[self.r]])

    def simulate(self, runs: int, n_steps: int, rng: np.random.Generator):
        """Measurements ``(runs, N, 1)`` and true states ``(runs, N, 2)``."""
        x = np.tile(np.array(self.x0), (runs, 1))
        states = np.empty((runs, n_steps, 2))
        for k in range(n_steps):
            states[:, k] = x
            x = pendulum_fx(x, DT)
            x[:, 1] += rng.normal(0.0, np.sqrt(self.q), runs)
        z = states[..., :1] + rng.normal(0.0, np.sqrt(self.r), (runs, n_steps, 1))
        return z, states

    def filter(self, factor: float = 10.0) -> UnscentedKalmanFilter:
        """The UKF with Q 10x too large and R 10x too small (the first prior at the truth's
        start with a modest spread)."""
        points = MerweScaledSigmaPoints(2, alpha=0.5, beta=2.0, kappa=1.0)
        ukf = UnscentedKalmanFilter(2, 1, DT, pendulum_hx, pendulum_fx, points)
        ukf.x = np.array(self.x0)
        ukf.P = np.diag([0.01, 0.01])
        ukf.Q = self.Q * factor
        ukf.R = self.R / factor
        return ukf


RADAR_DT = 1.0
F_CV = np.kron(np.eye(2), np.array([[1.0, RADAR_DT], [0.0, 1.0]]))


class Radar:
    """White-acceleration target (``Q = var * Q_discrete_white_noise`` per axis), far enough
    in the first quadrant that its bearing never wraps at +-pi over a log, and a
    range-bearing radar with noise ``diag(r_range, r_bearing)``."""

    var: float = 0.01
    r_range: float = 25.0
    r_bearing: float = 1e-4
    x0: tuple[float, float, float, float] = (6000.0, 2.0, 5000.0, -2.0)

    @property
    def shape(self) -> np.ndarray:
        block = Q_discrete_white_noise(2, dt=RADAR_DT, var=1.0)
        return np.kron(np.eye(2), block)

    @property
    def Q(self) -> np.ndarray:
        return self.var * self.shape

    @property
    def R(self) -> np.ndarray:
        return np.diag([self.r_range, self.r_bearing])

    def simulate(self, runs: int, n_steps: int, rng: np.random.Generator):
        """Measurements ``(runs, N, 2)`` and true states ``(runs, N, 4)``."""
        G = np.kron(np.eye(2), np.array([[0.5 * RADAR_DT**2], [RADAR_DT]]))
        x = np.tile(np.array(self.x0), (runs, 1))
        states = np.empty((runs, n_steps, 4))
        for k in range(n_steps):
            states[:, k] = x
            x = x @ F_CV.T + rng.normal(0.0, np.sqrt(self.var), (runs, 2)) @ G.T
        noise = rng.normal(0.0, 1.0, (runs, n_steps, 2)) * np.sqrt([self.r_range, self.r_bearing])
        return radar_hx(states.reshape(-1, 4)).reshape(runs, n_steps, 2) + noise, states

    def filter(self, factor: float = 0.1) -> ExtendedKalmanFilter:
        """The EKF with Q 10x too small and R 10x too large (an overconfident radar, 10x
        too small R, can lose the track on a bad start; the likelihood then has a spurious
        maximum there)."""
        ekf = ExtendedKalmanFilter(dim_x=4, dim_z=2)
        ekf.F = F_CV.copy()
        ekf.x = np.array(self.x0).reshape(4, 1)
        ekf.P = np.diag([100.0, 4.0, 100.0, 4.0])
        ekf.Q = self.Q * factor
        ekf.R = self.R / factor
        return ekf
