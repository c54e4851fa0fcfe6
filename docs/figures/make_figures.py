"""Regenerate the tutorial figures: ``python docs/figures/make_figures.py``.

Each tutorial script draws its own figure into this folder. The benchmark
figures (``accuracy_vs_n.png``, ``time_vs_n.png``) come from
``python benchmarks/run.py`` (``accuracy.png``, ``scale.png`` in its output).
"""

import runpy
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
TUTORIALS = sorted((HERE.parent / "tutorials").glob("tutorial*.py"))

if __name__ == "__main__":
    for script in TUTORIALS:
        sys.argv = [str(script), str(HERE)]
        runpy.run_path(str(script), run_name="__main__")
