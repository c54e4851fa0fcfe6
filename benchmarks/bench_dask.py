"""Beyond one machine's memory: CM on Dask, out of core, and on a fleet of logs.

* **Equality**: the same log estimated in memory, on dask (threads; a two-worker
  ``LocalCluster``), by an accumulator fed random chunk sizes, by merged accumulators
  (one per half, in the pooled-fleet sense) and by the time-parallel split: largest
  relative difference of ``Q``, ``R`` and the parameter covariance.
* **Out of core**: one log of ``N`` samples, ``p = 2``, ``n = 4`` (``--full``: 2e8, 3.2 GB;
  default 2e7) written to ``.npy`` and Zarr, then estimated by ``noisecov estimate``'s
  streaming reader (``streamed_cm``) and by ``estimate`` on ``dask.array`` views, with the
  heap peak (tracemalloc), the anonymous resident memory at three points of the stream
  (before and after for dask; ``dask_log`` reads the ``.npy`` per chunk: Dask's own
  ``from_array`` of a ``numpy.memmap`` copies the whole file into memory),
  and the throughput against the in-memory kernel on an in-memory log of 2e7 samples,
  measured in the same process. The file sits in the page cache right after writing it
  (24 GiB of RAM): the figures are for cached reads, not for a cold disk.
* **Fleet**: ``n_logs`` logs of random lengths (``--full``: 10^4 of 10^3-10^5), generated
  and held on the workers, pooled on a ``LocalCluster`` of 1 and of ``cores`` workers
  (one thread each); scaling efficiency ``t_1 / (workers t_w)`` and the pooled estimate
  against the truth in standard errors.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
import tracemalloc
import warnings
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from allocator import DEFAULT, RAISED, environment

from filterpy_noisecov import (
    CMStatistics,
    LinearModel,
    NoiseStructure,
    dask_log,
    estimate,
    estimate_cm,
    simulate,
    steady_state_gain,
)
from filterpy_noisecov._stream_files import open_streamed_log, streamed_cm
from filterpy_noisecov.testing.strategies import build_stable_matrix

STRUCTURE = NoiseStructure(Q="diagonal", R="diagonal")


def _model() -> tuple[LinearModel, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    H = rng.standard_normal((2, 4))
    H /= np.linalg.norm(H, axis=1, keepdims=True)
    model = LinearModel(build_stable_matrix(rng, 4, 0.9), H)
    Q, R = np.diag(rng.uniform(0.1, 1.0, 4)), np.diag(rng.uniform(0.2, 1.0, 2))
    L = steady_state_gain(model, np.eye(4), np.eye(2)).filter_gain
    return model, Q, R, L


def _relative(a: Any, b: Any) -> float:
    out = 0.0
    for name in ("Q", "R", "parameter_covariance"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        out = max(out, float(np.max(np.abs(x - y)) / max(np.max(np.abs(y)), 1e-300)))
    return out


def equality(n_samples: int) -> dict[str, float]:
    import dask.array as da
    import distributed

    model, Q, R, L = _model()
    z = np.asarray(simulate(model, Q, R, n_samples, rng=2))
    kw = {"filter_gain": L, "structure": STRUCTURE}
    want = estimate_cm(model, z, **kw)
    rng = np.random.default_rng(3)
    cuts = np.sort(rng.choice(np.arange(1, n_samples), size=30, replace=False))
    chunks = tuple(int(c) for c in np.diff(np.concatenate([[0], cuts, [n_samples]])))
    dz = da.from_array(z, chunks=(chunks, 2))
    out = {"dask threads, 31 random chunks": _relative(estimate(model, dz, **kw), want)}
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as cluster,
        distributed.Client(cluster),
    ):
        out["LocalCluster, 2 workers"] = _relative(estimate(model, dz, **kw), want)
    stats = CMStatistics(model, filter_gain=L, burn_in=want.burn_in, structure=STRUCTURE)
    for a, b in zip((0, *cuts), (*cuts, n_samples), strict=True):
        stats.update(z[a:b])
    out["accumulator, 31 random chunks"] = _relative(stats.estimate(), want)
    half = n_samples // 2
    parts = []
    for log in (z[:half], z[half:]):
        part = CMStatistics(model, filter_gain=L, burn_in=want.burn_in, structure=STRUCTURE)
        part.update(log)
        parts.append(part)
    pooled = estimate_cm(model, [z[:half], z[half:]], burn_in=want.burn_in, **kw)
    out["merged accumulators vs pooled fleet"] = _relative(
        parts[0].merge(parts[1]).estimate(), pooled
    )
    return out


def _anon_mib() -> float:
    """Anonymous resident memory of this process (MiB): not the file's mapped pages."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _write_log(path: Path, model: LinearModel, Q: np.ndarray, R: np.ndarray, n: int) -> None:
    """A log of ``n`` samples written in stretches of 10^6 (each simulated on its own: the
    seams are one sample in 10^6, immaterial to the statistics timed here)."""
    out = np.lib.format.open_memmap(path, mode="w+", dtype=np.float64, shape=(n, 2))
    step = 10**6
    for i, a in enumerate(range(0, n, step)):
        b = min(a + step, n)
        out[a:b] = simulate(model, Q, R, b - a, rng=100 + i)
    out.flush()
    del out


