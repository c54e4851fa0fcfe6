"""Scale: time and peak memory versus N (one log) and versus n, for CM and 3-OM.

CM runs every size; 3-OM is a Python loop over samples (vectorised over runs,
not over time), so its times beyond 10^5 samples are extrapolated linearly
from the measured ones and marked so.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_cm import peak_memory

from filterpy_noisecov import (
    LinearModel,
    NoiseStructure,
    estimate_cm,
    estimate_threeom,
    simulate,
    steady_state_gain,
)
from filterpy_noisecov.testing.strategies import build_stable_matrix


def _model(n: int, p: int, seed: int) -> tuple[LinearModel, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    H = rng.standard_normal((p, n))
    H /= np.linalg.norm(H, axis=1, keepdims=True)
    return (
        LinearModel(build_stable_matrix(rng, n, 0.9), H),
        np.diag(rng.uniform(0.1, 1.0, n)),
        np.diag(rng.uniform(0.2, 1.0, p)),
    )


def _seconds(fn: Any) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def run(quick: bool = False) -> dict[str, Any]:
    model, Q, R = _model(4, 2, 1)
    L = steady_state_gain(model, np.eye(4), np.eye(2)).filter_gain
    s_diag = NoiseStructure(Q="diagonal", R="diagonal")
    sizes = [10**3, 10**4, 10**5] if quick else [10**3, 10**4, 10**5, 10**6, 10**7]
    threeom_max = 10**3 if quick else 10**5
    vs_n_samples = []
    for N in sizes:
        z = simulate(model, Q, R, N, rng=2)

        def cm(z: np.ndarray = z) -> Any:
            return estimate_cm(model, z, filter_gain=L, structure=s_diag)

        def threeom(z: np.ndarray = z) -> Any:
            return estimate_threeom(model, z, Q0=np.eye(4), R0=np.eye(2), structure=s_diag)

        row: dict[str, Any] = {
            "n_samples": N,
            "cm_seconds": min(_seconds(cm) for _ in range(3 if N < 10**6 else 1)),
            "cm_peak_mib": peak_memory(cm),
            "data_mib": z.nbytes / 2**20,
        }
        if N <= threeom_max:
            row |= {
                "threeom_seconds": _seconds(threeom),
                "threeom_peak_mib": peak_memory(threeom) if N == sizes[0] else None,
                "threeom_extrapolated": False,
            }
        vs_n_samples.append(row)
        del z
    measured = [r for r in vs_n_samples if "threeom_seconds" in r]
    per_sample = measured[-1]["threeom_seconds"] / measured[-1]["n_samples"]
    for r in vs_n_samples:
        if "threeom_seconds" not in r:
            r |= {
                "threeom_seconds": per_sample * r["n_samples"],
                "threeom_peak_mib": None,
                "threeom_extrapolated": True,
            }
    vs_states = []
    for n in (2, 4) if quick else (2, 4, 8, 16):
        m, Qn, Rn = _model(n, max(1, n // 2), n)
        N = 200 if quick else 2000
        z = simulate(m, Qn, Rn, N, rng=3)
        q0, r0 = np.eye(n), np.eye(max(1, n // 2))
        t3 = _seconds(
            lambda m=m, z=z, q0=q0, r0=r0: estimate_threeom(m, z, Q0=q0, R0=r0, structure=s_diag)
        )
        vs_states.append(
            {"n_states": n, "n_outputs": max(1, n // 2), "n_samples": N, "threeom_seconds": t3}
        )
    return {
        "model": "n = 4, p = 2, diagonal Q and R",
        "vs_n_samples": vs_n_samples,
        "threeom_vs_states": vs_states,
    }


def figure(result: dict[str, Any], path: Path) -> Path:
    from matplotlib.figure import Figure

    rows = result["vs_n_samples"]
    N = [r["n_samples"] for r in rows]
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    ax.loglog(N, [r["cm_seconds"] for r in rows], "o-", label="CM (one log)")
    measured = [r for r in rows if not r["threeom_extrapolated"]]
    ax.loglog(
        [r["n_samples"] for r in measured],
        [r["threeom_seconds"] for r in measured],
        "s-",
        label="3-OM (measured)",
    )
    extra = [r for r in rows if r["threeom_extrapolated"]]
    if extra:
        ax.loglog(
            [measured[-1]["n_samples"]] + [r["n_samples"] for r in extra],
            [measured[-1]["threeom_seconds"]] + [r["threeom_seconds"] for r in extra],
            "s:",
            color="tab:orange",
            label="3-OM (extrapolated, O(N))",
        )
    ax.set_xlabel("samples N")
    ax.set_ylabel("seconds")
    ax.set_title("Time versus log length (n = 4, p = 2)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"### Time and peak memory versus N ({result['model']})",
        "",
        "| N | CM time | CM peak memory | data | 3-OM time | 3-OM peak memory |",
        "|---|---|---|---|---|---|",
    ]
    for r in result["vs_n_samples"]:
        t3 = f"{r['threeom_seconds']:.2f} s" + (
            " (extrapolated)" if r["threeom_extrapolated"] else ""
        )
        m3 = "-" if r["threeom_peak_mib"] is None else f"{r['threeom_peak_mib']:.1f} MiB"
        lines.append(
            f"| {r['n_samples']} | {r['cm_seconds']:.3f} s | {r['cm_peak_mib']:.1f} MiB | "
            f"{r['data_mib']:.1f} MiB | {t3} | {m3} |"
        )
    lines += [
        "",
        "### 3-OM versus n (p = n/2, diagonal Q and R, one log)",
        "",
        "| n | p | N | time |",
        "|---|---|---|---|",
    ]
    for r in result["threeom_vs_states"]:
        lines.append(
            f"| {r['n_states']} | {r['n_outputs']} | {r['n_samples']} | "
            f"{r['threeom_seconds']:.2f} s |"
        )
    return "\n".join(lines)
