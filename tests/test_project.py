"""The project's own promises: README commands, CLI, public API documentation."""

import inspect
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import filterpy_noisecov
from filterpy_noisecov.cli import main

ROOT = Path(__file__).resolve().parents[1]


def readme_commands():
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)```", text, re.S)
    assert block, "README.md must start with a bash block of set-up commands"
    return [line for line in block.group(1).splitlines() if line.strip()]


def test_readme_starts_with_two_setup_commands():
    text = (ROOT / "README.md").read_text()
    first_block = text.index("```bash")
    assert text[:first_block].strip().startswith("# filterpy_noisecov")
    assert "\n## " not in text[:first_block]  # the commands are the first section
    commands = readme_commands()
    assert len(commands) == 2
    assert "noisecov demo" in commands[0]
    assert '".[test]"' in commands[1] and "pytest" in commands[1]


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "sed -n 2p" in ci and "README.md" in ci  # the second command, read from the README
    # exactly as a user runs it: no profile or other test environment exported
    assert "export HYPOTHESIS" not in ci and "unset HYPOTHESIS_PROFILE" in ci


def test_the_default_hypothesis_profile_is_deterministic():
    """What the README's command runs must not depend on a seed or a local database."""
    import os

    from hypothesis import settings

    if "HYPOTHESIS_PROFILE" in os.environ:
        pytest.skip("a profile was chosen explicitly")
    default = settings.get_profile("default")
    assert default.derandomize and default.database is None


def test_the_exploring_profiles_are_random():
    """``--hypothesis-seed=N`` loads the random profile: it must really draw from the seed
    (the default profile it inherits from is derandomized)."""
    from hypothesis import settings

    for name in ("random", "thorough"):
        assert settings.get_profile(name).derandomize is False


def test_cli_help_lists_demo(capsys):
    with pytest.raises(SystemExit) as excinfo:
        main(["--help"])
    assert excinfo.value.code == 0
    out = capsys.readouterr().out
    assert "demo" in out and "exit codes" in out


def test_cli_without_command_exits_2(capsys):
    assert main([]) == 2


def test_cli_bad_runs_exits_2(capsys):
    with pytest.raises(SystemExit) as excinfo:
        main(["demo", "--runs", "zero"])
    assert excinfo.value.code == 2
    assert "expected a positive integer" in capsys.readouterr().err


def test_cli_demo_prints_table_json_and_figure(tmp_path, capsys):
    out_file, png = tmp_path / "demo.json", tmp_path / "slide17.png"
    assert main(["demo", "--runs", "300", "--json", str(out_file), "--figure", str(png)]) == 0
    text = capsys.readouterr().out
    for row in (
        "3-OM(1, 0.5)",
        "3-OM(2, 2)",
        "3-OM(2, 2) slide",
        "CM(K = 0.2)",
        "CM(K = 0)",
        "CRLB",
    ):
        assert row in text
    data = json.loads(out_file.read_text())
    assert data["n_runs"] == 300
    row = data["rows"]["CM(K = 0.2)"]
    # 300 runs: the mean is within 5 standard errors of the truth
    assert abs(row["mean_Q"] - 0.5) < 5 * row["se_mean_Q"]
    assert row["paper"]["mean_Q"] == 0.49
    assert data["rows"]["3-OM(2, 2) slide"]["paper"] is None
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_console_script_entry_point_runs():
    result = subprocess.run(
        [sys.executable, "-m", "filterpy_noisecov", "--version"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0 and filterpy_noisecov.__version__ in result.stdout


def _public_callables():
    for name in filterpy_noisecov.__all__:
        obj = getattr(filterpy_noisecov, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            yield name, obj


@pytest.mark.parametrize(("name", "obj"), list(_public_callables()))
def test_every_public_parameter_is_documented(name, obj):
    doc = inspect.getdoc(obj) or ""
    assert doc, f"{name} has no docstring"
    if inspect.isclass(obj):  # dataclass fields may be documented on a base class
        doc = "\n".join(inspect.getdoc(c) or "" for c in obj.__mro__ if c is not object)
    if inspect.isclass(obj) and issubclass(obj, Exception):
        return
    target = obj.__init__ if inspect.isclass(obj) and "__init__" in vars(obj) else obj
    try:
        params = inspect.signature(target).parameters
    except (TypeError, ValueError):
        return
    for param in params:
        if param in ("self", "cls", "args", "kwargs") or param.startswith("_"):
            continue
        if inspect.isclass(obj) and "__init__" not in vars(obj):
            continue  # dataclass fields are documented as Attributes
        assert re.search(rf"\b{param}\b", doc), f"{name}: parameter {param!r} is not documented"


def test_public_functions_have_examples():
    for name, obj in _public_callables():
        if inspect.isfunction(obj):
            assert "Examples" in (inspect.getdoc(obj) or ""), f"{name} has no Examples section"


def test_cli_estimate_from_files(tmp_path, capsys):
    import numpy as np

    from filterpy_noisecov import LinearModel, simulate

    z = simulate(LinearModel([[0.9]], [[1.0]]), 0.5, 1.0, 20_000, rng=1)
    model = tmp_path / "model.json"
    model.write_text(json.dumps({"F": [[0.9]], "H": [[1.0]], "Q0": [[1.0]], "R0": [[1.0]]}))
    data = tmp_path / "data.csv"
    np.savetxt(data, z, delimiter=",", header="z0", comments="")
    out = tmp_path / "est.json"
    assert main(["estimate", str(model), str(data), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    se = result["standard_errors"]
    assert abs(result["Q"][0][0] - 0.5) < 4 * se[0] and abs(result["R"][0][0] - 1.0) < 4 * se[1]
    npz = tmp_path / "data.npz"
    np.savez(npz, z=z)
    assert main(["estimate", str(model), str(npz), "--method", "threeom"]) == 0
    assert "threeom" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("model_text", "data_name", "message"),
    [
        ("not json", "data.csv", "cannot read .* as JSON"),
        ('{"F": [[0.9]]}', "data.csv", "must define F and H"),
        ('{"F": [[0.9]], "H": [[1.0]], "X": 1}', "data.csv", r"unknown key\(s\) \['X'\]"),
        ('{"F": [[0.9]], "H": [[1.0, 2.0]]}', "data.csv", r"H has shape \(1, 2\)"),
        ('{"F": [[0.9]], "H": [[1.0]]}', "missing.csv", "does not exist"),
        ('{"F": [[0.9]], "H": [[1.0]]}', "data.txt", r"must end in .csv, .npy or .npz"),
        ('{"F": [[0.9]], "H": [[1.0]]}', "pickled.npy", "without pickle"),
    ],
)
def test_cli_estimate_bad_files_exit_2(tmp_path, capsys, model_text, data_name, message):
    import numpy as np

    model = tmp_path / "model.json"
    model.write_text(model_text)
    (tmp_path / "data.csv").write_text("z\n1.0\n2.0\n")
    (tmp_path / "data.txt").write_text("1.0\n")
    np.save(tmp_path / "pickled.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    assert main(["estimate", str(model), str(tmp_path / data_name)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("noisecov: ") and len(err.strip().splitlines()) == 1
    assert re.search(message, err)
