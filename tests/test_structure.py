"""The shape of the code: one registry of estimators, options written once, small functions,
and a layout in which data flows one way (see docs/architecture.md)."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import re
from dataclasses import dataclass
from pathlib import Path

import control
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

import filterpy_noisecov
from filterpy_noisecov import (
    LinearModel,
    ModelError,
    NoiseCovEstimate,
    TuningWarning,
    estimate,
    estimate_cm,
    estimate_statespace,
    estimate_threeom,
    simulate,
    tune,
)
from filterpy_noisecov._model import resolve_noise_structure
from filterpy_noisecov.cli import build_parser, main
from filterpy_noisecov.estimators._registry import (
    Estimator,
    Options,
    cli_option,
    get,
    make_options,
    methods,
    register,
    unregister,
)
from filterpy_noisecov.estimators.cm import CMOptions
from filterpy_noisecov.estimators.threeom import ThreeOMOptions

PACKAGE = Path(filterpy_noisecov.__file__).resolve().parent

# --- a toy estimator, registered by a test only ---------------------------------------------


@dataclass(frozen=True)
class ToyOptions(Options):
    """Options of the toy estimator.

    Parameters
    ----------
    factor : float, default 1.0
        The estimate is ``factor`` times the guesses.
    """

    factor: float = cli_option(1.0, float, "the estimate is this times the guesses")


def run_toy(model, data, options):
    """A method that returns its guesses scaled: enough to pass through every interface."""
    structure = resolve_noise_structure(options.structure, model.n_noise, model.n_outputs)
    z = np.asarray(data.measurements, dtype=float)
    g, p = model.n_noise, model.n_outputs
    Q0 = np.eye(g) if options.Q0 is None else np.asarray(options.Q0, dtype=float)
    R0 = np.eye(p) if options.R0 is None else np.asarray(options.R0, dtype=float)
    Q, R = options.factor * Q0, options.factor * R0
    entries = np.concatenate([structure.Q.parameters(Q), structure.R.parameters(R)])
    k = entries.size
    return NoiseCovEstimate(
        Q=Q,
        R=R,
        method="toy",
        variant="scaled guesses",
        options={"factor": options.factor},
        parameter_names=structure.names,
        theta=entries,
        n_samples=z.shape[-2],
        entry_names=structure.names,
        entries=entries,
        parameter_covariance=np.eye(k) * 1e-6,
        on_boundary=False,
        notes=(),
        structure=structure,
    )


@pytest.fixture
def toy():
    register(Estimator("toy", ToyOptions, run_toy, "returns its guesses, scaled"))
    yield
    unregister("toy")


def test_a_registered_estimator_runs_through_every_interface(toy, tmp_path, capsys):
    """One new module and one registry entry: estimate, tune, estimate_statespace and the
    command line pick it up, with its own option, without being touched."""
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 2000, rng=0)
    est = estimate(model, z, method="toy", Q0=[[0.5]], R0=[[1.0]], factor=2.0)
    assert est.method == "toy" and est.Q[0, 0] == 1.0 and est.R[0, 0] == 2.0
    with pytest.raises(ModelError, match=r"n_lags \(for method=\['cm'\]\) do not apply"):
        estimate(model, z, method="toy", n_lags=3)
    kf = KalmanFilter(dim_x=1, dim_z=1)
    kf.F, kf.H, kf.Q, kf.R = np.array([[0.9]]), np.array([[1.0]]), np.eye(1) * 0.4, np.eye(1)
    with pytest.warns(TuningWarning, match="inconsistent"):  # 3 x guesses is far from truth
        tuned, report = tune(kf, z, method="toy", factor=3.0)
    assert np.isclose(tuned.Q[0, 0], 1.2) and report.estimate.method == "toy"
    sys = control.ss([[0.9]], [[1.0]], [[1.0]], 0, dt=1)
    with pytest.warns(TuningWarning, match="not white"):  # R = 0.5 where the truth is 1
        assert np.isclose(estimate_statespace(sys, z, method="toy", factor=0.5).Q[0, 0], 0.5)
    model_file = tmp_path / "m.json"
    model_file.write_text(json.dumps({"F": [[0.9]], "H": [[1.0]], "Q0": [[0.5]], "R0": [[1]]}))
    np.save(tmp_path / "z.npy", z)
    argv = ["estimate", str(model_file), str(tmp_path / "z.npy"), "--method", "toy"]
    assert main([*argv, "--factor", "4", "--json", "-"]) == 0
    assert json.loads(capsys.readouterr().out)["Q"] == [[2.0]]
    assert main([*argv, "--n-lags", "3"]) == 2  # a CM flag: refused for the toy, one line
    assert "do not apply to method='toy'" in capsys.readouterr().err


# --- options are written once ------------------------------------------------------------------


def _keywords(function):
    return [
        name
        for name, p in inspect.signature(function).parameters.items()
        if p.kind is p.KEYWORD_ONLY
    ]


@pytest.mark.parametrize(
    ("function", "options"), [(estimate_cm, CMOptions), (estimate_threeom, ThreeOMOptions)]
)
def test_method_functions_take_exactly_their_options(function, options):
    """The keyword parameters are generated from the options class, with its defaults."""
    fields = {f.name: f.default for f in dataclasses.fields(options)}
    params = inspect.signature(function).parameters
    assert _keywords(function) == ["inputs", "x0", *fields]
    for name, default in fields.items():
        assert params[name].default is default or params[name].default == default
        assert re.search(rf"\b{name}\b", inspect.getdoc(function) or ""), name


def test_every_option_of_every_method_is_reachable_and_documented():
    for method in methods():
        estimator = get(method)
        doc = "\n".join(inspect.getdoc(c) or "" for c in estimator.options.__mro__)
        for f in dataclasses.fields(estimator.options):
            make_options(method, {f.name: f.default})  # accepted by estimate(method=...)
            assert re.search(rf"^{f.name}\b|[ ,]{f.name}\b", doc, re.M), (method, f.name)


def test_adapters_do_not_repeat_method_options():
    """tune and estimate_statespace pass the method's options through: none is listed (with
    a second default) in their own signatures."""
    option_names = {f.name for m in methods() for f in dataclasses.fields(get(m).options)}
    for function in (tune, estimate_statespace):
        own = set(inspect.signature(function).parameters) - {"options"}
        allowed = {"Q0", "R0"}  # estimate_statespace's own starting guesses of the system
        assert not (own & option_names) - allowed, function.__name__


def test_every_cli_option_has_a_flag():
    help_text = build_parser().format_help() + _estimate_help()
    for method in methods():
        for f in dataclasses.fields(get(method).options):
            if "cli" in f.metadata:
                assert "--" + f.name.replace("_", "-") in help_text, f.name


def _estimate_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")  # argparse's subparsers
    return sub.choices["estimate"].format_help()


# --- small functions, no global side effects, one-way layout ---------------------------------


def _cyclomatic(function):
    count = 1
    for node in ast.walk(function):
        if isinstance(node, (ast.If, ast.For, ast.While, ast.IfExp, ast.ExceptHandler, ast.Assert)):
            count += 1
        elif isinstance(node, ast.comprehension):
            count += 1 + len(node.ifs)
        elif isinstance(node, ast.BoolOp):
            count += len(node.values) - 1
        elif isinstance(node, ast.match_case):
            count += 1
    return count


def _body_lines(function):
    body = function.body
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
        body = body[1:]  # the docstring does not count
    return body[-1].end_lineno - body[0].lineno + 1 if body else 0


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        yield path, ast.parse(path.read_text())


def test_public_functions_are_short_and_simple():
    """No public function (no leading underscore) has a body over 60 lines or a cyclomatic
    complexity (branches + boolean operators + 1, counted on the ast) over 15."""
    offenders = []
    for path, tree in _modules():
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef) and not node.name.startswith("_"):
                lines, branches = _body_lines(node), _cyclomatic(node)
                if lines > 60 or branches > 15:
                    offenders.append(f"{path.name}:{node.lineno} {node.name} {lines} {branches}")
    assert not offenders, offenders


def test_no_global_side_effects_and_no_runtime_asserts():
    for path, tree in _modules():
        text = path.read_text()
        assert "matplotlib.use(" not in text and "pyplot" not in text, path.name
        if path.name != "checks.py":  # the conformance suite's API is AssertionError
            asserts = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Assert)]
            assert not asserts, (path.name, asserts)


def test_every_module_declares_all():
    for path, tree in _modules():
        names = {
            t.id
            for n in tree.body
            if isinstance(n, ast.Assign)
            for t in n.targets
            if isinstance(t, ast.Name)
        }
        assert "__all__" in names, path.name


#: Data flows downwards: a module may import only modules of its own or a lower layer.
LAYERS = [
    {"exceptions", "_warnings", "_linalg", "_threads", "_stein"},
    {"_validation", "_batching"},
    {"_model", "_result"},
    {
        "_arguments",
        "_parametrisation",
        "_identifiability",
        "_uncertainty",
        "_psd_lstsq",
        "_psd_ipm",
    },
    {"_filters"},
    {"_simulate", "_innovations", "_gain"},
    {"_autocovariance", "_crlb", "_likelihood", "_nonlinear_pass", "diagnostics", "examples"},
    {"estimators"},
    {"_tuning", "_estimate", "_nonlinear_result"},
    {"adapters"},
    {"_files", "_demo", "testing"},
    {"_stream_files"},
    {"cli", "__init__", "__main__"},
]


def _layer(module: str) -> int:
    top = module.split(".")[0]
    for level, names in enumerate(LAYERS):
        if top in names:
            return level
    raise AssertionError(f"{module} is in no layer; add it to LAYERS")


def test_no_upstream_module_imports_a_downstream_one():
    problems = []
    for path, tree in _modules():
        relative = path.relative_to(PACKAGE).with_suffix("")
        here = _layer(".".join(relative.parts))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = relative.parts[: len(relative.parts) - node.level]
                target = ".".join([*base, *(node.module or "").split(".")]).strip(".")
                if not target or target.split(".")[0] == relative.parts[0]:
                    continue  # inside the same subpackage
                if _layer(target) > here:
                    problems.append(f"{'.'.join(relative.parts)} imports {target}")
    assert not problems, problems


#: Modules that may import lazily inside a function: the command line keeps its start-up
#: fast, and python-control (a second to import) is loaded only when a system is used.
LAZY_IMPORTERS = {"cli", "adapters.control", "testing.strategies"}
#: The only modules that may import filterpy or python-control.
THIRD_PARTY_MODELS = {
    "adapters.filterpy",
    "adapters._nonlinear",
    "adapters.control",
    "testing.strategies",
}


#: Third-party modules imported where they are used: optional extras, or slow to import.
OPTIONAL_IMPORTS = ("matplotlib", "threadpoolctl", "zarr")


def test_no_function_level_import_dodges_a_cycle():
    problems = []
    for path, tree in _modules():
        name = ".".join(path.relative_to(PACKAGE).with_suffix("").parts)
        if name in LAZY_IMPORTERS:
            continue
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for inner in ast.walk(node):
                    if isinstance(inner, (ast.Import, ast.ImportFrom)):
                        module = getattr(inner, "module", None) or inner.names[0].name
                        if module.split(".")[0] not in OPTIONAL_IMPORTS:
                            problems.append(f"{name}:{inner.lineno} imports {module}")
    assert not problems, problems


def test_only_the_adapters_import_filterpy_and_python_control():
    problems = []
    for path, tree in _modules():
        name = ".".join(path.relative_to(PACKAGE).with_suffix("").parts)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                roots = [alias.name.split(".")[0] for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                roots = [(node.module or "").split(".")[0]]
            else:
                continue
            if {"filterpy", "control"} & set(roots) and name not in THIRD_PARTY_MODELS:
                problems.append(f"{name}:{node.lineno}")
    assert not problems, problems


def test_an_estimator_returning_the_wrong_shapes_is_caught(toy):
    """The toy returns one (1, 1) Q for a batch of two runs: estimate() says so."""
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 500, n_runs=2, rng=0)
    with pytest.raises(ModelError, match=r"method 'toy' returned Q of shape \(1, 1\), expected"):
        estimate(model, z, method="toy")
