"""CM on dask arrays and the exact time-parallel split: equal to in-memory CM.

Every check compares with the in-memory estimate (or the sequential stream) of the same
data to 1e-10 relative: the split is exact, so anything looser would hide a bug.
"""

from __future__ import annotations

import itertools
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from filterpy_noisecov import (
    CMStatistics,
    LinearModel,
    dask_log,
    estimate,
    estimate_cm,
    simulate,
)
from filterpy_noisecov.estimators._statistics import _Config
from filterpy_noisecov.estimators._time_split import boundary_states, zero_start_end
from filterpy_noisecov.exceptions import DataError, DimensionError, FileFormatError, ModelError

da = pytest.importorskip("dask.array")
dask = pytest.importorskip("dask")

RTOL = 1e-10
MODEL = LinearModel([[0.9, 0.1], [0.0, 0.8]], np.eye(2))
Q, R = np.diag([0.5, 0.3]), np.diag([1.0, 0.4])
GUESS = {"Q0": np.eye(2), "R0": np.eye(2)}


def _log(n: int, seed: int, model: LinearModel = MODEL, **kw: object) -> np.ndarray:
    return np.asarray(simulate(model, Q, R, n, rng=seed, **kw))


def _close(a: object, b: object) -> None:
    a, b = np.asarray(a), np.asarray(b)
    scale = max(float(np.max(np.abs(b))), 1e-300)
    assert np.max(np.abs(a - b)) <= RTOL * scale, np.max(np.abs(a - b)) / scale


def _same_estimate(got: object, want: object) -> None:
    for name in ("Q", "R", "theta", "parameter_covariance"):
        _close(getattr(got, name), getattr(want, name))
    assert got.n_samples == want.n_samples and got.burn_in == want.burn_in


def _random_chunks(n: int, rng: np.random.Generator, smallest: int = 1) -> tuple[int, ...]:
    cuts = np.sort(rng.choice(np.arange(smallest, n - smallest), size=9, replace=False))
    return tuple(int(c) for c in np.diff(np.concatenate([[0], cuts, [n]])))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_time_chunked_log_equals_in_memory_cm(seed):
    z = _log(6000, seed)
    chunks = _random_chunks(z.shape[0], np.random.default_rng(seed))
    want = estimate_cm(MODEL, z, **GUESS)
    got = estimate(MODEL, da.from_array(z, chunks=(chunks, 2)), **GUESS)
    _same_estimate(got, want)


def test_chunks_shorter_than_the_lags_and_the_filter_memory():
    z = _log(3000, 4)
    want = estimate_cm(MODEL, z, **GUESS, n_lags=12)
    got = estimate(MODEL, da.from_array(z, chunks=(5, 2)), **GUESS, n_lags=12)
    _same_estimate(got, want)


def test_refinement_inputs_and_x0_on_dask():
    model = LinearModel([[0.95]], [[1.0]], B=[[0.5]])
    u = np.sin(np.arange(4000) / 30.0)[:, None]
    z = np.asarray(simulate(model, 0.2, 1.0, 4000, inputs=u, x0=[3.0], rng=5))
    kw = {"Q0": 1.0, "R0": 1.0, "refine": True, "x0": [3.0]}
    want = estimate_cm(model, z, inputs=u, **kw)
    got = estimate(model, da.from_array(z, chunks=(700, 1)), inputs=u, **kw)
    _same_estimate(got, want)
    got2 = estimate(
        model, da.from_array(z, chunks=(700, 1)), inputs=da.from_array(u, chunks=(333, 1)), **kw
    )
    _same_estimate(got2, want)


def test_boundary_states_are_the_sequential_filter_states():
    z = _log(500, 6)
    L = np.array([[0.3, 0.0], [0.0, 0.2]])
    stats = CMStatistics(MODEL, filter_gain=L)
    config: _Config = stats._config
    lengths = [3, 40, 1, 200, 256]
    bounds = np.cumsum([0, *lengths])
    u = np.zeros((500, 0))
    ends = [zero_start_end(config, z[a:b], u[a:b]) for a, b in itertools.pairwise(bounds)]
    x0 = np.array([1.0, -2.0])
    states = boundary_states(config, x0, ends, lengths)
    Fbar = MODEL.F - MODEL.F @ L @ MODEL.H
    x, want = x0.copy(), []
    for k in range(500):
        if k in bounds:
            want.append(x.copy())
        x = Fbar @ x + MODEL.F @ L @ z[k]
    for got, expected in zip(states, want, strict=True):
        _close(got, expected)


