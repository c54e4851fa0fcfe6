"""Regenerate the documentation figures: ``python docs/figures/make_figures.py``."""

from pathlib import Path

from filterpy_noisecov._demo import plot_slide17

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    print(plot_slide17(HERE / "slide17.png"))
