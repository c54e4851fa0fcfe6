"""Run the benchmarks: ``python benchmarks/run.py [--quick|--full] [--out DIR]``.

Writes ``DIR/<name>.json`` and ``DIR/<name>.md`` per benchmark and prints the
Markdown tables. ``--quick`` (under a minute) is smoke-tested in CI; the
figures quoted in the docs come from the default run, and ``--full`` adds the
large cases of the benchmarks that have them (``dask``: a 3.2 GB log out of
core and a fleet of 10^4 logs).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from inspect import signature
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_accuracy
import bench_cm
import bench_dask
import bench_floor
import bench_gaps
import bench_mle
import bench_nonlinear
import bench_peers
import bench_scale
import bench_threeom
import bench_tuning
import floor_design
import floor_psd
import floor_threeom

BENCHMARKS = {
    "cm_core": bench_cm,
    "threeom": bench_threeom,
    "accuracy": bench_accuracy,
    "peers": bench_peers,
    "scale": bench_scale,
    "tuning": bench_tuning,
    "floor": bench_floor,
    "mle": bench_mle,
    "floor_threeom": floor_threeom,
    "floor_design": floor_design,
    "floor_psd": floor_psd,
    "gaps": bench_gaps,
    "dask": bench_dask,
    "nonlinear": bench_nonlinear,
}


def machine() -> dict[str, object]:
    """What the numbers were measured on."""
    import os

    import numpy as np
    import scipy

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="small sizes, under a minute")
    mode.add_argument("--full", action="store_true", help="the default sizes, plus the large cases")
    parser.add_argument(
        "--out", default=str(Path(__file__).resolve().parent / "results"), help="output folder"
    )
    parser.add_argument(
        "--only", choices=sorted(BENCHMARKS), action="append", help="run only these"
    )
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.only or BENCHMARKS:
        module = BENCHMARKS[name]
        t0 = time.perf_counter()
        large = {"full": True} if args.full and "full" in signature(module.run).parameters else {}
        result = module.run(quick=args.quick, **large)
        payload = {
            "benchmark": name,
            "mode": "quick" if args.quick else ("full, large cases" if large else "full"),
            "machine": machine(),
            "wall_seconds": time.perf_counter() - t0,
            "result": result,
        }
        (out / f"{name}.json").write_text(json.dumps(payload, indent=2) + "\n")
        if hasattr(module, "figure"):
            payload["figure"] = str(module.figure(result, out / f"{name}.png"))
            (out / f"{name}.json").write_text(json.dumps(payload, indent=2) + "\n")
        table = module.markdown(result)
        (out / f"{name}.md").write_text(table + "\n")
        print(f"## {name} ({payload['mode']}, {payload['wall_seconds']:.1f} s)\n\n{table}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
