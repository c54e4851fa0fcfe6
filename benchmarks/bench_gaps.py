"""Missing data: CM on gapped logs beside the gap-free estimate of the same log.

One model (n = 4, p = 2, diagonal Q, full R, the truth's steady-state gain held fixed,
``structure=NoiseStructure(Q="diagonal")``), one simulated log of N = 10^5 samples
(quick: 10^4), and seven gap patterns cut out of that same log (NaN entries):

1. gap-free (the vectorised path, the baseline);
2. 10 % of the steps missing at random (whole rows);
3. 10 % of the entries missing at random (partial vectors);
4. 30 % of the steps missing at random;
5. bursts: 50 missing steps every 2000;
6. multi-rate: sensor 2 observed every 10th step only, sensor 1 always;
7. multi-rate plus bursts of sensor 1 (50 steps every 2000).

Every row times the gap-free estimate, the gapped estimate and the gapped path's two
large parts (best of ``repeats`` rounds that run each call once, so a change in the
machine's load affects them alike): (a) the fixed-gain filter through the gaps
(``_innovations.gapped_innovations``), (b) the time-varying design
(``estimators._design_tv.expected_lag_sums``), both called directly with the arguments
``estimate_cm`` passes them (see ``estimators/_cm_gaps.py``) and with one BLAS thread as
inside ``estimate_cm``; (c) the rest is the estimate's time minus (a) and (b) (the lag
sums over the observed pairs, timed too, are part of it). The filter and the design are
also timed on the first tenth of the log: work per sample costs ten times more on the
whole log, a design that reuses a repeating (multi-rate) pattern far less.

The batched row estimates 400 scalar logs of 2000 samples (x[k+1] = 0.9 x[k] + w,
Q = 0.5, R = 1, gain 0.2), each with its own 10 % of steps missing at random, against
the same 400 logs gap-free.

Sanity (not a test): the largest ``|theta - truth| / standard error`` of each estimate
(the batch: the bias of the mean over the runs in standard errors of that mean, and the
mean reported standard error over the spread across runs). How busy the machine was:
the load average before and after, and for each row the calling thread's CPU time over
the wall time of its timing loop (1.0: it had a core to itself; the data passes run on
one BLAS thread).

The times are wall-clock bests and, because the machine is shared, the calling
thread's CPU-time bests too (every call runs on one BLAS thread, so that is the whole
work); the shares (a)-(c) and the targets are read from the CPU times (the wall-clock
verdict is in the JSON as ``target_met_wall``).

Targets (the issue's, reported, not enforced): 10 % missing at random within 5x the
gap-free time; a periodic (multi-rate) pattern reusing its periodic structure instead of
paying per sample, read here as a design whose time grows less than sqrt(10) = 3.2x
(slower than N^0.5) when the log grows 10x, and the whole estimate within the same 5x.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from bench_floor import quiet

from filterpy_noisecov import (
    LinearModel,
    NoiseStructure,
    estimate_cm,
    simulate,
    steady_state_gain,
)
from filterpy_noisecov._autocovariance import masked_lag_sums
from filterpy_noisecov._gain import burn_in_for
from filterpy_noisecov._innovations import ObservedPattern, gapped_innovations
from filterpy_noisecov._threads import one_blas_thread
from filterpy_noisecov._validation import data_scale
from filterpy_noisecov.estimators._cm_gaps import (
    _closed_loop_at0,
    _pattern_groups,
    n_batches_for,
    observed_rms,
)
from filterpy_noisecov.estimators._design_tv import expected_lag_sums
from filterpy_noisecov.estimators._memo import _resolved

#: The issue's targets (reported, not enforced).
TARGETS = {
    "random_10_percent_vs_gap_free": 5.0,  # rows 2 and 3
    "periodic_design_growth_for_10x_log": 10**0.5,  # rows 6 and 7: below N^0.5
}
STRUCTURE = NoiseStructure(Q="diagonal")

F = np.array(
    [[0.9, 0.1, 0.0, 0.0], [0.0, 0.8, 0.1, 0.0], [0.0, 0.0, 0.7, 0.2], [0.0, 0.0, -0.1, 0.6]]
)
H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
#: Q[1,1] and Q[3,3] drive states seen only through weak couplings: large enough to be
#: determined (relative standard error 0.14 at N = 1e5), so the PSD constraint rarely binds.
Q_TRUE = np.diag([0.5, 2.0, 0.5, 2.0])
R_TRUE = np.array([[1.0, 0.3], [0.3, 0.8]])


def missing_patterns(n_samples: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The seven patterns, as ``(N, 2)`` boolean masks of the *missing* entries."""
    k = np.arange(n_samples)
    burst = (k % 2000) >= 2000 - 50  # 50 missing steps at the end of every 2000
    slow = (k % 10) != 0  # sensor 2 missing except every 10th step
    none = np.zeros((n_samples, 2), dtype=bool)

    def rows(share: float) -> np.ndarray:
        return np.repeat((rng.random(n_samples) < share)[:, None], 2, axis=1)

    return {
        "1. gap-free": none,
        "2. 10 % of steps at random": rows(0.1),
        "3. 10 % of entries at random": rng.random((n_samples, 2)) < 0.1,
        "4. 30 % of steps at random": rows(0.3),
        "5. bursts: 50 steps every 2000": np.repeat(burst[:, None], 2, axis=1),
        "6. multi-rate: sensor 2 every 10th step": np.stack([np.zeros(n_samples, bool), slow], 1),
        "7. multi-rate + bursts of sensor 1": np.stack([burst, slow], axis=1),
    }


