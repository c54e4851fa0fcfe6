"""Tutorial 2: estimate Q and R for a python-control design, then build the estimator.

Run: ``python docs/tutorials/tutorial2_control.py [FIGURE_DIR]``.
"""

import sys
from pathlib import Path

import control
import numpy as np
from matplotlib.figure import Figure

from filterpy_noisecov import LinearModel, estimate_statespace, simulate

out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "figures"

# A discrete mass-spring-damper (dt = 0.1) with a known force "u" and a
# disturbance force "w"; the position is measured.
dt = 0.1
A = np.array([[1.0, dt], [-0.2 * dt, 1.0 - 0.1 * dt]])
B = np.array([[0.0, 0.0], [dt, dt]])
sys_ = control.ss(A, B, [[1.0, 0.0]], 0, dt=dt, inputs=["u", "w"], outputs=["y"], states=["x", "v"])

# A recorded response: known excitation, disturbance variance 0.5, sensor variance 0.01.
n = 20_000
u = np.sin(0.05 * np.arange(n))[:, None]
plant = LinearModel(A, sys_.C, G=B[:, [1]], B=B[:, [0]])
y, x = simulate(plant, [[0.5]], [[0.01]], n, inputs=u, rng=3, return_states=True)

est = estimate_statespace(sys_, y, inputs=u, disturbance_inputs=["w"])
print(est.summary())
L, P, _ = control.dlqe(A, B[:, [1]], sys_.C, est.Q, est.R)
print("predictor gain equals control.dlqe:", np.allclose(L, est.predictor_gain))

# The estimator I/O system (P0 passed), run on the first 300 samples.
estim = est.estimator(measurement_labels=["y"], control_labels=["u"])  # wire by name
T = np.arange(300) * dt
resp = control.input_output_response(estim, T, np.vstack([y[:300].T, u[:300].T]), [np.zeros(2), P])
xhat = resp.outputs.T

# A state-feedback design on top of it (LQR) and the closed loop's step response.
K, _, _ = control.dlqr(A, B[:, [0]], np.diag([10.0, 1.0]), [[1.0]])
ctrl, closed = control.create_statefbk_iosystem(sys_, K, estimator=estim, control_indices=["u"])
U = np.zeros((closed.ninputs, T.size))
U[closed.input_labels.index("xd[0]")] = 1.0  # desired position 1 ...
U[closed.input_labels.index("ud[0]")] = 0.2  # ... held by the spring's equilibrium force
X0 = np.concatenate([np.zeros(4), P.ravel()])  # plant, estimate, then the estimator's P
step = control.input_output_response(closed, T, U, X0)
print("closed-loop inputs:", closed.input_labels)
print(
    f"closed-loop position after {T[-1]:.0f} s of a unit position command: "
    f"{step.outputs[0, -1]:.3f}"
)

fig = Figure(figsize=(7, 3.5))
ax = fig.subplots()
ax.plot(T, x[:300, 1], label="true velocity")
ax.plot(T, xhat[:, 1], "--", label="estimated velocity (tuned estimator)")
ax.set_xlabel("time [s]")
ax.legend()
fig.tight_layout()
path = out / "tutorial2_estimate.png"
fig.savefig(path, dpi=120)
print(f"figure: {path}")