def out_of_core(n_samples: int) -> dict[str, Any]:
    import zarr

    model, Q, R, L = _model()
    base_n = min(n_samples, 2 * 10**7)
    z = np.asarray(simulate(model, Q, R, base_n, rng=4))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a warm-up on a short stretch: its notes are no news
        estimate_cm(model, z[:10_000], filter_gain=L, structure=STRUCTURE)
    t0 = time.perf_counter()
    estimate_cm(model, z, filter_gain=L, structure=STRUCTURE)
    in_memory = base_n / (time.perf_counter() - t0)
    del z
    folder = Path(tempfile.mkdtemp(prefix="noisecov-ooc-"))
    rows: dict[str, Any] = {"n_samples": n_samples, "in-memory samples/s": in_memory}
    try:
        path = folder / "log.npy"
        t0 = time.perf_counter()
        _write_log(path, model, Q, R, n_samples)
        rows["write .npy (s)"] = time.perf_counter() - t0
        log = open_streamed_log(path, model)
        anon: list[float] = []

        def progress(done: int, total: int, label: str) -> None:
            if len(anon) < 3 and done >= (len(anon) + 1) * total // 3:
                anon.append(_anon_mib())

        t0 = time.perf_counter()
        est = streamed_cm(model, log, L, structure=STRUCTURE, progress=progress)
        seconds = time.perf_counter() - t0
        tracemalloc.start()
        streamed_cm(model, log, L, structure=STRUCTURE)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        rows["npy streamed"] = _row(seconds, n_samples, in_memory, peak, anon)
        rows["estimate vs truth (SE)"] = _z_scores(est, Q, R)
        timed = partial(_timed_estimate, model, L=L, base=in_memory)
        tenth = n_samples // 10  # first: resident memory must not grow with the log
        rows["npy on dask (threads), first tenth"] = timed(dask_log(path)[:tenth], n=tenth)
        rows["npy on dask (threads)"] = timed(dask_log(path), n=n_samples)
        mapped = np.load(path, mmap_mode="r")
        store = folder / "log.zarr"
        t0 = time.perf_counter()
        target = zarr.open(str(store), mode="w", shape=mapped.shape, chunks=(2**20, 2), dtype="f8")
        for a in range(0, n_samples, 2**22):
            target[a : a + 2**22] = mapped[a : a + 2**22]
        rows["write .zarr (s)"] = time.perf_counter() - t0
        del mapped
        rows["zarr on dask (threads)"] = timed(dask_log(store), n=n_samples)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return rows


