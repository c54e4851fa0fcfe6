"""The tutorials run and draw their figures; the committed figures exist and are not empty."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = ROOT / "docs" / "tutorials"


def _run(script, *args, without=()):
    """Run a tutorial; the modules in ``without`` cannot be imported in it."""
    command = [sys.executable, str(TUTORIALS / script), *map(str, args)]
    if without:
        block = "".join(f"sys.modules[{name!r}] = None; " for name in without)
        command = [
            sys.executable,
            "-c",
            f"import runpy, sys; {block}sys.argv = sys.argv[1:]; "
            "runpy.run_path(sys.argv[0], run_name='__main__')",
            *command[1:],
        ]
    # the library of this checkout, also when another one is installed
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
    }
    result = subprocess.run(
        command,
        env=env,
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


def test_tutorial4_fits_the_nile_by_maximum_likelihood(tmp_path):
    out = _run("tutorial4_mle.py", tmp_path)
    assert "start: diffuse" in out
    assert "Q[0,0] =   1469.2" in out and "R[0,0] =  15098.5" in out  # published 1469.1, 15099
    assert "Durbin & Koopman: 15099.0" in out and "95 % interval" in out
    assert "'Q[1,1]': True" in out and "one-sided" in out  # the slope variance is at zero
    assert "LR test, slope noise (Q[1,1] = 0 vs free): statistic" in out
    assert "AIC" in out and "BIC" in out and "likelihood-ratio bound" in out
    if importlib.util.find_spec("statsmodels") is not None:  # an optional comparison
        assert "our log-likelihood at statsmodels' estimate" in out
    assert _is_png(tmp_path / "tutorial4_nile.png")


def test_tutorial4_runs_without_statsmodels(tmp_path):
    out = _run("tutorial4_mle.py", tmp_path, without=["statsmodels", "statsmodels.api"])
    assert "comparison skipped" in out and "statsmodels' estimate" not in out
    assert "LR test" in out and _is_png(tmp_path / "tutorial4_nile.png")


def test_tutorial5_tunes_through_dropouts_and_a_slow_sensor(tmp_path):
    out = _run("tutorial5_missing.py", tmp_path)
    assert "GPS in 4732 (268 steps of dropouts), fix in 500, nothing in 240" in out
    assert "converged" in out and "NOT converged" not in out
    lines = out.splitlines()
    before, after = (line for line in lines if line.lstrip().startswith(("before:", "after:")))
    assert "(NOT white)" in before and "(white)" in after
    assert "innovations observed" in before and "innovations observed" in after
    estimates = [line.split() for line in lines if "  truth " in line]
    assert [e[0] for e in estimates] == ["var", "R[0,0]", "R[1,1]", "R[2,2]", "R[3,3]"]
    for _, value, se, _, truth in estimates:  # within 3 standard errors of the truth
        assert abs(float(value) - float(truth)) < 3 * float(se.strip("()"))
    assert "written back: Q = Q_discrete_white_noise(var=" in out and "): True" in out
    table = lines.index("position RMSE on a fresh log (m):   all steps   GPS dropouts")
    rows = lines[table + 1 : table + 4]
    rmse = {row[:33].strip(): [float(v) for v in row[33:].split()] for row in rows}
    assert list(rmse) == ["guessed", "tuned", "true Q, R"]
    assert rmse["tuned"][0] < 0.8 * rmse["guessed"][0]  # all steps
    assert rmse["tuned"][1] < 0.8 * rmse["guessed"][1]  # in the GPS dropouts
    assert rmse["tuned"][0] < 1.05 * rmse["true Q, R"][0]
    assert _is_png(tmp_path / "tutorial5_missing.png")


@pytest.mark.parametrize(
    "name",
    [
        "slide17.png",
        "tutorial1_whiteness.png",
        "tutorial2_estimate.png",
        "tutorial4_nile.png",
        "tutorial5_missing.png",
        "accuracy_vs_n.png",
        "time_vs_n.png",
    ],
)
def test_committed_figures_exist(name):
    assert _is_png(ROOT / "docs" / "figures" / name)
