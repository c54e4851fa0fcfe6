"""Tutorial 1: auto-tune a filterpy constant-velocity tracker whose Q is wrong.

Run: ``python docs/tutorials/tutorial1_filterpy.py [FIGURE_DIR]``.
"""

import copy
import sys
from pathlib import Path

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from filterpy_noisecov import LinearModel, simulate, tune

out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "figures"

# A 2-D constant-velocity tracker, state [x, vx, y, vy], measuring positions.
dt = 0.5
kf = KalmanFilter(dim_x=4, dim_z=2)
kf.F = np.kron(np.eye(2), [[1.0, dt], [0.0, 1.0]])
kf.H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=5.0, block_size=2)  # guessed: 10x too large
kf.R = np.eye(2) * 0.2  # guessed: 10x too small

# The truth behind the log: acceleration noise var = 0.5 per axis, R = 2 I.
G = np.kron(np.eye(2), [[dt**2 / 2], [dt]])
truth = LinearModel(kf.F, kf.H, G=G)
zs, xs = simulate(truth, np.eye(2) * 0.5, np.eye(2) * 2.0, 5000, rng=7, return_states=True)

tuned, report = tune(kf, zs, q_structure="scale")  # estimate var, keep the shape of Q
print(report.summary())
print(f"var: {5.0 * report.q_scale:.3f} (truth 0.5), R diagonal: {np.diag(tuned.R).round(3)}")


def position_rmse(f, zs, xs):
    f = KalmanFilter(dim_x=4, dim_z=2) if f is None else f
    est = []
    for z in zs:
        f.predict()
        f.update(z)
        est.append(f.x[[0, 2], 0].copy())
    err = np.array(est) - xs[:, [0, 2]]
    return float(np.sqrt((err[100:] ** 2).mean()))


print(f"position RMSE, guessed filter: {position_rmse(copy.deepcopy(kf), zs, xs):.3f}")
print(f"position RMSE, tuned filter:   {position_rmse(copy.deepcopy(tuned), zs, xs):.3f}")
path = out / "tutorial1_whiteness.png"
report.plot_autocorrelation(str(path))
print(f"figure: {path}")