def _timed_estimate(model: LinearModel, dz: Any, *, L: np.ndarray, n: int, base: float) -> Any:
    before = _anon_mib()
    t0 = time.perf_counter()
    estimate(model, dz, filter_gain=L, structure=STRUCTURE)
    seconds = time.perf_counter() - t0
    after = _anon_mib()
    tracemalloc.start()
    estimate(model, dz, filter_gain=L, structure=STRUCTURE)
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return _row(seconds, n, base, peak, [before, after])


def _row(seconds: float, n: int, base: float, peak: float, anon: list[float]) -> dict[str, Any]:
    rate = n / seconds
    return {
        "seconds": seconds,
        "samples/s": rate,
        "vs in-memory": rate / base,
        "heap peak (MiB)": peak,
        "anon RSS (MiB)": anon,
    }


def _z_scores(est: Any, Q: np.ndarray, R: np.ndarray) -> float:
    truth = np.concatenate([np.diag(Q), np.diag(R)])
    se = np.sqrt(np.diag(np.asarray(est.parameter_covariance)))
    return float(np.max(np.abs(np.asarray(est.theta) - truth) / se))


def _fleet_log(a: float, q: float, r: float, n: int, seed: int) -> np.ndarray:
    """``x[k+1] = a x[k] + w[k]``, ``z[k] = x[k] + v[k]`` from the stationary state, by one
    ``lfilter`` call (the fleet is large: ``simulate``'s generality costs 10x more here)."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(seed)
    w = rng.normal(0.0, np.sqrt(q), n)
    x0 = rng.normal(0.0, np.sqrt(q / (1.0 - a * a)))
    x = lfilter([0.0, 1.0], [1.0, -a], w, zi=[x0])[0]  # x[0] = x0, x[1] = a x0 + w[0]
    z = x + rng.normal(0.0, np.sqrt(r), n)
    return z[:, None]


def fleet(
    n_logs: int, shortest: int, longest: int, variables: dict[str, str | None] | None = None
) -> dict[str, Any]:
    """Pooled CM of ``n_logs`` logs persisted on a LocalCluster of 1 and ``cores`` workers
    (``variables``: the glibc allocator variables of the workers' environment, see
    ``allocator.py``; None leaves the environment as it is)."""
    with environment(variables or {}):
        return _fleet(n_logs, shortest, longest)


def _fleet(n_logs: int, shortest: int, longest: int) -> dict[str, Any]:
    import dask
    import dask.array as da
    import distributed

    model, q, r = LinearModel([[0.9]], [[1.0]]), 0.5, 1.0
    gain = [[0.3]]
    lengths = np.random.default_rng(5).integers(shortest, longest + 1, size=n_logs)
    cores = os.cpu_count() or 1
    out: dict[str, Any] = {"n_logs": n_logs, "n_samples": int(lengths.sum()), "cores": cores}
    times = {}
    for workers in sorted({1, cores}):
        with (
            distributed.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0"
            ) as cluster,
            distributed.Client(cluster) as client,
        ):
            make = dask.delayed(_fleet_log, pure=True)
            logs = [
                da.from_delayed(make(0.9, q, r, int(n), i), shape=(int(n), 1), dtype=float)
                for i, n in enumerate(lengths)
            ]
            logs = client.persist(logs)
            distributed.wait(logs)
            estimate(model, logs[:4], filter_gain=gain)  # workers warm
            best = np.inf
            for _ in range(2):
                t0 = time.perf_counter()
                est = estimate(model, logs, filter_gain=gain)
                best = min(best, time.perf_counter() - t0)
            times[workers] = best
            out[f"{workers} worker(s) (s)"] = best
    if cores > 1:
        out["scaling efficiency"] = times[1] / (cores * times[cores])
    se = np.sqrt(np.diag(np.asarray(est.parameter_covariance)))
    out["pooled Q, R"] = [float(est.Q[0, 0]), float(est.R[0, 0])]
    out["error / SE"] = (np.abs(np.asarray(est.theta) - [q, r]) / se).tolist()
    return out


def run(quick: bool = False, full: bool = False) -> dict[str, Any]:
    if quick:
        return {
            "equality": equality(20_000),
            "out_of_core": out_of_core(2 * 10**5),
            "fleet": fleet(100, 10**3, 5 * 10**3),
        }
    return {
        "equality": equality(10**6),
        "out_of_core": out_of_core(2 * 10**8 if full else 2 * 10**7),
        "fleet": fleet(10**4, 10**3, 10**5) if full else fleet(2000, 10**3, 10**4),
        "allocator": {
            "distributed's default": fleet(2000, 10**3, 10**5, DEFAULT),
            "glibc thresholds raised": fleet(2000, 10**3, 10**5, RAISED),
        },
    }


def markdown(result: dict[str, Any]) -> str:
    lines = ["| equality with in-memory CM | max relative difference |", "|---|---|"]
    lines += [f"| {k} | {v:.1e} |" for k, v in result["equality"].items()]
    ooc = result["out_of_core"]
    lines += [
        "",
        f"Out of core: {ooc['n_samples']:.3g} samples, p = 2, n = 4; in-memory kernel "
        f"{ooc['in-memory samples/s'] / 1e6:.1f} M samples/s; .npy written in "
        f"{ooc['write .npy (s)']:.1f} s, .zarr in {ooc['write .zarr (s)']:.1f} s; the streamed "
        f"estimate is {ooc['estimate vs truth (SE)']:.2f} SE from the truth at worst.",
        "",
        "| reader | seconds | M samples/s | vs in-memory | heap peak (MiB) | anon RSS (MiB) |",
        "|---|---|---|---|---|---|",
    ]
    readers = (
        "npy streamed",
        "npy on dask (threads), first tenth",
        "npy on dask (threads)",
        "zarr on dask (threads)",
    )
    for name in readers:
        row = ooc[name]
        anon = ", ".join(f"{a:.0f}" for a in row["anon RSS (MiB)"])
        lines.append(
            f"| {name} | {row['seconds']:.2f} | {row['samples/s'] / 1e6:.1f} | "
            f"{row['vs in-memory']:.2f} | {row['heap peak (MiB)']:.1f} | {anon} |"
        )
    fl = result["fleet"]
    lines += [
        "",
        f"Fleet: {fl['n_logs']} logs, {fl['n_samples']:.3g} samples, pooled on a LocalCluster "
        f"({fl['cores']} cores):",
        "",
        "| workers | seconds |",
        "|---|---|",
    ]
    lines += [f"| {k.split()[0]} | {v:.2f} |" for k, v in fl.items() if k.endswith("(s)")]
    if "scaling efficiency" in fl:
        lines.append(f"\nscaling efficiency {fl['scaling efficiency']:.2f} (target >= 0.7); ")
    lines.append(
        f"pooled Q {fl['pooled Q, R'][0]:.4f}, R {fl['pooled Q, R'][1]:.4f} (truth 0.5, 1.0): "
        + ", ".join(f"{e:.2f}" for e in fl["error / SE"])
        + " standard errors off"
    )
    if "allocator" in result:
        lines += [
            "",
            "Workers' allocator (2000 logs of 10^3-10^5 samples; distributed's default "
            "environment sets MALLOC_TRIM_THRESHOLD_=65536):",
            "",
            "| workers' environment | 1 worker (s) | 2 workers (s) | scaling efficiency |",
            "|---|---|---|---|",
        ]
        for label, row in result["allocator"].items():
            times = [v for k, v in row.items() if k.endswith("(s)")]
            lines.append(
                f"| {label} | {times[0]:.2f} | {times[-1]:.2f} "
                f"| {row.get('scaling efficiency', float('nan')):.2f} |"
            )
    return "\n".join(lines)
