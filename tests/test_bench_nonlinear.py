"""The nonlinear-tuning benchmark's quick mode runs and its rows count what they say:
every tune reports its filter passes, a vectorised tune needs fewer passes than the plain
one for the same parameter sets, and the plain passes are one per set (plus the two of
the before/after diagnostics)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_nonlinear


def test_quick_benchmark_rows_count_the_passes():
    result = bench_nonlinear.run(quick=True)
    rows = result["rows"]
    systems = {r["system"] for r in rows}
    assert systems == set(bench_nonlinear.SYSTEMS)
    for system in systems:
        by_path = {r["path"]: r for r in rows if r["system"] == system}
        assert set(by_path) == {"vectorised", "plain", "linear MLE (linearised model)"}
        fast, plain = by_path["vectorised"], by_path["plain"]
        assert plain["passes"] == plain["evaluations"] + 2
        assert fast["passes"] < plain["passes"] and fast["passes"] < fast["evaluations"]
        for r in by_path.values():
            assert r["passes"] > 0 and r["seconds"] > 0 and len(r["z_scores"]) == r["k"]
    table = bench_nonlinear.markdown(result)
    assert table.count("\n| pendulum UKF |") == 4 and table.count("\n| radar EKF |") == 4
