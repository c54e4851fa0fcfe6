"""Tutorial 3: reproduce the SYSID 2009 comparison (table and slide-17 figure).

Run: ``python docs/tutorials/tutorial3_sysid2009.py [FIGURE_DIR] [N_RUNS]``
(the paper used 10^4 runs; ``noisecov demo`` does the same from the shell).
"""

import sys
from pathlib import Path

from filterpy_noisecov._demo import format_seed_table, plot_slide17, run_seed_experiment

out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "figures"
runs = int(sys.argv[2]) if len(sys.argv) > 2 else 10_000

result = run_seed_experiment(n_runs=runs)
table = format_seed_table(result)
print(table)
(out / "tutorial3_table.txt").write_text(table + "\n")
print(f"figure: {plot_slide17(out / 'slide17.png')}")
