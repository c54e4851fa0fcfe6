"""Tutorial 4: maximum likelihood on a real series, the Nile's annual flow.

Run: ``python docs/tutorials/tutorial4_mle.py [FIGURE_DIR]``.
"""

import sys
import warnings
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.stats
from filterpy.kalman import KalmanFilter
from matplotlib.figure import Figure

from filterpy_noisecov import (
    LinearModel,
    NoiseStructure,
    estimate,
    likelihood_ratio_test,
    log_likelihood,
)
from filterpy_noisecov.examples import nile

out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "figures"


def fit(model, y, **options):
    """estimate(..., method="mle"), printing its warnings instead of raising them."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = estimate(model, y, method="mle", **options)
    for w in caught:
        print(f"  warning ({w.category.__name__}): {w.message}")
    return est


y = nile()  # annual flow 1871-1970, 10^8 m^3
years = np.arange(1871, 1971)

# (a) The local level model: x[k+1] = x[k] + w[k] (Q), z[k] = x[k] + v[k] (R).
# F = 1 is a random walk, so the level starts diffuse (exact diffuse likelihood).
level = LinearModel([[1.0]], [[1.0]])
print("(a) local level")
est = fit(level, y)
print(est.summary())
lower, upper = est.confidence_intervals(0.95)
published = {"Q[0,0]": 1469.1, "R[0,0]": 15099.0}  # Durbin & Koopman, sigma2_eta, sigma2_eps
for j, name in enumerate(est.entry_names):
    print(
        f"  {name} = {est.entries[j]:8.1f}  (se {est.standard_errors[j]:6.1f}, 95 % interval "
        f"{lower[j]:8.1f} .. {upper[j]:7.1f}); Durbin & Koopman: {published[name]:.1f}"
    )
print(f"  start: {est.options['initialization']}; log-likelihood {est.log_likelihood:.4f}")

# (b) The local linear trend: level and slope, each with its own noise (a diagonal Q).
trend = LinearModel([[1.0, 1.0], [0.0, 1.0]], [[1.0, 0.0]])
print("\n(b) local linear trend, Q = diag(level variance, slope variance)")
general = fit(trend, y, structure=NoiseStructure(Q="diagonal"))
print(general.summary())
lower, upper = general.confidence_intervals(0.95)
print(f"  at_zero: {dict(zip(general.entry_names, general.at_zero.tolist(), strict=True))}")
print(f"  Q[1,1] (slope variance) 95 % interval: [{lower[1]:g}, {upper[1]:g}]")

# The same model with the slope variance known to be 0 (NaN marks the free entry):
# a level that wanders plus a fixed drift. It is nested in the general structure.
no_slope_noise = NoiseStructure(Q=np.array([[np.nan, 0.0], [0.0, 0.0]]))
restricted = fit(trend, y, structure=no_slope_noise)
print(
    "  with Q[1,1] = 0: "
    + ", ".join(
        f"{name} = {value:.1f} (se {se:.1f})"
        for name, value, se in zip(
            restricted.entry_names, restricted.entries, restricted.standard_errors, strict=True
        )
    )
)
test = likelihood_ratio_test(restricted, general)
print(
    f"  LR test, slope noise (Q[1,1] = 0 vs free): statistic {test.statistic:.3f}, "
    f"df {test.df}, p = {test.p_value:.3f} (conservative at the boundary)"
)
for name, e in (("Q[1,1] = 0  ", restricted), ("Q[1,1] free ", general)):
    print(
        f"  {name}: log-likelihood {e.log_likelihood:.4f}, AIC {e.aic:.2f}, BIC {e.bic:.2f}, "
        f"{len(e.entry_names)} parameters"
    )


# How large could the slope variance be? The likelihood-ratio (profile) bound: the largest
# fixed Q[1,1] = c whose best fit the test does not reject. At the boundary the statistic is
# a 50:50 mixture of 0 and chi2(1), so the one-sided 95 % bound uses chi2(1)'s 90 % point.
def profile_drop(c):
    fixed = NoiseStructure(Q=np.array([[np.nan, 0.0], [0.0, c]]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a ShortLogWarning on each fit, printed above
        e = estimate(
            trend, y, method="mle", structure=fixed, Q0=np.diag([general.Q[0, 0], c]), R0=general.R
        )
    return 2.0 * (general.log_likelihood - e.log_likelihood)


critical = scipy.stats.chi2.ppf(0.90, 1)
bound = scipy.optimize.brentq(lambda c: profile_drop(c) - critical, 5.0, 20.0, xtol=0.1)
print(f"  slope variance: 0, one-sided 95 % likelihood-ratio bound {bound:.1f}")

# (c) Compared with statsmodels (an optional package, not a dependency).
print("\n(c) compared with statsmodels")
try:
    import statsmodels.api as sm
except ImportError:
    print("  statsmodels is not installed: comparison skipped")
else:
    res = sm.tsa.UnobservedComponents(y, "llevel", use_exact_diffuse=True).fit(disp=False)
    theirs = {"R[0,0]": res.params[0], "Q[0,0]": res.params[1]}  # irregular, level
    for j, name in enumerate(est.entry_names):
        ours = est.entries[j]
        rel = abs(ours - theirs[name]) / abs(theirs[name])
        print(
            f"  {name}: ours {ours:10.2f}  statsmodels {theirs[name]:10.2f}  (rel. diff {rel:.1e})"
        )
    rel = abs(est.log_likelihood - res.llf) / abs(res.llf)
    print(
        f"  log-likelihood at the estimate: ours {est.log_likelihood:.6f}  statsmodels "
        f"{res.llf:.6f}  (rel. diff {rel:.1e})"
    )
    same = log_likelihood(level, theirs["Q[0,0]"], theirs["R[0,0]"], y)
    print(
        f"  our log-likelihood at statsmodels' estimate: {same:.6f} "
        f"(rel. diff {abs(same - res.llf) / abs(res.llf):.1e})"
    )

# (d) The filtered level of the tuned filter (filterpy). The diffuse start is exact after
# the first year: x[0|0] = z[0] with variance R.
kf = KalmanFilter(dim_x=1, dim_z=1)
kf.F, kf.H, kf.Q, kf.R = level.F, level.H, est.Q, est.R
kf.x, kf.P = np.array([[y[0]]]), est.R.copy()
x, P = [y[0]], [est.R[0, 0]]
for z in y[1:]:
    kf.predict()
    kf.update(z)
    x.append(kf.x[0, 0])
    P.append(kf.P[0, 0])
x, half = np.array(x), 1.645 * np.sqrt(P)

fig = Figure(figsize=(7, 3.5))
ax = fig.subplots()
ax.plot(years, y, ".", color="0.4", label="annual flow")
ax.plot(years, x, label="filtered level (maximum likelihood Q, R)")
ax.fill_between(years, x - half, x + half, alpha=0.25, label="90 % interval of the level")
ax.set_xlabel("year")
ax.set_ylabel("flow [10$^8$ m$^3$]")
ax.legend(loc="upper right", fontsize="small")
fig.tight_layout()
path = out / "tutorial4_nile.png"
fig.savefig(path, dpi=120)
print(f"\nfigure: {path}")
