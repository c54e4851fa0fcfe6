"""The tutorials run and draw their figures; the committed figures exist and are not empty."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = ROOT / "docs" / "tutorials"


def _run(script, *args):
    result = subprocess.run(
        [sys.executable, str(TUTORIALS / script), *map(str, args)],
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


def _is_png(path):
    return (
        path.is_file()
        and path.stat().st_size > 5000
        and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    )


def test_tutorial1_tunes_the_filterpy_tracker(tmp_path):
    out = _run("tutorial1_filterpy.py", tmp_path)
    assert "NOT white" in out and "(white)" in out and "position RMSE, tuned filter" in out
    assert _is_png(tmp_path / "tutorial1_whiteness.png")


def test_tutorial2_control_workflow(tmp_path):
    out = _run("tutorial2_control.py", tmp_path)
    assert "predictor gain equals control.dlqe: True" in out
    assert "unit position command: 1.000" in out
    assert _is_png(tmp_path / "tutorial2_estimate.png")


def test_tutorial3_reproduces_the_table(tmp_path):
    out = _run("tutorial3_sysid2009.py", tmp_path, 200)
    for row in ("3-OM(1, 0.5)", "3-OM(2, 2) slide", "CM(K = 0.2)", "CM(K = 0)"):
        assert row in out
    assert (tmp_path / "tutorial3_table.txt").read_text().startswith("SYSID 2009 seed example")
    assert _is_png(tmp_path / "slide17.png")


@pytest.mark.parametrize(
    "name",
    [
        "slide17.png",
        "tutorial1_whiteness.png",
        "tutorial2_estimate.png",
        "accuracy_vs_n.png",
        "time_vs_n.png",
    ],
)
def test_committed_figures_exist(name):
    assert _is_png(ROOT / "docs" / "figures" / name)
