"""Tutorial 6 (a pendulum UKF tuned from a log with Q and R 10x off) runs and says what it
should: the guessed filter fails the whiteness test and the tuned one passes it, the caller's
filter is untouched, and the tuned filter's state RMSE is that of the true Q and R."""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "docs" / "tutorials" / "tutorial6_nonlinear.py"


def _rmse_rows(text: str) -> dict[str, tuple[float, float]]:
    rows = {}
    for label in ("guessed", "tuned", "true Q, R"):
        match = re.search(rf"^  {re.escape(label)}\s+([0-9.]+)\s+([0-9.]+)$", text, re.M)
        assert match, f"no RMSE row {label!r} in\n{text}"
        rows[label] = (float(match[1]), float(match[2]))
    return rows


def test_tutorial6_tunes_the_pendulum_ukf(tmp_path):
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
    }
    result = subprocess.run(
        [sys.executable, str(SCRIPT), str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    out = result.stdout
    before = re.search(r"^  before: .*$", out, re.M)
    after = re.search(r"^  after: .*$", out, re.M)
    assert before and "NOT white" in before[0] and after and "(white)" in after[0]
    assert "caller's filter untouched: True" in out
    assert re.search(r"\d+ vectorised filter passes", out)
    rmse = _rmse_rows(out)
    for i in range(2):  # angle, rate
        assert rmse["tuned"][i] <= 1.05 * rmse["true Q, R"][i]
        assert rmse["guessed"][i] > 1.05 * rmse["true Q, R"][i]
    figure = tmp_path / "tutorial6_whiteness.png"
    assert figure.is_file() and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