def test_streamed_dask_chunks_equal_the_sequential_stream():
    z = _log(8000, 7)
    L = [[0.3, 0.0], [0.0, 0.3]]
    rng = np.random.default_rng(7)
    sequential = CMStatistics(MODEL, filter_gain=L)
    sequential.update(z)
    mixed = CMStatistics(MODEL, filter_gain=L)
    mixed.update(z[:1234])  # an open log with its own batches and tail, continued by dask
    rest = z[1234:]
    mixed.update(da.from_array(rest, chunks=(_random_chunks(rest.shape[0], rng), 2)))
    _same_estimate(mixed.estimate(), sequential.estimate())
    assert mixed.n_samples == sequential.n_samples
    # the batch sums (batch-means errors once gapped logs join) sit on the same grid
    got, want = mixed._log, sequential._log
    assert got.batch_length == want.batch_length
    _close(got.batch_sums, want.batch_sums)
    _close(got.batch_counts, want.batch_counts)
    _close(got.tail_e, want.tail_e)
    _close(got.x, want.x)


def test_merged_dask_accumulators_equal_the_pooled_fleet():
    L = [[0.3, 0.0], [0.0, 0.3]]
    logs = [_log(n, 10 + i) for i, n in enumerate([2500, 4000, 3100])]
    parts = []
    for log in logs:
        stats = CMStatistics(MODEL, filter_gain=L, burn_in=40)
        stats.update(da.from_array(log, chunks=(900, 2)))
        parts.append(stats)
    merged = parts[0].merge(parts[1]).merge(parts[2])
    want = estimate_cm(MODEL, logs, filter_gain=L, burn_in=40)
    _same_estimate(merged.estimate(), want)


def test_fleet_of_dask_logs_equals_the_in_memory_fleet_with_per_log():
    logs = [_log(n, 20 + i) for i, n in enumerate([1800, 5200, 3000])]
    want = estimate(MODEL, logs, **GUESS, per_log=True)
    got = estimate(MODEL, [da.from_array(z, chunks=(1000, 2)) for z in logs], **GUESS, per_log=True)
    _same_estimate(got, want)
    for g, w in zip(got.per_log, want.per_log, strict=True):
        _same_estimate(g, w)


def test_a_log_with_gaps_streams_in_order_and_matches():
    z = _log(6000, 8)
    z[1000:1080] = np.nan
    z[3000:3500:7, 1] = np.nan
    L = [[0.3, 0.0], [0.0, 0.3]]
    sequential = CMStatistics(MODEL, filter_gain=L)
    sequential.update(z)
    streamed = CMStatistics(MODEL, filter_gain=L)
    streamed.update(da.from_array(z, chunks=(1100, 2)))
    _same_estimate(streamed.estimate(), sequential.estimate())
    pooled = estimate(MODEL, [da.from_array(z, chunks=(1100, 2))], filter_gain=L, burn_in=50)
    _same_estimate(pooled, estimate_cm(MODEL, [z], filter_gain=L, burn_in=50))


def test_runs_chunked_batch_gives_the_per_run_estimates():
    z = np.asarray(simulate(MODEL, Q, R, 1500, n_runs=5, rng=9))
    want = estimate(MODEL, z, **GUESS)
    got = estimate(MODEL, da.from_array(z, chunks=(2, 500, 2)), **GUESS)
    assert got.Q.shape == (5, 2, 2)
    _same_estimate(got, want)


def test_local_cluster_with_two_workers_equals_in_memory():
    distributed = pytest.importorskip("distributed")
    z = _log(5000, 11)
    want = estimate_cm(MODEL, z, **GUESS)
    logs = [_log(int(n), 40 + i) for i, n in enumerate(np.linspace(300, 1500, 30))]
    want_fleet = estimate(MODEL, logs, **GUESS, per_log=True)
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        got = estimate(MODEL, da.from_array(z, chunks=(800, 2)), **GUESS)
        held = client.persist([da.from_array(log, chunks=log.shape) for log in logs])
        distributed.wait(held)  # logs on both workers: grouped where they sit
        got_fleet = estimate(MODEL, held, **GUESS, per_log=True)
    _same_estimate(got, want)
    _same_estimate(got_fleet, want_fleet)
    for g, w in zip(got_fleet.per_log, want_fleet.per_log, strict=True):
        _same_estimate(g, w)


def test_processes_scheduler_equals_in_memory():
    z = _log(4000, 12)
    want = estimate_cm(MODEL, z, **GUESS)
    with dask.config.set(scheduler="processes", num_workers=2):
        got = estimate(MODEL, da.from_array(z, chunks=(1000, 2)), **GUESS)
    _same_estimate(got, want)


def test_npy_memory_map_and_zarr_out_of_core(tmp_path):
    z = _log(5000, 13)
    want = estimate_cm(MODEL, z, **GUESS)
    np.save(tmp_path / "log.npy", z)
    lazy = dask_log(tmp_path / "log.npy", chunk_rows=1024)
    assert lazy.numblocks == (5, 1)
    _same_estimate(estimate(MODEL, lazy, **GUESS), want)
    zarr = pytest.importorskip("zarr")
    store = zarr.open(str(tmp_path / "log.zarr"), mode="w", shape=z.shape, chunks=(777, 2))
    store[:] = z
    _same_estimate(estimate(MODEL, dask_log(tmp_path / "log.zarr"), **GUESS), want)
    with pytest.raises(FileFormatError, match="does not exist"):
        dask_log(tmp_path / "missing.npy")


