"""Tutorial 5: tune a filterpy tracker from a log with dropouts and a slow second sensor.

Run: ``python docs/tutorials/tutorial5_missing.py [FIGURE_DIR]``.
"""

import copy
import sys
from pathlib import Path

import numpy as np
from filterpy.common import Q_discrete_white_noise, Saver
from filterpy.kalman import KalmanFilter
from matplotlib.figure import Figure

from filterpy_noisecov import LinearModel, simulate, tune

out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "figures"

# A 2-D constant-velocity tracker, state [x, vx, y, vy], with two position sensors:
# z = [GPS x, GPS y, fix x, fix y]. The GPS reports every step but drops out in bursts;
# the fix (e.g. a landmark or a camera) is more precise and reports every 10th step only.
dt = 0.1
pos = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
kf = KalmanFilter(dim_x=4, dim_z=4)
kf.F = np.kron(np.eye(2), [[1.0, dt], [0.0, 1.0]])
kf.H = np.vstack([pos, pos])
kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=5.0, block_size=2)  # guessed: 10x too large
kf.R = np.diag([0.2, 0.2, 0.05, 0.05])  # guessed: 10x too small
kf.P = np.eye(4) * 10.0  # kf.x = 0: the start of the log

# The truth: acceleration noise var = 0.5 per axis, GPS variance 2, fix variance 0.5 (m^2).
G = np.kron(np.eye(2), [[dt**2 / 2], [dt]])
truth = LinearModel(kf.F, kf.H, G=G)
Q_true, R_true = np.eye(2) * 0.5, np.diag([2.0, 2.0, 0.5, 0.5])
N = 5000  # 500 s


def sensor_log(seed):
    """Measurements (NaN where a sensor did not report), true states, GPS dropout mask."""
    rng = np.random.default_rng(seed)
    zs, xs = simulate(truth, Q_true, R_true, N, rng=rng, return_states=True)
    dropout = np.zeros(N, dtype=bool)
    for start in rng.choice(np.arange(200, N - 100, 100), size=4, replace=False):
        dropout[start : start + rng.integers(30, 81)] = True  # 3 to 8 s without GPS
    zs[dropout, :2] = np.nan
    zs[np.arange(N) % 10 != 0, 2:] = np.nan  # the fix: every 10th step
    return zs, xs, dropout


def run(f, zs):
    """The filterpy loop over a log with gaps; the Saver records the filter."""
    # update(None) resets f.y to dim_z zeros but keeps the last S, so filterpy's likelihood
    # properties fail once the update size varies: the Saver leaves them out.
    saver = Saver(f, ignore=("likelihood", "log_likelihood", "mahalanobis"))
    for z in zs:
        f.predict()
        seen = ~np.isnan(z)
        if seen.any():  # update with the sensors that reported: their rows of H and R
            f.update(z[seen].reshape(-1, 1), R=f.R[np.ix_(seen, seen)], H=f.H[seen])
        else:  # nothing reported: the prior stands
            f.update(None)
        saver.save()
    return saver


zs, xs, dropout = sensor_log(1)
observed = ~np.isnan(zs)
print(
    f"log: {N} steps, GPS in {observed[:, 0].sum()} ({dropout.sum()} steps of dropouts), "
    f"fix in {observed[:, 2].sum()}, nothing in {(~observed.any(axis=1)).sum()}"
)

# Tune from the sensors' log, NaN where a sensor was silent: the Saver of run() holds
# only the reported entries of each step, not which sensor they came from. kf is the
# filter before any run: its x and P are the start of the log.
tuned, report = tune(kf, zs, q_structure="scale", r_structure="diagonal")
print(report.summary())

est = report.estimate
names = ("var", "R[0,0]", "R[1,1]", "R[2,2]", "R[3,3]")
factor = np.array([5.0, 1, 1, 1, 1])  # the Q factor is on var = 5
truths = (0.5, *np.diag(R_true))
print("\nestimate (standard error), truth:")
for name, value, se, true in zip(
    names, factor * est.entries, factor * report.standard_errors, truths, strict=True
):
    print(f"  {name:7s} {value:7.3f} ({se:.3f})  truth {true}")
var = 5.0 * report.q_scale
same_shape = np.allclose(tuned.Q, Q_discrete_white_noise(dim=2, dt=dt, var=var, block_size=2))
print(f"written back: Q = Q_discrete_white_noise(var={var:.3f}): {same_shape}")
print(f"              R diagonal {np.diag(tuned.R).round(3)}, K {tuned.K.shape}")

# A fresh log with other dropouts: the guessed, the tuned and the true filter.
zs2, xs2, dropout2 = sensor_log(2)
best = copy.deepcopy(kf)
best.Q = Q_discrete_white_noise(dim=2, dt=dt, var=0.5, block_size=2)
best.R = R_true.copy()
errors, late = {}, np.arange(N) >= 100  # RMSE after the start's transient
print("\nposition RMSE on a fresh log (m):   all steps   GPS dropouts")
for name, f in (("guessed", kf), ("tuned", tuned), ("true Q, R", best)):
    x = np.array(run(copy.deepcopy(f), zs2).x)[:, [0, 2], 0]
    errors[name] = np.linalg.norm(x - xs2[:, [0, 2]], axis=1)
    rmse = [np.sqrt(np.mean(errors[name][late & m] ** 2)) for m in (late, dropout2)]
    print(f"  {name:31s} {rmse[0]:9.3f}   {rmse[1]:12.3f}")

# The figure: position error over time, GPS dropouts shaded. Left: its RMS over 1 s on
# the whole log; right: the error at each step around the longest dropout.
t = np.arange(N) * dt
edges = np.flatnonzero(np.diff(np.r_[0, dropout2.astype(int), 0]))
bursts = edges.reshape(-1, 2)  # [start, stop) of each dropout
longest = bursts[np.argmax(bursts[:, 1] - bursts[:, 0])]
fig = Figure(figsize=(9, 3.5))
axes = fig.subplots(1, 2, gridspec_kw={"width_ratios": [2, 1]})
window = slice(max(longest[0] - 100, 0), min(longest[1] + 100, N))
for ax, part, smooth in ((axes[0], slice(100, N), 10), (axes[1], window, 1)):
    for start, stop in bursts:
        ax.axvspan(t[start], t[stop - 1], color="0.85", lw=0)
    for name in ("guessed", "tuned"):
        rms = np.sqrt(np.convolve(errors[name] ** 2, np.ones(smooth) / smooth, mode="same"))
        ax.plot(t[part], rms[part], lw=0.8, label=f"{name} Q, R")
    ax.set_xlabel("time [s]")
    ax.set_xlim(t[part][0], t[part][-1])
axes[0].set_ylabel("position error [m]")
axes[0].set_title("RMS over 1 s (grey: GPS dropouts)", fontsize="medium")
axes[1].set_title("Each step, the longest dropout", fontsize="medium")
axes[1].legend(fontsize="small", loc="upper right")
fig.tight_layout()
path = out / "tutorial5_missing.png"
fig.savefig(path, dpi=120)
print(f"\nfigure: {path}")
