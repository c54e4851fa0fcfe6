"""The exact maximum-likelihood estimator (``method="mle"``) beside statsmodels, in one process.

* **seed**: the SYSID 2009 system, N = 401, 10^4 runs batched (quick: 500): mean
  and variance of the MLE against the exact finite-sample Cramér-Rao bound
  (known P0 = 0.1), CM(K = 0.2) on the same runs, and the wall time of the
  batched MLE (best of two) against statsmodels timed on a sample of runs and
  extrapolated (from the total and, robust to load spikes, from the median fit).
* **long log**: one scalar log of N = 10^5: time (best of 3 fits each),
  log-likelihood and parameters against statsmodels, and the two
  log-likelihoods at the same (Q, R).
* **random systems**: stable systems (n <= 3, p <= 2, Q diagonal, R full or
  diagonal, N = 2000, stationary initialisation) against statsmodels.
* **real series** (best of 3 fits each): sunspots (AR(2) plus noise) and US
  inflation (macrodata, AR(1) plus noise), F from a statsmodels SARIMAX fit with
  measurement error, then Q, R with F fixed against statsmodels (and SARIMAX's
  own joint fit).
* **coverage**: two constant-velocity axes (F scaled by 0.98 to be stationary)
  with a noise input G: how often the nominal 95 % intervals cover the truth.

statsmodels is fitted by its default ``fit(disp=False)`` from the same start
as ours; its convergence flag is reported beside every comparison. Its default
optimiser stops while the log-likelihood can still rise by 1e-7 .. 1e-5, which on
flat likelihoods moves the parameters by more than 1e-4, so the random systems are
also compared with statsmodels' likelihood polished by Nelder-Mead from its optimum
(``peers.statsmodels_polished_mle``, nothing of this package involved).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.linalg
from peers import statsmodels_loglike, statsmodels_polished_mle, statsmodels_structured_mle

import filterpy_noisecov
from filterpy_noisecov import (
    LinearModel,
    NoiseStructure,
    cramer_rao_bound,
    estimate,
    exact_cramer_rao_bound,
    simulate,
)
from filterpy_noisecov.examples import seed_example
from filterpy_noisecov.exceptions import NoiseCovWarning
from filterpy_noisecov.testing.strategies import build_stable_matrix

#: The targets the issue sets (reported, not enforced).
TARGETS = {
    "var_over_crlb_max": 1.03,
    "mean_within_standard_errors": 3.0,
    "speedup_batched_vs_statsmodels": 10.0,
    "speedup_long_log_vs_statsmodels": 20.0,
    "log_likelihood_rtol": 1e-6,
    "parameter_rtol": 1e-4,
    "coverage_range": (0.92, 0.98),
}
#: The long log is timed best of this many fits, ours and statsmodels' alike.
REPEATS = 3

#: Systems whose largest Cramér-Rao relative standard error is below this are "well
#: determined": elsewhere the likelihood is so flat that optimisers stop far apart.
WELL_DETERMINED = 0.5


def mle_available() -> bool:
    """True once the package has ``method="mle"`` and ``log_likelihood``."""
    return "mle" in filterpy_noisecov.METHODS and hasattr(filterpy_noisecov, "log_likelihood")


def _quiet(call: Callable[[], Any]) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NoiseCovWarning)
        warnings.simplefilter("ignore", RuntimeWarning)
        return call()


def ours(model: LinearModel, z: np.ndarray, **options: Any) -> tuple[Any, float]:
    """``estimate(model, z, method="mle", ...)`` and its wall time."""
    t0 = time.perf_counter()
    est = _quiet(lambda: estimate(model, z, method="mle", **options))
    return est, time.perf_counter() - t0


def our_loglike(model: LinearModel, Q: Any, R: Any, z: np.ndarray, **options: Any) -> float:
    """The package's log-likelihood of one log at (Q, R)."""
    return float(_quiet(lambda: filterpy_noisecov.log_likelihood(model, Q, R, z, **options)))


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    """Largest entry difference relative to the largest entry of ``b``."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


def _stats(values: np.ndarray, truth: float, bound: float) -> dict[str, float]:
    runs = values.size
    var = float(values.var(ddof=1))
    return {
        "mean": float(values.mean()),
        "se_mean": float(np.sqrt(var / runs)),
        "bias_in_se": float((values.mean() - truth) / np.sqrt(var / runs)),
        "var": var,
        "crlb": bound,
        "var_over_crlb": var / bound,
        # standard error of a sample variance of ~Gaussian values: var sqrt(2 / (runs - 1))
        "se_var_over_crlb": var / bound * float(np.sqrt(2.0 / (runs - 1))),
    }


def stationary_covariance(model: LinearModel, Q: np.ndarray) -> np.ndarray:
    G = model.G
    return np.asarray(scipy.linalg.solve_discrete_lyapunov(model.F, G @ Q @ G.T))


def polish(z: np.ndarray, model: LinearModel, est: Any, **options: Any) -> dict[str, Any] | None:
    """statsmodels started at our optimum: how far it moves and what it gains.

    None when our optimum is on the boundary (a zero variance has no log or Cholesky
    parameters to start statsmodels from).
    """
    Q, R = np.asarray(est.Q), np.asarray(est.R)
    if min(np.linalg.eigvalsh(Q)[0], np.linalg.eigvalsh(R)[0]) <= 0:
        return None
    sm = statsmodels_structured_mle(z, model.F, model.G, model.H, start=(Q, R), **options)
    return {
        "rel_move_Q": _rel(sm["Q"], Q),
        "rel_move_R": _rel(sm["R"], R),
        "loglike_gain": sm["log_likelihood"] - float(np.asarray(est.log_likelihood)),
        "converged": sm["converged"],
    }


# --- a. the seed experiment -----------------------------------------------------------------


def seed_experiment(quick: bool, available: bool) -> dict[str, Any]:
    ex = seed_example()
    model, F, G, H = ex.model, ex.model.F, ex.model.G, ex.model.H
    runs = 500 if quick else ex.n_runs
    n_sm = 50 if quick else 200
    z = simulate(model, ex.Q, ex.R, ex.n_samples, x0=ex.x0, P0=ex.P0, n_runs=runs, rng=11)
    bound = exact_cramer_rao_bound(model, ex.Q, ex.R, ex.n_samples, P0=ex.P0).variances
    out: dict[str, Any] = {
        "n_runs": runs,
        "n_samples": ex.n_samples,
        "crlb_exact": [float(v) for v in bound],
    }
    t0 = time.perf_counter()
    cm = _quiet(
        lambda: estimate(model, z, method="cm", filter_gain=[[0.2]], x0=ex.x0, constraint="none")
    )
    out["cm"] = {
        "seconds": time.perf_counter() - t0,
        "Q": _stats(cm.Q[:, 0, 0], 0.5, bound[0]),
        "R": _stats(cm.R[:, 0, 0], 1.0, bound[1]),
    }
    # statsmodels on the first n_sm runs (the import and first fit are warmed up first)
    statsmodels_structured_mle(
        z[0],
        F,
        G,
        H,
        q_structure="scalar",
        r_structure="scalar",
        initialization="known",
        x0=ex.x0,
        P0=ex.P0,
    )
    sm_rows = [
        statsmodels_structured_mle(
            z[r],
            F,
            G,
            H,
            q_structure="scalar",
            r_structure="scalar",
            initialization="known",
            x0=ex.x0,
            P0=ex.P0,
        )
        for r in range(n_sm)
    ]
    sm_seconds = float(np.sum([row["seconds"] for row in sm_rows]))
    out["statsmodels"] = {
        "timed_runs": n_sm,
        "seconds_timed": sm_seconds,
        "seconds_extrapolated_to_10000": sm_seconds / n_sm * 10_000,
        # the median fit, robust to another process's load spikes during the sample
        "seconds_median_extrapolated_to_10000": float(
            np.median([row["seconds"] for row in sm_rows]) * 10_000
        ),
        "converged": int(sum(row["converged"] for row in sm_rows)),
        "mean_iterations": float(np.mean([row["n_iterations"] or 0 for row in sm_rows])),
    }
    if not available:
        return out
    _quiet(lambda: estimate(model, z[:2], method="mle", x0=ex.x0, P0=ex.P0))  # warm-up
    est, seconds = min(
        (ours(model, z, x0=ex.x0, P0=ex.P0) for _ in range(2)), key=lambda pair: pair[1]
    )  # best of two batched fits
    Q, R = np.asarray(est.Q)[:, 0, 0], np.asarray(est.R)[:, 0, 0]
    converged = np.asarray(est.converged, dtype=bool).reshape(runs)
    ll = np.asarray(est.log_likelihood, dtype=np.float64).reshape(runs)
    sm_q = np.array([row["Q"][0, 0] for row in sm_rows])
    sm_r = np.array([row["R"][0, 0] for row in sm_rows])
    sm_ll = np.array([row["log_likelihood"] for row in sm_rows])
    ours_per_10000 = seconds / runs * 10_000
    out["mle"] = {
        "seconds": seconds,
        "seconds_per_10000": ours_per_10000,
        "seconds_extrapolated": runs != 10_000,
        "converged": int(converged.sum()),
        "Q": _stats(Q, 0.5, bound[0]),
        "R": _stats(R, 1.0, bound[1]),
        "vs_statsmodels_on_timed_runs": {
            "max_rel_diff_Q": float(np.max(np.abs(Q[:n_sm] / sm_q - 1))),
            "max_rel_diff_R": float(np.max(np.abs(R[:n_sm] / sm_r - 1))),
            "max_loglike_gain_over_statsmodels": float(np.max(ll[:n_sm] - sm_ll)),
            "min_loglike_gain_over_statsmodels": float(np.min(ll[:n_sm] - sm_ll)),
        },
    }
    out["speedup_vs_statsmodels_extrapolated"] = (
        out["statsmodels"]["seconds_extrapolated_to_10000"] / ours_per_10000
    )
    out["speedup_vs_statsmodels_median_extrapolated"] = (
        out["statsmodels"]["seconds_median_extrapolated_to_10000"] / ours_per_10000
    )
    return out


# --- b. one long log ---------------------------------------------------------------------------


def long_log(quick: bool, available: bool) -> dict[str, Any]:
    ex = seed_example()
    model, F, G, H = ex.model, ex.model.F, ex.model.G, ex.model.H
    n = 10_000 if quick else 100_000
    z = simulate(model, ex.Q, ex.R, n, x0=ex.x0, P0=ex.P0, rng=12)
    known = {"initialization": "known", "x0": ex.x0, "P0": ex.P0}
    fits = [
        statsmodels_structured_mle(z, F, G, H, q_structure="scalar", r_structure="scalar", **known)
        for _ in range(REPEATS)
    ]
    sm = min(fits, key=lambda row: row["seconds"])
    out: dict[str, Any] = {
        "n_samples": n,
        "repeats": REPEATS,
        "statsmodels": {
            "seconds": sm["seconds"],
            "Q": float(sm["Q"][0, 0]),
            "R": float(sm["R"][0, 0]),
            "log_likelihood": sm["log_likelihood"],
            "converged": sm["converged"],
            "n_iterations": sm["n_iterations"],
        },
    }
    if not available:
        return out
    ours(model, z[:1000], x0=ex.x0, P0=ex.P0)  # warm-up
    est, seconds = min(
        (ours(model, z, x0=ex.x0, P0=ex.P0) for _ in range(REPEATS)), key=lambda pair: pair[1]
    )
    q, r = float(np.asarray(est.Q)[0, 0]), float(np.asarray(est.R)[0, 0])
    ll = float(np.asarray(est.log_likelihood))
    ours_at_sm = our_loglike(model, sm["Q"], sm["R"], z, x0=ex.x0, P0=ex.P0)
    sm_at_ours = statsmodels_loglike(z, F, G, H, np.asarray(est.Q), np.asarray(est.R), **known)
    polished = polish(z, model, est, q_structure="scalar", r_structure="scalar", **known)
    out["mle"] = {
        "seconds": seconds,
        "Q": q,
        "R": r,
        "log_likelihood": ll,
        "converged": bool(np.all(est.converged)),
        "n_evaluations": int(np.max(est.n_evaluations)),
    }
    out["statsmodels_from_ours"] = polished
    out["speedup_vs_statsmodels"] = sm["seconds"] / seconds
    out["rel_diff_Q"] = abs(q / sm["Q"][0, 0] - 1)
    out["rel_diff_R"] = abs(r / sm["R"][0, 0] - 1)
    out["rel_diff_loglike_at_optima"] = abs(ll / sm["log_likelihood"] - 1)
    out["rel_diff_loglike_same_point"] = max(
        abs(ours_at_sm / sm["log_likelihood"] - 1), abs(ll / sm_at_ours - 1)
    )
    return out


# --- c. random stable systems ------------------------------------------------------------------


def random_system(seed: int) -> tuple[LinearModel, np.ndarray, np.ndarray, str]:
    """Seeded stable system, n <= 3, p <= 2, Q diagonal, R full (odd seeds) or diagonal."""
    rng = np.random.default_rng(1000 + seed)
    n = int(rng.integers(1, 4))
    p = int(rng.integers(1, 3))
    F = build_stable_matrix(rng, n, 0.9)
    H = rng.standard_normal((p, n))
    H /= np.linalg.norm(H, axis=1, keepdims=True)
    Q = np.diag(rng.uniform(0.2, 1.0, n))
    r_kind = "full" if seed % 2 else "diagonal"
    sd = rng.uniform(0.5, 1.0, p)
    corr = np.eye(p)
    if r_kind == "full" and p > 1:
        corr[0, 1] = corr[1, 0] = rng.uniform(-0.6, 0.6)
    return LinearModel(F, H), Q, np.outer(sd, sd) * corr, r_kind


def random_systems(quick: bool, available: bool) -> dict[str, Any]:
    count, n = (6, 1000) if quick else (24, 2000)
    rows = []
    for seed in range(count):
        model, Q, R, r_kind = random_system(seed)
        P = stationary_covariance(model, Q)
        z = simulate(model, Q, R, n, x0=np.zeros(model.n_states), P0=P, rng=seed)
        structure = NoiseStructure(Q="diagonal", R=r_kind)
        start = (np.eye(model.n_noise) * 0.5, np.eye(model.n_outputs) * 0.5)
        sm = statsmodels_structured_mle(
            z,
            model.F,
            model.G,
            model.H,
            q_structure="diagonal",
            r_structure=r_kind,
            initialization="stationary",
            start=start,
        )
        crlb = cramer_rao_bound(model, Q, R, n, structure=structure)  # identifiability gauge
        truth = np.concatenate([np.diag(Q), R[np.tril_indices(model.n_outputs)]])
        if r_kind == "diagonal":
            truth = np.concatenate([np.diag(Q), np.diag(R)])
        row: dict[str, Any] = {
            "seed": seed,
            "n": model.n_states,
            "p": model.n_outputs,
            "R": r_kind,
            "statsmodels_converged": sm["converged"],
            "statsmodels_iterations": sm["n_iterations"],
            "statsmodels_seconds": sm["seconds"],
            "statsmodels_loglike": sm["log_likelihood"],
            "crlb_max_rel_se": float(np.max(np.sqrt(crlb.variances) / np.abs(truth))),
        }
        if available:
            est, seconds = ours(
                model,
                z,
                structure=structure,
                Q0=start[0],
                R0=start[1],
                initialization="stationary",
            )
            ll = float(np.asarray(est.log_likelihood))
            ours_at_sm = our_loglike(model, sm["Q"], sm["R"], z)
            tight = statsmodels_polished_mle(
                z,
                model.F,
                model.G,
                model.H,
                start=(sm["Q"], sm["R"]),
                q_structure="diagonal",
                r_structure=r_kind,
                initialization="stationary",
                max_evaluations=2_000 if quick else 20_000,
            )
            row.update(
                {
                    "mle_converged": bool(np.all(est.converged)),
                    "mle_seconds": seconds,
                    "rel_diff_Q": _rel(est.Q, sm["Q"]),
                    "rel_diff_R": _rel(est.R, sm["R"]),
                    "loglike_gain_over_statsmodels": ll - sm["log_likelihood"],
                    "rel_diff_loglike_same_point": abs(ours_at_sm / sm["log_likelihood"] - 1),
                    "polished": {
                        "rel_diff_Q": _rel(est.Q, tight["Q"]),
                        "rel_diff_R": _rel(est.R, tight["R"]),
                        "loglike_gain": ll - tight["log_likelihood"],
                        "converged": tight["converged"],
                        "n_evaluations": tight["n_iterations"],
                        "seconds": tight["seconds"],
                    },
                }
            )
        rows.append(row)
    out: dict[str, Any] = {"n_samples": n, "systems": rows}
    out["statsmodels_converged"] = sum(r["statsmodels_converged"] for r in rows)
    if available:
        both = [r for r in rows if r["statsmodels_converged"] and r["mle_converged"]]
        out["both_converged"] = len(both)
        diffs = [max(r["rel_diff_Q"], r["rel_diff_R"]) for r in both]
        out["max_rel_param_diff_both_converged"] = float(max(diffs)) if diffs else None
        out["median_rel_param_diff_both_converged"] = float(np.median(diffs)) if diffs else None
        out["within_rtol_both_converged"] = int(
            sum(d <= TARGETS["parameter_rtol"] for d in diffs)  # type: ignore[operator]
        )
        sharp = [
            max(r["rel_diff_Q"], r["rel_diff_R"])
            for r in both
            if r["crlb_max_rel_se"] < WELL_DETERMINED
        ]
        out["well_determined_both_converged"] = len(sharp)
        out["max_rel_param_diff_well_determined"] = float(max(sharp)) if sharp else None
        polished = [r["polished"] for r in both if r["polished"]["converged"]]
        pdiffs = [max(p["rel_diff_Q"], p["rel_diff_R"]) for p in polished]
        out["polished_converged_both_converged"] = len(polished)
        out["max_rel_param_diff_polished"] = float(max(pdiffs)) if pdiffs else None
        out["within_rtol_polished"] = int(sum(d <= TARGETS["parameter_rtol"] for d in pdiffs))
        out["min_loglike_gain_over_polished"] = (
            float(min(p["loglike_gain"] for p in polished)) if polished else None
        )
        out["max_rel_diff_loglike_same_point"] = float(
            max(r["rel_diff_loglike_same_point"] for r in rows)
        )
    return out


# --- d. real series ----------------------------------------------------------------------------


def _real_series() -> dict[str, tuple[np.ndarray, int]]:
    import statsmodels.api as sm

    sunspots = sm.datasets.sunspots.load_pandas().data["SUNACTIVITY"].to_numpy(dtype=float)
    inflation = sm.datasets.macrodata.load_pandas().data["infl"].to_numpy(dtype=float)
    return {
        "sunspots (yearly, AR(2) + noise)": (sunspots - sunspots.mean(), 2),
        "US inflation (macrodata, AR(1) + noise)": (inflation - inflation.mean(), 1),
    }


def real_series(available: bool) -> dict[str, Any]:
    import statsmodels.api as sm

    out: dict[str, Any] = {}
    for name, (y, order) in _real_series().items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            arima = sm.tsa.SARIMAX(y, order=(order, 0, 0), measurement_error=True, trend="n")
            fit = arima.fit(disp=False)
        params = dict(zip(arima.param_names, np.asarray(fit.params), strict=True))
        F = np.asarray(fit.filter_results.transition[:, :, 0])
        G = np.asarray(fit.filter_results.selection[:, :, 0])
        H = np.asarray(fit.filter_results.design[:, :, 0])
        model = LinearModel(F, H, G=G)
        z = y[:, None]
        start = (np.eye(1) * 0.5 * y.var(), np.eye(1) * 0.5 * y.var())
        smr = min(
            (
                statsmodels_structured_mle(
                    z, F, G, H, q_structure="scalar", r_structure="scalar", start=start
                )
                for _ in range(REPEATS)
            ),
            key=lambda row: row["seconds"],
        )
        row: dict[str, Any] = {
            "n_samples": len(y),
            "sarimax": {
                "ar": [float(params[f"ar.L{i + 1}"]) for i in range(order)],
                "Q": float(params["sigma2"]),
                "R": float(params["var.measurement_error"]),
                "log_likelihood": float(fit.llf),
                "converged": bool(fit.mle_retvals["converged"]),
            },
            "statsmodels": {
                "Q": float(smr["Q"][0, 0]),
                "R": float(smr["R"][0, 0]),
                "log_likelihood": smr["log_likelihood"],
                "converged": smr["converged"],
                "seconds": smr["seconds"],
            },
        }
        if available:
            est, seconds = min(
                (
                    ours(model, z, Q0=start[0], R0=start[1], initialization="stationary")
                    for _ in range(REPEATS)
                ),
                key=lambda pair: pair[1],
            )
            row["mle"] = {
                "Q": float(np.asarray(est.Q)[0, 0]),
                "R": float(np.asarray(est.R)[0, 0]),
                "log_likelihood": float(np.asarray(est.log_likelihood)),
                "converged": bool(np.all(est.converged)),
                "seconds": seconds,
            }
            row["rel_diff_Q"] = abs(row["mle"]["Q"] / row["statsmodels"]["Q"] - 1)
            row["rel_diff_R"] = abs(row["mle"]["R"] / row["statsmodels"]["R"] - 1)
            row["rel_diff_loglike"] = abs(
                row["mle"]["log_likelihood"] / row["statsmodels"]["log_likelihood"] - 1
            )
            row["rel_diff_loglike_same_point"] = abs(
                our_loglike(model, smr["Q"], smr["R"], z) / smr["log_likelihood"] - 1
            )
        out[name] = row
    return out


# --- e. interval coverage ----------------------------------------------------------------------


def tracker() -> tuple[LinearModel, np.ndarray, np.ndarray]:
    """Two constant-velocity axes (dt = 1), F scaled by 0.98 for stationarity."""
    cv = np.array([[1.0, 1.0], [0.0, 1.0]])
    F = 0.98 * scipy.linalg.block_diag(cv, cv)
    G = np.array([[0.5, 0.0], [1.0, 0.0], [0.0, 0.5], [0.0, 1.0]])
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    return LinearModel(F, H, G=G), np.diag([0.05, 0.1]), np.diag([1.0, 0.5])


def _truth_of(names: tuple[str, ...], Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    values = []
    for name in names:
        symbol, rest = name[0], name[2:-1]
        i, j = (int(s) for s in rest.split(","))
        values.append((Q if symbol == "Q" else R)[i, j])
    return np.array(values)


def coverage(quick: bool, available: bool) -> dict[str, Any]:
    model, Q, R = tracker()
    runs, n = (50, 500) if quick else (500, 500)
    structure = NoiseStructure(Q="diagonal", R="diagonal")
    P = stationary_covariance(model, Q)
    z = simulate(model, Q, R, n, x0=np.zeros(4), P0=P, n_runs=runs, rng=13)
    crlb = exact_cramer_rao_bound(model, Q, R, n, structure=structure)
    out: dict[str, Any] = {
        "n_runs": runs,
        "n_samples": n,
        "crlb_standard_errors": dict(
            zip(crlb.parameter_names, np.sqrt(crlb.variances).tolist(), strict=True)
        ),
    }
    if not available:
        return out
    est, seconds = ours(model, z, structure=structure, Q0=Q, R0=R, initialization="stationary")
    names = tuple(est.entry_names)
    truth = _truth_of(names, Q, R)
    lower, upper = (np.asarray(a) for a in est.confidence_intervals(0.95))
    hits = (lower <= truth) & (truth <= upper)
    converged = np.asarray(est.converged, dtype=bool).reshape(runs)
    entries = np.asarray(est.entries)
    out.update(
        {
            "seconds": seconds,
            "converged": int(converged.sum()),
            "coverage": dict(zip(names, hits.mean(axis=0).tolist(), strict=True)),
            "coverage_all": float(hits.mean()),
            "coverage_se": float(np.sqrt(0.95 * 0.05 / runs)),
            "mean_standard_errors": dict(
                zip(names, np.asarray(est.standard_errors).mean(axis=0).tolist(), strict=True)
            ),
            "empirical_sd": dict(zip(names, entries.std(axis=0, ddof=1).tolist(), strict=True)),
        }
    )
    return out


def run(quick: bool = False) -> dict[str, Any]:
    available = mle_available()
    return {
        "mle_available": available,
        "targets": {k: list(v) if isinstance(v, tuple) else v for k, v in TARGETS.items()},
        "seed": seed_experiment(quick, available),
        "long_log": long_log(quick, available),
        "random_systems": random_systems(quick, available),
        "real_series": real_series(available),
        "coverage": coverage(quick, available),
    }


# --- Markdown ------------------------------------------------------------------------------------


def _restart(row: dict[str, Any] | None) -> str:
    if row is None:
        return "n/a (boundary)"
    move = max(row["rel_move_Q"], row["rel_move_R"])
    return f"{move:.1e}, {row['loglike_gain']:+.1e}"


def _polished(row: dict[str, Any]) -> str:
    diff = max(row["rel_diff_Q"], row["rel_diff_R"])
    flag = "" if row["converged"] else " (NM not converged)"
    return f"{diff:.1e}, {row['loglike_gain']:+.1e}{flag}"


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1e}"


def _mark(ok: bool) -> str:
    return "met" if ok else "**missed**"


def markdown(result: dict[str, Any]) -> str:
    if not result["mle_available"]:
        return (
            "method='mle' is not available in this version of the package: only the "
            "statsmodels side was run (see the JSON)."
        )
    s = result["seed"]
    lines = [
        f"### Seed system: {s['n_runs']} runs of N = {s['n_samples']} (known P0 = 0.1)",
        "",
        "| method | E[Q] (bias/SE) | var Q / exact CRLB | E[R] (bias/SE) | var R / exact CRLB "
        "| time |",
        "|---|---|---|---|---|---|",
    ]
    for label, key in (("MLE", "mle"), ("CM(K = 0.2)", "cm")):
        row = s[key]
        lines.append(
            f"| {label} | {row['Q']['mean']:.4f} ({row['Q']['bias_in_se']:+.1f}) | "
            f"{row['Q']['var_over_crlb']:.3f} ± {row['Q']['se_var_over_crlb']:.3f} | "
            f"{row['R']['mean']:.4f} ({row['R']['bias_in_se']:+.1f}) | "
            f"{row['R']['var_over_crlb']:.3f} ± {row['R']['se_var_over_crlb']:.3f} | "
            f"{row['seconds']:.2f} s |"
        )
    smr = s["statsmodels"]
    lines.append(
        f"| statsmodels MLE | | | | | {smr['seconds_timed']:.1f} s for {smr['timed_runs']} "
        f"runs; {smr['seconds_extrapolated_to_10000']:.0f} s for 10^4 (extrapolated) |"
    )
    mle = s["mle"]
    ratio_ok = max(mle["Q"]["var_over_crlb"], mle["R"]["var_over_crlb"]) <= 1.03
    bias_ok = max(abs(mle["Q"]["bias_in_se"]), abs(mle["R"]["bias_in_se"])) <= 3
    total, median = (
        s["speedup_vs_statsmodels_extrapolated"],
        s["speedup_vs_statsmodels_median_extrapolated"],
    )
    speed = min(total, median)
    cmp = mle["vs_statsmodels_on_timed_runs"]
    lines += [
        "",
        f"Exact CRLB: var Q >= {s['crlb_exact'][0]:.5f}, var R >= {s['crlb_exact'][1]:.5f}. "
        f"MLE converged on {mle['converged']} / {s['n_runs']} runs, statsmodels on "
        f"{smr['converged']} / {smr['timed_runs']} (mean {smr['mean_iterations']:.1f} "
        "iterations).",
        f"On the {smr['timed_runs']} timed runs: max relative difference Q "
        f"{cmp['max_rel_diff_Q']:.1e}, R {cmp['max_rel_diff_R']:.1e}; log-likelihood "
        f"gain over statsmodels {cmp['min_loglike_gain_over_statsmodels']:.1e} .. "
        f"{cmp['max_loglike_gain_over_statsmodels']:.1e}.",
        f"Targets: var / CRLB <= 1.03 {_mark(ratio_ok)}; means within 3 SE "
        f"{_mark(bias_ok)}; batched MLE {total:.0f}x (from the median statsmodels fit: "
        f"{median:.0f}x) "
        "faster than statsmodels over 10^4 runs "
        f"(extrapolated{', ours too' if mle['seconds_extrapolated'] else ''}; target >= 10x) "
        f"{_mark(speed >= 10)}.",
    ]
    lg = result["long_log"]
    lines += [
        "",
        f"### One log, N = {lg['n_samples']}",
        "",
        "| method | Q | R | log-likelihood | converged | time |",
        "|---|---|---|---|---|---|",
        f"| MLE | {lg['mle']['Q']:.6f} | {lg['mle']['R']:.6f} | "
        f"{lg['mle']['log_likelihood']:.6f} | {lg['mle']['converged']} | "
        f"{lg['mle']['seconds'] * 1e3:.1f} ms |",
        f"| statsmodels | {lg['statsmodels']['Q']:.6f} | {lg['statsmodels']['R']:.6f} | "
        f"{lg['statsmodels']['log_likelihood']:.6f} | {lg['statsmodels']['converged']} "
        f"({lg['statsmodels']['n_iterations']} it.) | {lg['statsmodels']['seconds']:.2f} s |",
        "",
        f"Speed-up {lg['speedup_vs_statsmodels']:.0f}x (target >= 20x) "
        f"{_mark(lg['speedup_vs_statsmodels'] >= 20)}; log-likelihoods at the optima differ by "
        f"{lg['rel_diff_loglike_at_optima']:.1e} relative, at the same point by "
        f"{lg['rel_diff_loglike_same_point']:.1e} (target 1e-6) "
        f"{_mark(lg['rel_diff_loglike_at_optima'] <= 1e-6)}; parameters by "
        f"{max(lg['rel_diff_Q'], lg['rel_diff_R']):.1e} (target 1e-4) "
        f"{_mark(max(lg['rel_diff_Q'], lg['rel_diff_R']) <= 1e-4)}. statsmodels started at "
        f"our optimum: {_restart(lg['statsmodels_from_ours'])} (relative move, log-likelihood "
        "gain).",
    ]
    rs = result["random_systems"]
    lines += [
        "",
        f"### {len(rs['systems'])} random stable systems, N = {rs['n_samples']}, stationary "
        "initialisation",
        "",
        "| seed | n | p | R | rel. diff Q | rel. diff R | loglike ours - sm | ll same point "
        "| CRLB rel. SE | converged (ours / sm, it.) | vs polished sm: rel. diff, ll gain |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rs["systems"]:
        lines.append(
            f"| {r['seed']} | {r['n']} | {r['p']} | {r['R']} | {r['rel_diff_Q']:.1e} | "
            f"{r['rel_diff_R']:.1e} | {r['loglike_gain_over_statsmodels']:+.1e} | "
            f"{r['rel_diff_loglike_same_point']:.1e} | {r['crlb_max_rel_se']:.2f} | "
            f"{r['mle_converged']} / {r['statsmodels_converged']} "
            f"({r['statsmodels_iterations']}) | {_polished(r['polished'])} |"
        )
    worst = rs["max_rel_param_diff_both_converged"]
    lines += [
        "",
        f"Both converged on {rs['both_converged']} / {len(rs['systems'])}; of those, "
        f"{rs['within_rtol_both_converged']} agree within 1e-4 relative (median "
        f"{_fmt(rs['median_rel_param_diff_both_converged'])}, worst {_fmt(worst)}) "
        f"{_mark(worst is not None and worst <= 1e-4)}; on the "
        f"{rs['well_determined_both_converged']} well-determined ones (Whittle CRLB relative SE "
        f"< {WELL_DETERMINED}) the worst is {_fmt(rs['max_rel_param_diff_well_determined'])}; "
        "against statsmodels' likelihood polished by Nelder-Mead (converged on "
        f"{rs['polished_converged_both_converged']} of those), "
        f"{rs['within_rtol_polished']} agree within 1e-4 (worst "
        f"{_fmt(rs['max_rel_param_diff_polished'])}; our log-likelihood minus the polished "
        f"one >= {_fmt(rs['min_loglike_gain_over_polished'])}); "
        "log-likelihoods at the same point "
        f"agree to {rs['max_rel_diff_loglike_same_point']:.1e} relative.",
        "",
        "### Real series (F from a SARIMAX fit, Q and R re-estimated with F fixed)",
        "",
        "| series | N | method | Q | R | log-likelihood | converged | time |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in result["real_series"].items():
        for label, key in (("MLE", "mle"), ("statsmodels", "statsmodels"), ("SARIMAX", "sarimax")):
            r = row[key]
            t = f"{r['seconds'] * 1e3:.1f} ms" if "seconds" in r else "(joint fit with F)"
            lines.append(
                f"| {name} | {row['n_samples']} | {label} | {r['Q']:.6g} | {r['R']:.6g} | "
                f"{r['log_likelihood']:.6f} | {r['converged']} | {t} |"
            )
    lines.append("")
    for name, row in result["real_series"].items():
        lines.append(
            f"{name}: MLE vs statsmodels relative difference Q {row['rel_diff_Q']:.1e}, "
            f"R {row['rel_diff_R']:.1e}, log-likelihood {row['rel_diff_loglike']:.1e} "
            f"(same point {row['rel_diff_loglike_same_point']:.1e})."
        )
    c = result["coverage"]
    lo, hi = TARGETS["coverage_range"]  # type: ignore[misc]
    lines += [
        "",
        f"### Coverage of the 95 % intervals: 4-state tracker, {c['n_runs']} runs of "
        f"N = {c['n_samples']}",
        "",
        "| parameter | coverage | mean reported SE | empirical SD | exact CRLB SD |",
        "|---|---|---|---|---|",
    ]
    for name, value in c["coverage"].items():
        bound = c["crlb_standard_errors"].get(name, float("nan"))
        lines.append(
            f"| {name} | {value:.3f} | {c['mean_standard_errors'][name]:.4f} | "
            f"{c['empirical_sd'][name]:.4f} | {bound:.4f} |"
        )
    lines += [
        "",
        f"All parameters: {c['coverage_all']:.3f} (SE of one coverage {c['coverage_se']:.3f}; "
        f"target {lo:.2f}-{hi:.2f}) {_mark(lo <= c['coverage_all'] <= hi)}; converged "
        f"{c['converged']} / {c['n_runs']}; {c['seconds']:.2f} s.",
    ]
    return "\n".join(lines)