#: Rows under each target.
RANDOM_10 = ("2. 10 % of steps at random", "3. 10 % of entries at random")
PERIODIC = ("6. multi-rate: sensor 2 every 10th step", "7. multi-rate + bursts of sensor 1")


def truth_of(names: tuple[str, ...], Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The true parameter vector in the estimate's order (names like ``R[1,0]``)."""
    values = []
    for name in names:
        i, j = (int(s) for s in name[2:-1].split(","))
        values.append((Q if name[0] == "Q" else R)[i, j])
    return np.array(values)


class GappedParts:
    """The gapped path's internal calls with the arguments ``estimate_cm`` gives them
    (``GappedPass.__call__`` and ``estimate_from_sums`` of ``estimators/_cm_gaps.py``)."""

    def __init__(self, model: LinearModel, z: np.ndarray, gain: np.ndarray, est: Any) -> None:
        pattern = ObservedPattern.of(z)
        scale = data_scale(pattern.filled, observed_rms(pattern))
        if scale != 1.0:
            pattern = ObservedPattern(pattern.observed, pattern.filled / scale)
        self.model, self.pattern, self.gain = model, pattern, gain
        self.lags, self.burn = int(est.n_lags), int(est.burn_in)
        n_samples = z.shape[-2]
        self.u = np.zeros((*z.shape[:-1], 0))
        self.start = np.zeros(model.n_states)
        memory = burn_in_for(_closed_loop_at0(model, gain), n_samples, cap=n_samples)
        self.n_batches = max(n_batches_for(memory, n_samples - self.burn, self.lags), 1)
        structure = _resolved(STRUCTURE, model.n_noise, model.n_outputs)
        self.Q_cols = np.concatenate([structure.Q.basis, structure.Q.offset[None]])
        self.R_cols = np.concatenate([structure.R.basis, structure.R.offset[None]])
        obs = pattern.observed[None] if pattern.observed.ndim == 2 else pattern.observed
        self.leaders = obs[np.array([members[0] for members in _pattern_groups(obs)])]
        self.e = self.filter()

    def filter(self, steps: int | None = None) -> np.ndarray:
        """``gapped_innovations`` on the log (its first ``steps`` steps if given)."""
        pattern, u = self.pattern, self.u
        if steps is not None:
            cut = (..., slice(0, steps), slice(None))
            pattern = ObservedPattern(pattern.observed[cut], pattern.filled[cut])
            u = u[cut]
        with one_blas_thread():
            return gapped_innovations(self.model, pattern, self.gain, u, self.start)

    def lag_sums(self) -> Any:
        with one_blas_thread():
            return masked_lag_sums(
                self.e, self.pattern.observed, self.lags, self.burn, self.n_batches
            )

    def design(self, steps: int | None = None) -> np.ndarray:
        """``expected_lag_sums`` on the log's pattern (its first ``steps`` steps if given)."""
        obs = self.leaders if steps is None else self.leaders[:, :steps]
        with one_blas_thread():
            return expected_lag_sums(
                self.model, self.gain, obs, self.Q_cols, self.R_cols, self.lags, self.burn
            )


def timed(
    calls: tuple[Callable[[], Any], ...], repeats: int
) -> tuple[list[float], list[float], float]:
    """Best wall and best CPU time of each call over ``repeats`` rounds that run every call
    once, and the calling thread's CPU time over the wall time of the whole loop (below 1:
    it waited for a core). The CPU times (of this thread: every call runs on one BLAS
    thread) are what a quiet machine would give; the shares are computed from them."""
    wall = [float("inf")] * len(calls)
    cpu = [float("inf")] * len(calls)
    w0, c0 = time.perf_counter(), time.thread_time()
    for _ in range(repeats):
        for k, call in enumerate(calls):
            t0, t1 = time.perf_counter(), time.thread_time()
            call()
            cpu[k] = min(cpu[k], time.thread_time() - t1)
            wall[k] = min(wall[k], time.perf_counter() - t0)
    share = (time.thread_time() - c0) / max(time.perf_counter() - w0, 1e-12)
    return wall, cpu, share


#: The timed calls of a gapped row, in order.
PARTS = ("gap_free", "gapped", "filter", "design", "lag_sums", "filter_tenth", "design_tenth")


def breakdown(
    parts: GappedParts,
    estimate: Callable[[np.ndarray], Any],
    z: np.ndarray,
    zg: np.ndarray,
    repeats: int,
) -> dict[str, Any]:
    """Time the gap-free and gapped estimates and the gapped path's parts side by side."""
    tenth = z.shape[-2] // 10
    calls = (
        lambda: estimate(z),
        lambda: estimate(zg),
        parts.filter,
        parts.design,
        parts.lag_sums,
        lambda: parts.filter(tenth),
        lambda: parts.design(tenth),
    )
    wall, cpu, share = timed(calls, repeats)
    w, c = dict(zip(PARTS, wall, strict=True)), dict(zip(PARTS, cpu, strict=True))
    rest = c["gapped"] - c["filter"] - c["design"]
    return {
        "seconds": {k: w[k] for k in PARTS},
        "cpu_seconds": {k: c[k] for k in PARTS},
        "vs_gap_free": w["gapped"] / w["gap_free"],
        "vs_gap_free_cpu": c["gapped"] / c["gap_free"],
        "rest_cpu_seconds": rest,
        "share_filter": c["filter"] / c["gapped"],
        "share_design": c["design"] / c["gapped"],
        "share_rest": rest / c["gapped"],
        "share_lag_sums": c["lag_sums"] / c["gapped"],
        "filter_growth_10x": c["filter"] / c["filter_tenth"],
        "design_growth_10x": c["design"] / c["design_tenth"],
        "cpu_share": share,
    }


def single_log(n_samples: int, repeats: int) -> dict[str, Any]:
    """The seven patterns on one log of the n = 4, p = 2 model."""
    model = LinearModel(F, H)
    gain = steady_state_gain(model, Q_TRUE, R_TRUE).filter_gain
    z = simulate(model, Q_TRUE, R_TRUE, n_samples, rng=11)
    rng = np.random.default_rng(12)

    def estimate(data: np.ndarray) -> Any:
        with quiet():
            return estimate_cm(model, data, filter_gain=gain, structure=STRUCTURE)

    gap_free = estimate(z)
    truth = truth_of(tuple(gap_free.parameter_names), Q_TRUE, R_TRUE)
    rows: dict[str, Any] = {}
    for label, missing in missing_patterns(n_samples, rng).items():
        zg = np.where(missing, np.nan, z)
        est = estimate(zg)
        se = np.asarray(est.standard_errors)
        errors = np.abs(np.asarray(est.theta) - truth) / se
        worst = int(np.argmax(errors))
        row: dict[str, Any] = {
            "missing_entries": int(missing.sum()),
            "missing_share": float(missing.mean()),
            "n_lags": int(est.n_lags),
            "burn_in": int(est.burn_in),
            "theta": np.asarray(est.theta).tolist(),
            "standard_errors": se.tolist(),
            "max_error_in_se": float(errors[worst]),
            "worst_parameter": est.parameter_names[worst],
            "constraint_active": bool(np.any(est.constraint_active)),
        }
        if not missing.any():
            wall, cpu, share = timed((lambda: estimate(z),), repeats)
            row |= {
                "seconds": {"gap_free": wall[0]},
                "cpu_seconds": {"gap_free": cpu[0]},
                "cpu_share": share,
            }
            rows[label] = row
            continue
        row |= breakdown(GappedParts(model, zg, gain, est), estimate, z, zg, repeats)
        if label in RANDOM_10:
            row["target"] = "<= 5x gap-free"
            row["target_met"] = row["vs_gap_free_cpu"] <= TARGETS["random_10_percent_vs_gap_free"]
            row["target_met_wall"] = row["vs_gap_free"] <= TARGETS["random_10_percent_vs_gap_free"]
        elif label in PERIODIC:
            row["target"] = "design grows < 3.2x for a 10x log, <= 5x gap-free"
            row["target_met"] = (
                row["design_growth_10x"] < TARGETS["periodic_design_growth_for_10x_log"]
                and row["vs_gap_free_cpu"] <= TARGETS["random_10_percent_vs_gap_free"]
            )
        rows[label] = row
    return {"n_samples": n_samples, "repeats": repeats, "truth": truth.tolist(), "rows": rows}


def batched(n_runs: int, n_samples: int, repeats: int) -> dict[str, Any]:
    """Scalar logs, each with its own 10 % of steps missing, against the same logs gap-free."""
    model = LinearModel([[0.9]], [[1.0]])
    gain = np.array([[0.2]])
    Q, R = np.array([[0.5]]), np.array([[1.0]])
    z = simulate(model, Q, R, n_samples, n_runs=n_runs, rng=21)
    missing = np.random.default_rng(22).random(z.shape) < 0.1
    zg = np.where(missing, np.nan, z)

    def estimate(data: np.ndarray) -> Any:
        with quiet():
            return estimate_cm(model, data, filter_gain=gain)

    est, free = estimate(zg), estimate(z)
    parts = GappedParts(model, zg, gain, est)
    truth = truth_of(tuple(est.parameter_names), Q, R)

    def sanity(e: Any) -> dict[str, Any]:
        theta = np.asarray(e.theta)
        sd = theta.std(axis=0, ddof=1)
        bias = (theta.mean(axis=0) - truth) / (sd / np.sqrt(n_runs))
        se = np.asarray(e.standard_errors)
        return {
            "mean": theta.mean(axis=0).tolist(),
            "bias_in_se_of_mean": bias.tolist(),
            "max_abs_bias_in_se_of_mean": float(np.max(np.abs(bias))),
            "mean_se_over_sd": (np.nanmean(se, axis=0) / sd).tolist(),
            "se_of_ratio": float(np.sqrt(1.0 / (2 * (n_runs - 1)))),
        }

    return {
        "n_runs": n_runs,
        "n_samples": n_samples,
        "repeats": repeats,
        "missing_share": float(missing.mean()),
        "distinct_patterns": int(parts.leaders.shape[0]),
        **breakdown(parts, estimate, z, zg, repeats),
        "gapped": sanity(est),
        "gap_free": sanity(free),
    }


def run(quick: bool = False) -> dict[str, Any]:
    repeats = 3 if quick else 5
    load_before = os.getloadavg()
    result = {
        "targets": TARGETS,
        "single": single_log(10**4 if quick else 10**5, repeats),
        "batch": batched(400, 2000, 2 if quick else repeats),
    }
    return result | {
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
    }


def _mark(ok: bool) -> str:
    return "met" if ok else "**missed**"


def _parts(r: dict[str, Any]) -> str:
    c = r["cpu_seconds"]
    return (
        f"| {c['filter']:.4f} ({100 * r['share_filter']:.0f} %) "
        f"| {c['design']:.4f} ({100 * r['share_design']:.0f} %) "
        f"| {r['rest_cpu_seconds']:.4f} ({100 * r['share_rest']:.0f} %; lag sums "
        f"{100 * r['share_lag_sums']:.0f} %) "
        f"| {r['filter_growth_10x']:.1f}x, {r['design_growth_10x']:.1f}x "
    )


def markdown(result: dict[str, Any]) -> str:
    s = result["single"]
    lines = [
        f"### One log (n = 4, p = 2, diagonal Q, full R, fixed gain), N = {s['n_samples']:.0e}",
        "",
        "| pattern | missing | gap-free | gapped | ratio (CPU) | (a) filter | (b) design "
        "| (c) rest | filter, design: N/10 -> N | max err/SE | CPU share | target |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in s["rows"].items():
        err = f"{r['max_error_in_se']:.1f} ({r['worst_parameter']})"
        if r["constraint_active"]:
            err += ", PSD constraint active"
        if "gapped" not in r["seconds"]:
            lines.append(
                f"| {label} | 0 % | {r['seconds']['gap_free']:.4f} s | - | 1.0x | | | | "
                f"| {err} | {r['cpu_share']:.2f} | |"
            )
            continue
        target = f"{r['target']}: {_mark(r['target_met'])}" if "target" in r else ""
        w = r["seconds"]
        lines.append(
            f"| {label} | {100 * r['missing_share']:.1f} % | {w['gap_free']:.4f} s "
            f"| {w['gapped']:.4f} s | {r['vs_gap_free']:.1f}x ({r['vs_gap_free_cpu']:.1f}x) "
            + _parts(r)
            + f"| {err} | {r['cpu_share']:.2f} | {target} |"
        )
    b = result["batch"]
    w = b["seconds"]
    lines += [
        "",
        f"### Batch: {b['n_runs']} scalar logs of N = {b['n_samples']}, "
        f"{100 * b['missing_share']:.1f} % of steps missing at random per log "
        f"({b['distinct_patterns']} distinct patterns)",
        "",
        "| gap-free | gapped | ratio (CPU) | (a) filter | (b) design | (c) rest "
        "| filter, design: N/10 -> N | CPU share |",
        "|---|---|---|---|---|---|---|---|",
        f"| {w['gap_free']:.4f} s | {w['gapped']:.4f} s | {b['vs_gap_free']:.1f}x "
        f"({b['vs_gap_free_cpu']:.1f}x) " + _parts(b) + f"| {b['cpu_share']:.2f} |",
        "",
        "| batch | mean Q | mean R | bias Q, R (SE of mean) | mean SE / SD, Q and R |",
        "|---|---|---|---|---|",
    ]
    for name, r in (("gapped", b["gapped"]), ("gap-free", b["gap_free"])):
        lines.append(
            f"| {name} | {r['mean'][0]:.4f} | {r['mean'][1]:.4f} "
            f"| {r['bias_in_se_of_mean'][0]:+.1f}, {r['bias_in_se_of_mean'][1]:+.1f} "
            f"| {r['mean_se_over_sd'][0]:.2f}, {r['mean_se_over_sd'][1]:.2f} "
            f"(± {r['se_of_ratio']:.2f}) |"
        )
    before, after = result["load_average_before"], result["load_average_after"]
    lines += [
        "",
        f"Wall times: best of {s['repeats']} interleaved rounds (batch: {b['repeats']}); "
        "the ratio in parentheses and the parts (a)-(c) are best CPU times of the timing "
        "thread (every call runs on one BLAS thread), with their shares of the gapped "
        "estimate's CPU time; (c) is that time minus (a) and (b) and contains the lag sums "
        "over the observed pairs. 'N/10 -> N': the time of the filter and of the design on "
        "the whole log over their time on its first tenth (10x: work per sample). "
        "'max err/SE': the largest |theta - truth| / standard error. Load average (1 min) "
        f"{before[0]:.2f} before, {after[0]:.2f} after, on {result['cpu_count']} cores; "
        "CPU share: the timing thread's CPU time over wall time while the row was timed "
        "(1.0: a core to itself).",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown(run()))