def test_dask_log_of_a_large_npy_holds_no_copy(tmp_path):
    n = 1_000_000  # 16 MB on disk
    np.save(tmp_path / "big.npy", _log(n, 18))
    tracemalloc.start()
    try:
        lazy = dask_log(tmp_path / "big.npy", chunk_rows=2**16)
        built = tracemalloc.get_traced_memory()[0]
        with dask.config.set(scheduler="synchronous"):
            est = estimate(MODEL, lazy, **GUESS)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert built < 2**20, built  # no copy of the 16 MB log when the graph is built
    assert peak < 8 * 2**20, peak  # a few 1 MiB chunks at a time
    assert est.n_samples == n


def test_bad_dask_input_is_refused_with_the_fix():
    z = _log(3000, 14)
    with pytest.raises(DimensionError, match=r"shape \(3000, 3\).*\(n_samples, 2\)"):
        estimate(MODEL, da.from_array(np.hstack([z, z[:, :1]]), chunks=(1000, 3)), **GUESS)
    bad = _log(10_000, 15)
    bad[8500, 0] = np.inf
    with pytest.raises(DataError, match=r"measurements\[8000:9000\]"):
        estimate(MODEL, da.from_array(bad, chunks=(1000, 2)), **GUESS)
    bad[100, 1] = -np.inf  # among the rows read first
    with pytest.raises(DataError, match=r"measurements\[:4096\]"):
        estimate(MODEL, da.from_array(bad, chunks=(1000, 2)), **GUESS)
    with pytest.raises(DataError, match="x0 puts the first innovation"):
        estimate(MODEL, da.from_array(z, chunks=(1000, 2)), **GUESS, x0=[1e12, 0.0])


def test_a_dead_sensor_is_named_by_its_log():
    logs = [_log(800, 50), _log(900, 51), _log(700, 52)]
    logs[1][:, 1] = 3.0
    with pytest.raises(DataError, match=r"output 1 of measurements\[1\] is constant \(3\)"):
        estimate(MODEL, [da.from_array(z, chunks=z.shape) for z in logs], **GUESS)
    with pytest.raises(DataError, match=r"output 1 of measurements\[1\] is constant"):
        estimate(MODEL, [da.from_array(z, chunks=(300, 2)) for z in logs], **GUESS)


@pytest.mark.parametrize("method", ["mle", "threeom"])
def test_other_methods_refuse_dask_with_the_fix(method):
    lazy = da.from_array(_log(500, 17), chunks=(100, 2))
    with pytest.raises(ModelError, match=r"method='cm'.*numpy.asarray"):
        estimate(MODEL, lazy, method=method, **GUESS)


def test_the_core_does_not_import_dask():
    code = (
        "import sys, numpy as np\n"
        "from filterpy_noisecov import LinearModel, simulate, estimate, CMStatistics\n"
        "m = LinearModel([[0.9]], [[1.0]])\n"
        "z = simulate(m, 0.5, 1.0, 2000, rng=0)\n"
        "estimate(m, z, Q0=1.0, R0=1.0); estimate(m, [z, z[:900]], Q0=1.0, R0=1.0)\n"
        "s = CMStatistics(m, filter_gain=[[0.2]]); s.update(z); s.estimate()\n"
        "assert 'dask' not in sys.modules, sorted(k for k in sys.modules if 'dask' in k)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("per_log", [False, True])
def test_mixed_fleet_of_grouped_chunked_and_gapped_logs(per_log):
    rng = np.random.default_rng(16)
    logs = [_log(int(n), 30 + i) for i, n in enumerate(rng.integers(300, 2000, size=12))]
    logs[3][100:130] = np.nan  # a gap in a single-chunk log (grouped)
    logs[7][50:60, 0] = np.nan  # and in a chunked one (streamed in order)
    chunked = {5, 7, 9}
    given = [
        da.from_array(z, chunks=(250 if i in chunked else z.shape[0], 2))
        for i, z in enumerate(logs)
    ]
    L = [[0.3, 0.0], [0.0, 0.3]]
    kw = {"filter_gain": L, "burn_in": 30, "n_lags": 4, "per_log": per_log}
    want = estimate(MODEL, logs, **kw)
    got = estimate(MODEL, given, **kw)
    _same_estimate(got, want)
    if per_log:
        assert len(got.per_log) == len(logs)
        for g, w in zip(got.per_log, want.per_log, strict=True):
            _same_estimate(g, w)
