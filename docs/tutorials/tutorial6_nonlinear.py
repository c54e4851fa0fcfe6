"""Tutorial 6: tune a filterpy UnscentedKalmanFilter on a pendulum seen by an angle sensor.

Run: ``python docs/tutorials/tutorial6_nonlinear.py [FIGURE_DIR]``.
"""

import copy
import sys
import time
from pathlib import Path

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from filterpy_noisecov import tune

out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "figures"

# A lightly damped pendulum, state [angle, angular rate], stepped by semi-implicit Euler.
# fx and hx index the last axis, so they take one state (n,) as filterpy passes it, or a
# stack of states (M, n): that is what vectorized=True needs.
dt, omega2, damping = 0.05, 9.81, 0.02


def fx(x, dt):
    rate = (1.0 - damping * dt) * x[..., 1] - dt * omega2 * np.sin(x[..., 0])
    return np.stack([x[..., 0] + dt * rate, rate], axis=-1)


def hx(x):
    return x[..., :1]  # an angle sensor


# The truth: random torques on the rate (variance 2e-3), sensor noise variance 4e-3.
q_true, r_true = 2e-3, 4e-3
rng = np.random.default_rng(6)


def simulate(n_steps):
    x, states = np.array([1.2, 0.0]), []
    for _ in range(n_steps):
        states.append(x)
        x = fx(x, dt) + np.array([0.0, rng.normal(0.0, np.sqrt(q_true))])
    states = np.array(states)
    return states[:, :1] + rng.normal(0.0, np.sqrt(r_true), (n_steps, 1)), states


# The filter as a user might set it up: Q and R guessed ten times off.
ukf = UnscentedKalmanFilter(2, 1, dt, hx, fx, MerweScaledSigmaPoints(2, 0.5, 2.0, 1.0))
ukf.x, ukf.P = np.array([1.2, 0.0]), np.diag([0.01, 0.01])  # the prior of the first z
ukf.Q = np.diag([0.0, 10 * q_true])  # noise on the rate only, 10x too large
ukf.R = np.array([[r_true / 10]])  # 10x too small

# A log of 2000 steps (100 s) in which 5 % of the readings were lost (None).
z, _ = simulate(2000)
zs = [None if rng.random() < 0.05 else row for row in z]

t0 = time.perf_counter()
tuned, report = tune(ukf, zs, q_structure="scale", vectorized=True)
seconds = time.perf_counter() - t0
print(report.summary())
est = report.estimate
print(
    f"\n{est.n_passes} vectorised filter passes ({est.n_evaluations} parameter sets), "
    f"{seconds:.2f} s; started from {est.start!r}: {dict(est.start_candidates)}"
)

se = report.standard_errors
print("\nestimate (standard error), truth:")
print(f"  Q[1,1]  {tuned.Q[1, 1]:.5f} ({se[0] * ukf.Q[1, 1]:.5f})  truth {q_true}")
print(f"  R[0,0]  {tuned.R[0, 0]:.5f} ({se[1]:.5f})  truth {r_true}")
print(f"caller's filter untouched: {ukf.Q[1, 1] == 10 * q_true and ukf.R[0, 0] == r_true / 10}")

# The tuned copy is an ordinary UKF: run it (and the guessed and the true filters) with
# filterpy's own loop on a fresh log.
fresh, truth = simulate(1500)


def rmse(filt):
    f = copy.deepcopy(filt)
    f.sigmas_f = f.points_fn.sigma_points(f.x, f.P)  # the first step is an update
    errors = []
    for k, measurement in enumerate(fresh):
        f.update(measurement)
        errors.append(f.x - truth[k])
        f.predict()
    return np.sqrt(np.mean(np.square(errors[50:]), axis=0))


best = copy.deepcopy(ukf)
best.Q, best.R = np.diag([0.0, q_true]), np.array([[r_true]])
print("\nstate RMSE on a fresh log:   angle (rad)   rate (rad/s)")
for label, filt in (("guessed", ukf), ("tuned", tuned), ("true Q, R", best)):
    angle, rate = rmse(filt)
    print(f"  {label:<24s}  {angle:.4f}        {rate:.4f}")

figure = report.plot_autocorrelation(str(out / "tutorial6_whiteness.png"))
print(f"\nfigure: {out / 'tutorial6_whiteness.png'}")
