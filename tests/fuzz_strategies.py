"""Hypothesis strategies of the fuzz harness (``tests/test_fuzz.py``): every example is source.

A drawn example is a :class:`Case`: a standalone Python snippet split into

* ``setup`` lines, the harness's side (numpy arrays, a filterpy ``KalmanFilter``,
  model and data files in a temporary directory), executed unchecked, and
* ``call`` lines, the library's side (``LinearModel``, ``NoiseStructure``,
  ``estimate``/``tune``/``cli.main``), executed under the harness's checks.

Running a case is ``exec`` of that source, so the reproducer printed for a
failure is exactly the code that failed: paste it into a Python prompt.

Matrices are drawn as literal entries (computed with numpy from a drawn seed,
or drawn entry by entry from a mix of ordinary numbers and 0, +-1e-300,
+-1e+300, +-1e154, NaN, +-inf), optionally scaled as a whole; measurement logs
are drawn as short recipes (``rng.standard_normal(shape)``, an AR(1) plus
noise, a random walk, constants, ...) with optional injected values, dtypes
and containers. Every choice shrinks towards the plain case (identity or small
stable matrices, a 2-D float log of a few dozen samples, no options).

``python -m tests.fuzz_strategies merge OUT.json IN.json [IN.json ...]`` merges
survey reports written by ``FUZZ_REPORT`` (counts summed, the smaller reproducer kept)
into OUT.json and OUT.md and prints the summary table.
"""

from __future__ import annotations

import ast
import json
import math
import re
import sys
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
from hypothesis import strategies as st

from filterpy_noisecov.testing.strategies import build_covariance, build_stable_matrix

NAN = float("nan")
INF = float("inf")
#: Special entries mixed into matrices and logs.
WILD = (0.0, 1e-300, -1e-300, 1e300, -1e300, 1e154, -1e154, NAN, INF, -INF)
#: Whole-matrix (or whole-log) scalings.
SCALES = (1e300, 1e-300, 1e154, 1e-154, -1.0, 1e8)
SEEDS = st.integers(0, 2**16 - 1)
#: Ordinary entries: one decimal, shrinking to 0.0.
PLAIN = st.integers(-25, 25).map(lambda i: i / 10)

NP = "import numpy as np"
LFILTER = "from scipy.signal import lfilter"

#: Targets and the maximum number of samples per log each draws.
MAX_SAMPLES = {"estimate-cm": 2000, "estimate-recursive": 2000, "tune": 2000, "cli": 2000}


# ---------------------------------------------------------------------------------------------
# Source text
# ---------------------------------------------------------------------------------------------


def num(x: float) -> str:
    """Python source of a float (``np.nan``, ``np.inf`` for the non-finite ones)."""
    x = float(x)
    if math.isnan(x):
        return "np.nan"
    if math.isinf(x):
        return "np.inf" if x > 0 else "-np.inf"
    return repr(x)


def _nested(a: np.ndarray) -> str:
    if a.ndim == 1:
        return "[" + ", ".join(num(x) for x in a) + "]"
    return "[" + ", ".join(_nested(row) for row in a) + "]"


def array_src(a: Any) -> str:
    """Source of a float array: ``np.array([[...]])``, ``np.zeros(shape)`` when empty."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.size == 0:
        return f"np.zeros({arr.shape!r})"
    if arr.ndim == 0:
        return num(float(arr))
    return f"np.array({_nested(arr)})"


class Case:
    """One fuzz example: imports, unchecked setup and checked library calls.

    A plain class (not a dataclass) so that Hypothesis prints the falsifying example
    with :meth:`__repr__`, i.e. as the reproducer.
    """

    __slots__ = ("call", "imports", "setup", "target")

    def __init__(
        self,
        target: str,
        imports: tuple[str, ...],
        setup: tuple[str, ...],
        call: tuple[str, ...],
    ) -> None:
        self.target = target
        self.imports = imports
        self.setup = setup
        self.call = call

    @property
    def setup_source(self) -> str:
        return "\n".join((*self.imports, *self.setup))

    @property
    def call_source(self) -> str:
        return "\n".join(self.call)

    def source(self) -> str:
        """The standalone reproducer."""
        return "\n".join((*self.imports, *self.setup, *self.call))

    def __repr__(self) -> str:  # what Hypothesis prints as the falsifying example
        return "Case(source='''\n" + self.source() + "\n''')"


class Builder:
    """Collects the lines of a :class:`Case`."""

    def __init__(self, target: str, imports: Iterable[str]) -> None:
        self.target = target
        self.imports = list(imports)
        self.setup: list[str] = []
        self.call: list[str] = []

    def need(self, *lines: str) -> None:
        for line in lines:
            if line not in self.imports:
                self.imports.append(line)

    def case(self) -> Case:
        return Case(self.target, tuple(self.imports), tuple(self.setup), tuple(self.call))


@dataclass(frozen=True)
class Val:
    """Source of a value and (when it is a plain matrix) its numeric value at draw time."""

    src: str
    value: np.ndarray | None = None


def chance(draw: st.DrawFn, k: int) -> bool:
    """True with probability 1/k; shrinks to False. For features (an option is given)."""
    return bool(draw(st.integers(0, k - 1)) == k - 1)


class _Mode:
    """Whether the example being drawn is *tame*: no oddities, only features.

    Half the examples are tame, so that plausible inputs reach the estimators' inner
    code rather than stopping at argument validation; the flag is drawn first and
    shrinks to tame, and :func:`oddity` draws the same choices either way, so
    shrinking can drop every oddity a failure does not need in one step.
    """

    tame = False


def set_tame(draw: st.DrawFn) -> None:
    _Mode.tame = not draw(st.booleans())


def oddity(draw: st.DrawFn, k: int) -> bool:
    """True with probability 1/k in wild examples, never in tame ones; shrinks to False.
    For corruptions (a wrong shape, a NaN, a missing argument)."""
    hit = bool(draw(st.integers(0, k - 1)) == k - 1)
    return hit and not _Mode.tame


def pick(draw: st.DrawFn, common: Sequence[Any], rare: Sequence[Any], k: int = 3) -> Any:
    """One of ``common`` usually, one of ``rare`` (an oddity) with probability 1/k;
    shrinks to common[0]."""
    if rare and oddity(draw, k):
        return draw(st.sampled_from(rare))
    return draw(st.sampled_from(common))


# ---------------------------------------------------------------------------------------------
# Matrices
# ---------------------------------------------------------------------------------------------


def _spectral_radius(a: np.ndarray) -> float:
    if a.size == 0:
        return 0.0
    with np.errstate(all="ignore"):
        return float(np.max(np.abs(np.linalg.eigvals(a))))


@st.composite
def plain_matrices(
    draw: st.DrawFn, rows: int, cols: int, *, square: bool = False, wild: bool = True
) -> Val:
    """A ``(rows, cols)`` float matrix: identity, zeros, random, stable/unstable (square),
    entry-wise (with special values), optionally one injected entry and a whole scaling."""
    common, rare = ["eye", "random"], ["zeros", "entries"]
    if square:
        common = ["stable", "random", "stable", "eye", "unstable", "integrator"]
        rare = ["zeros", "entries"]
    if wild:
        rare.append("wild")
    kind = pick(draw, common, rare, k=3)
    shape = (rows, cols)
    a: np.ndarray
    if kind in ("stable", "unstable", "random"):
        rng = np.random.default_rng(draw(SEEDS))
        if kind == "random" or rows == 0:
            a = np.round(rng.standard_normal(shape), 2)
        else:
            a = build_stable_matrix(rng, rows, 0.95)
            if kind == "unstable":
                target = draw(st.sampled_from([1.5, 1.0, 1.05, 3.0]))
                a = a * target / max(_spectral_radius(a), 1e-3)
            a = np.round(a, 3)
    elif kind == "integrator":
        a = np.eye(rows) + np.eye(rows, k=1)
    elif kind == "eye":
        a = np.eye(rows, cols)
    elif kind == "zeros":
        a = np.zeros(shape)
    else:
        entry = st.one_of(PLAIN, PLAIN, PLAIN, st.sampled_from(WILD)) if kind == "wild" else PLAIN
        values = draw(st.lists(entry, min_size=rows * cols, max_size=rows * cols))
        a = np.array(values, dtype=np.float64).reshape(shape)
    a = np.array(a, dtype=np.float64)
    if a.size and wild and oddity(draw, 15):
        i = draw(st.integers(0, rows - 1))
        j = draw(st.integers(0, cols - 1))
        a[i, j] = draw(st.sampled_from(WILD))
    src = array_src(a)
    value = a
    if a.size and wild and oddity(draw, 12):
        scale = draw(st.sampled_from(SCALES))
        src = f"{src} * {num(scale)}"
        with np.errstate(all="ignore"):
            value = a * scale
    return Val(src, value)


CORRUPTIONS = (
    "rows+1",
    "cols+1",
    "1-D",
    "scalar",
    "list",
    "string",
    "None",
    "ragged",
    "stack",
    "complex",
    "int",
    "bool",
    "object",
)


@st.composite
def matrix_args(
    draw: st.DrawFn,
    rows: int,
    cols: int,
    *,
    square: bool = False,
    corrupt: int = 20,
    wild: bool = True,
) -> Val:
    """A matrix argument: usually a plain matrix, with probability 1/corrupt a wrong one
    (wrong shape, 1-D, scalar, list, string, None, ragged, a time stack, complex, int, ...)."""
    if not corrupt or not oddity(draw, corrupt):
        return draw(plain_matrices(rows, cols, square=square, wild=wild))
    how = draw(st.sampled_from(CORRUPTIONS))
    if how == "rows+1":
        return Val(draw(plain_matrices(rows + 1, cols, wild=wild)).src)
    if how == "cols+1":
        return Val(draw(plain_matrices(rows, cols + 1, wild=wild)).src)
    base = draw(plain_matrices(rows, cols, square=square, wild=wild))
    if how == "1-D":
        return Val(f"np.ravel({base.src})")
    if how == "scalar":
        return Val(num(draw(st.one_of(PLAIN, st.sampled_from(WILD)))))
    if how == "list":
        return Val(f"({base.src}).tolist()", base.value)
    if how == "string":
        return Val(draw(st.sampled_from(["'abc'", "'1.0'", "''"])))
    if how == "None":
        return Val("None")
    if how == "ragged":
        return Val("[[1.0, 0.0], [0.5]]")
    if how == "stack":
        steps = draw(st.sampled_from([3, 1, 0, 2000]))
        return Val(
            f"np.stack([{base.src}] * {steps})" if steps else f"np.zeros((0, {rows}, {cols}))"
        )
    if how == "complex":
        return Val(f"{base.src} + 0.5j")
    if how == "int":
        return Val(f"np.eye({rows}, {cols}, dtype=int)")
    if how == "bool":
        return Val(f"np.eye({rows}, {cols}, dtype=bool)")
    return Val(f"np.array({base.src}, dtype=object)")


# ---------------------------------------------------------------------------------------------
# Models
# ---------------------------------------------------------------------------------------------


@dataclass
class ModelDraw:
    """The drawn sizes and matrices; ``setup`` defines F, H, ... and ``call`` builds the model."""

    n: int
    p: int
    g: int
    m: int
    F: Val
    H: Val
    G: Val | None
    B: Val | None
    D: Val | None
    dt: str | None
    setup: list[str] = field(default_factory=list)
    call: str = ""


def sizes(draw: st.DrawFn, low: int, high: int, zero_chance: int = 12) -> int:
    """An integer in ``low..high``; 0 with probability 1/zero_chance."""
    if oddity(draw, zero_chance):
        return 0
    return int(draw(st.integers(low, high)))


@st.composite
def models(
    draw: st.DrawFn,
    *,
    max_n: int = 4,
    max_p: int = 3,
    with_G: bool = True,
    with_D: bool = True,
    time_varying: bool = False,
) -> ModelDraw:
    """``LinearModel(F, H, G=..., B=..., D=..., dt=...)`` source with 0..4 states, 0..3
    outputs, 0..4 noise inputs and 0..2 known inputs."""
    n = sizes(draw, 1, max_n)
    p = sizes(draw, 1, max_p)
    F = draw(matrix_args(n, n, square=True))
    if time_varying and F.value is not None and chance(draw, 8):
        steps = draw(st.sampled_from([400, 5, 1, 2000]))
        F = Val(f"np.stack([{F.src}] * {steps})")
    H = draw(matrix_args(p, n))
    G = None
    g = n
    if with_G and chance(draw, 3):
        g = int(draw(st.integers(0, 4)))
        G = draw(matrix_args(n, g))
    B = D = None
    m = 0
    if chance(draw, 4):
        m = int(draw(st.integers(0, 2)))
        which = draw(st.sampled_from(["B", "BD", "D"])) if with_D else "B"
        if "B" in which:
            B = draw(matrix_args(n, m))
        if "D" in which:
            D = draw(matrix_args(p, m))
    dt = None
    if oddity(draw, 20):
        dt = draw(st.sampled_from(["1.0", "0", "0.0", "-1.0", "np.nan", "'x'", "True", "False"]))
    md = ModelDraw(n, p, g, m, F, H, G, B, D, dt)
    md.setup = [f"F = {F.src}", f"H = {H.src}"]
    args = ["F", "H"]
    for name, val in (("G", G), ("B", B), ("D", D)):
        if val is not None:
            md.setup.append(f"{name} = {val.src}")
            args.append(f"{name}={name}")
    if dt is not None:
        args.append(f"dt={dt}")
    md.call = f"model = LinearModel({', '.join(args)})"
    return md


def numeric(val: Val | None, shape: tuple[int, int]) -> np.ndarray | None:
    """The draw-time value of a plain matrix of ``shape`` (None otherwise or if not finite)."""
    if val is None or val.value is None:
        return None
    a = np.asarray(val.value)
    if a.shape != shape or not np.all(np.isfinite(a)):
        return None
    return a


def stabilising_gain(md: ModelDraw) -> np.ndarray | None:
    """The steady-state filter gain of (Q = I, R = I), rounded, if it stabilises the filter."""
    n, p = md.n, md.p
    F = numeric(md.F, (n, n))
    H = numeric(md.H, (p, n))
    G = np.eye(n) if md.G is None else numeric(md.G, (n, md.g))
    if F is None or H is None or G is None or n == 0 or p == 0:
        return None
    try:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. scipy's LinAlgWarning: harness side
            P = scipy.linalg.solve_discrete_are(F.T, H.T, G @ G.T, np.eye(p))
            L = np.linalg.solve(H @ P @ H.T + np.eye(p), H @ P).T
            L = np.array([[float(f"{x:.6g}") for x in row] for row in L])
            if not np.all(np.isfinite(L)):
                return None
            if _spectral_radius(F - F @ L @ H) >= 0.999:
                return None
    except Exception:
        return None
    return L


# ---------------------------------------------------------------------------------------------
# Option values
# ---------------------------------------------------------------------------------------------


@st.composite
def covariances(draw: st.DrawFn, size: int) -> str:
    """A covariance-like argument: PSD, singular, indefinite, asymmetric, scalar, wrong shape,
    string, NaN, huge or tiny."""
    kind = pick(
        draw,
        ["eye", "spd"],
        [
            "diag",
            "zeros",
            "singular",
            "indefinite",
            "asymmetric",
            "scalar",
            "wrong shape",
            "string",
            "nan",
            "huge",
            "tiny",
            "1e154",
            "list",
            "None",
        ],
        k=6,
    )
    if kind == "eye":
        return f"np.eye({size})"
    if kind == "spd":
        if size == 0:
            return "np.zeros((0, 0))"
        return array_src(np.round(build_covariance(np.random.default_rng(draw(SEEDS)), size), 3))
    if kind == "diag":
        values = draw(
            st.lists(st.integers(1, 30).map(lambda i: i / 10), min_size=size, max_size=size)
        )
        return f"np.diag({array_src(values)})" if size else "np.zeros((0, 0))"
    if kind == "zeros":
        return f"np.zeros(({size}, {size}))"
    if kind == "singular":
        v = np.round(np.random.default_rng(draw(SEEDS)).standard_normal(size), 2)
        return array_src(np.outer(v, v))
    if kind == "indefinite":
        diag = np.ones(size)
        if size:
            diag[draw(st.integers(0, size - 1))] = -1.0
        return f"np.diag({array_src(diag)})" if size else "np.zeros((0, 0))"
    if kind == "asymmetric":
        return f"np.eye({size}) + np.eye({size}, k=1) * 0.5"
    if kind == "scalar":
        return draw(st.sampled_from(["1.0", "0.5", "-1.0", "0.0", "1e300", "np.nan"]))
    if kind == "wrong shape":
        return draw(st.sampled_from([f"np.eye({size + 1})", f"np.ones({size})", "np.eye(2)[None]"]))
    if kind == "string":
        return "'abc'"
    if kind == "nan":
        return f"np.full(({size}, {size}), np.nan)"
    if kind == "huge":
        return f"np.eye({size}) * 1e300"
    if kind == "tiny":
        return f"np.eye({size}) * 1e-300"
    if kind == "1e154":
        return f"np.eye({size}) * 1e154"
    if kind == "list":
        return f"np.eye({size}).tolist()"
    return "None"


@st.composite
def initial_states(draw: st.DrawFn, n: int, runs: int | None) -> str:
    """``x0``: zeros, random, huge, a column, wrong shape, NaN, one per run, a string."""
    kind = pick(
        draw,
        ["zeros", "random"],
        ["huge", "column", "wrong shape", "nan", "per run", "scalar", "string", "1e154"],
    )
    if kind == "zeros":
        return f"np.zeros({n})"
    if kind == "random":
        return array_src(np.round(np.random.default_rng(draw(SEEDS)).standard_normal(n) * 10, 2))
    if kind == "huge":
        return f"np.full({n}, 1e300)"
    if kind == "1e154":
        return f"np.full({n}, 1e154)"
    if kind == "column":
        return f"np.ones(({n}, 1))"
    if kind == "wrong shape":
        return draw(st.sampled_from([f"np.zeros({n + 1})", f"np.zeros((2, {n}, 1))"]))
    if kind == "nan":
        return f"np.full({n}, np.nan)"
    if kind == "per run":
        return f"np.ones(({runs if runs is not None else 2}, {n}))"
    if kind == "scalar":
        return "0.0"
    return "'x0'"


COUNTS = (["2", "3", "1", "10", "np.int64(3)"], ["0", "-1", "1.5", "True", "'2'", "10**6", "50"])
BURN_INS = (["0", "5", "1", "100", "np.int64(2)"], ["-1", "1.5", "True", "'3'", "10**6"])


def counts(draw: st.DrawFn, values: tuple[list[str], list[str]]) -> str:
    """An n_lags / burn_in value: valid mostly, wrong (0, negative, float, bool, str, huge) at
    times."""
    return str(pick(draw, values[0], values[1], k=3))


@st.composite
def structure_specs(draw: st.DrawFn, size: int) -> str:
    """One of Q/R's structure specs: 'full', 'diagonal', NaN patterns (with fixed, possibly
    negative entries), basis stacks (including the empty (0, m, m) one), bad specs."""
    kind = pick(
        draw,
        ["'diagonal'", "'full'", "pattern"],
        [
            "fixed negative",
            "basis",
            "empty basis",
            "'bogus'",
            "wrong size",
            "asymmetric pattern",
            "all fixed",
            "list pattern",
            "None",
        ],
    )
    if kind.startswith("'"):
        return kind
    if kind == "None":
        return "None"
    rng = np.random.default_rng(draw(SEEDS))
    if kind in ("pattern", "list pattern", "wrong size"):
        m = size + 1 if kind == "wrong size" else size
        free = rng.random((m, m)) < 0.6
        free = np.triu(free) | np.triu(free).T
        fixed = np.round(np.diag(rng.uniform(0.1, 2.0, m)), 2)
        a = np.where(free, np.nan, fixed)
        return array_src(a) + (".tolist()" if kind == "list pattern" else "")
    if kind == "fixed negative":
        a = np.full((size, size), np.nan)
        if size:
            a[0, 0] = -1.0
        return array_src(a)
    if kind == "basis":
        k = int(draw(st.integers(1, 3)))
        b = np.round(rng.standard_normal((k, size, size)), 1)
        return array_src(0.5 * (b + np.swapaxes(b, 1, 2)))
    if kind == "empty basis":
        return f"np.zeros((0, {size}, {size}))"
    if kind == "asymmetric pattern":
        a = np.eye(size)
        if size > 1:
            a[0, 1] = np.nan
        return array_src(a)
    return f"np.eye({size})"  # all fixed: no free parameter


@st.composite
def structures(draw: st.DrawFn, g: int, p: int) -> str:
    """Source of the ``structure`` option (``NoiseStructure(...)`` or a wrong type)."""
    if oddity(draw, 20):
        return draw(st.sampled_from(["'diagonal'", "{'Q': 'full'}"]))
    q = draw(structure_specs(g))
    r = draw(structure_specs(p))
    args = []
    args = [f"Q={q}", f"R={r}"]
    return f"NoiseStructure({', '.join(args)})"


# ---------------------------------------------------------------------------------------------
# Measurement logs
# ---------------------------------------------------------------------------------------------

LAYOUTS = ("batch", "1-D", "wrong channels", "transposed", "4-D", "scalar", "3-D column")


@dataclass(frozen=True)
class Layout:
    """Shape of a drawn log, shared between measurements and inputs."""

    kind: str
    samples: int
    runs: int

    def shape(self, channels: int) -> tuple[int, ...]:
        n, r, c = self.samples, self.runs, channels
        return {
            "2-D": (n, c),
            "batch": (r, n, c),
            "1-D": (n,),
            "wrong channels": (n, c + 1),
            "transposed": (c, n),
            "4-D": (2, r, n, c),
            "scalar": (),
            "3-D column": (n, c, 1),
        }[self.kind]

    def time_axis(self) -> int:
        return {"batch": 1, "transposed": 1, "4-D": 2}.get(self.kind, 0)


@st.composite
def layouts(
    draw: st.DrawFn,
    max_samples: int,
    *,
    common: Sequence[str] = ("2-D", "2-D", "2-D", "batch"),
    rare: Sequence[str] = LAYOUTS,
) -> Layout:
    """Time-first 2-D logs of a few dozen samples mostly; 0, 1 and few samples, long logs,
    batches of 0..5 runs and wrong layouts sometimes."""
    kind = pick(draw, list(common), list(rare), k=5)
    if oddity(draw, 6):
        samples = int(draw(st.sampled_from([0, 1, 2, 3, 5, 8, 12])))
    elif chance(draw, 6) and max_samples > 300:
        samples = int(draw(st.integers(301, max_samples)))
    else:
        samples = int(draw(st.integers(30, min(300, max_samples))))
    runs = int(draw(st.integers(1, 5))) if not oddity(draw, 8) else 0
    if kind in ("batch", "4-D"):
        samples = min(samples, max(max_samples // max(runs, 1), 1))
    return Layout(kind, samples, runs)


DTYPES = (
    "float32",
    "int",
    "bool",
    "complex",
    "complex zero",
    "object",
    "str",
    "non-numeric str",
    "float16",
)
CONTAINERS = ("list", "columns", "None entry", "masked", "tuple rows", "saver")


@st.composite
def logs(
    draw: st.DrawFn,
    var: str,
    channels: int,
    layout: Layout,
    *,
    dtypes: Sequence[str] = DTYPES,
    containers: Sequence[str] = CONTAINERS,
    values: bool = True,
) -> tuple[list[str], list[str]]:
    """``(imports, lines)`` defining ``var`` as a measurement (or input) log."""
    shape = layout.shape(channels)
    axis = layout.time_axis()
    imports: list[str] = []
    lines: list[str] = []
    if not shape:
        lines.append(f"{var} = {num(draw(st.sampled_from([1.5, 0.0, NAN])))}")
        return imports, lines
    kind = pick(draw, ["noise", "ar"], ["walk", "zeros", "constant"], k=4)
    seed = draw(SEEDS)
    if kind in ("noise", "ar", "walk"):
        lines.append(f"rng = np.random.default_rng({seed})")
    if kind == "noise":
        lines.append(f"{var} = rng.standard_normal({shape!r})")
    elif kind == "ar":
        a = draw(st.sampled_from([0.9, 0.5, -0.5, 0.99, 1.0]))
        imports.append(LFILTER)
        lines.append(
            f"{var} = lfilter([1.0], [1.0, {-a!r}], rng.standard_normal({shape!r}), axis={axis})"
            f" + rng.standard_normal({shape!r})"
        )
    elif kind == "walk":
        lines.append(f"{var} = np.cumsum(rng.standard_normal({shape!r}), axis={axis})")
    elif kind == "zeros":
        lines.append(f"{var} = np.zeros({shape!r})")
    else:
        c = draw(st.sampled_from([1.0, -3.0, 1e300, 1e-300, 1e154]))
        lines.append(f"{var} = np.full({shape!r}, {num(c)})")
    size = int(np.prod(shape))
    if values and oddity(draw, 10):
        lines.append(f"{var} = {var} * {num(draw(st.sampled_from(SCALES)))}")
    if values and size and oddity(draw, 8):
        where = draw(st.sampled_from([0, size - 1, size // 2]))
        value = draw(st.sampled_from([v for v in WILD if v != 0.0]))
        lines.append(f"{var}.flat[{where}] = {num(value)}")
    if dtypes and oddity(draw, 10):
        dtype = draw(st.sampled_from(list(dtypes)))
        lines.append(
            {
                "float32": f"{var} = {var}.astype(np.float32)",
                "float16": f"{var} = {var}.astype(np.float16)",
                "int": f"{var} = np.round({var}).astype(np.int64)",
                "bool": f"{var} = {var} > 0",
                "complex": f"{var} = {var} + 0.5j",
                "complex zero": f"{var} = {var}.astype(complex)",
                "object": f"{var} = {var}.astype(object)",
                "str": f"{var} = {var}.astype(str)",
                "non-numeric str": f"{var} = np.full(np.shape({var}), 'abc')",
            }[dtype]
        )
    if containers and oddity(draw, 10):
        how = draw(st.sampled_from(list(containers)))
        if how == "list":
            lines.append(f"{var} = {var}.tolist()")
        elif how == "columns":
            lines.append(f"{var} = [np.reshape(row, (-1, 1)) for row in {var}]")
        elif how == "tuple rows":
            lines.append(f"{var} = [tuple(np.ravel(row)) for row in {var}]")
        elif how == "None entry":
            lines.append(f"{var} = list({var})")
            if shape[0]:
                lines.append(f"{var}[{draw(st.sampled_from([0, -1]))}] = None")
        elif how == "masked":
            lines.append(f"{var} = np.ma.masked_array({var}, mask=np.zeros(np.shape({var}), bool))")
            if shape[0]:
                lines.append(f"{var}[{draw(st.sampled_from([0, -1]))}] = np.ma.masked")
        else:  # a filterpy Saver-like object with the log in .z
            imports.append("from types import SimpleNamespace")
            lines.append(f"{var} = SimpleNamespace(z={var})")
    return imports, lines


def add_log(b: Builder, drawn: tuple[list[str], list[str]]) -> None:
    imports, lines = drawn
    b.need(*imports)
    b.setup.extend(lines)


@st.composite
def input_logs(draw: st.DrawFn, b: Builder, m: int, layout: Layout, var: str = "u") -> bool:
    """Maybe add known inputs ``var`` to ``b``; True when they were added."""
    if m == 0 and not oddity(draw, 15):
        return False
    if m > 0 and oddity(draw, 12):
        return False  # the model needs them but they are missing
    if oddity(draw, 10):  # wrong samples or layout
        layout = Layout(
            draw(st.sampled_from(["2-D", "batch", "1-D", "wrong channels"])),
            max(layout.samples + draw(st.sampled_from([1, -1, 0])), 0),
            layout.runs + draw(st.sampled_from([0, 1])),
        )
    add_log(b, draw(logs(var, max(m, 1) if m == 0 else m, layout, containers=("list",))))
    return True


# ---------------------------------------------------------------------------------------------
# Cases per target
# ---------------------------------------------------------------------------------------------

ESTIMATE_IMPORT = "from filterpy_noisecov import LinearModel, NoiseStructure, estimate"


def _kwargs(options: dict[str, str]) -> str:
    return "".join(f", {k}={v}" for k, v in options.items() if v != "None")


@st.composite
def gain_options(draw: st.DrawFn, b: Builder, md: ModelDraw) -> dict[str, str]:
    """How the CM gets its innovation filter: Q0 and R0, a filter gain, neither or both."""
    mode = pick(draw, ["Q0, R0", "filter_gain"], ["neither", "both", "Q0 only"], k=20)
    options: dict[str, str] = {}
    if mode in ("Q0, R0", "both", "Q0 only"):
        b.setup.append(f"Q0 = {draw(covariances(md.g))}")
        options["Q0"] = "Q0"
        if mode != "Q0 only":
            b.setup.append(f"R0 = {draw(covariances(md.p))}")
            options["R0"] = "R0"
    if mode in ("filter_gain", "both"):
        options["filter_gain"] = "L"
        kind = pick(
            draw,
            ["stabilising", "zeros"],
            ["random", "huge", "wrong shape", "scalar", "unstabilising", "nan", "string"],
        )
        L = stabilising_gain(md)
        n, p = md.n, md.p
        if kind == "stabilising":
            b.setup.append(f"L = {array_src(L) if L is not None else f'np.zeros(({n}, {p}))'}")
        elif kind == "zeros":
            b.setup.append(f"L = np.zeros(({n}, {p}))")
        elif kind == "random":
            b.setup.append(f"L = {draw(plain_matrices(n, p)).src}")
        elif kind == "huge":
            b.setup.append(f"L = np.ones(({n}, {p})) * 1e300")
        elif kind == "wrong shape":
            b.setup.append(f"L = np.zeros(({p}, {n + 1}))")
        elif kind == "scalar":
            b.setup.append("L = 0.5")
        elif kind == "unstabilising":
            b.setup.append(f"L = np.ones(({n}, {p})) * 10.0")
        elif kind == "nan":
            b.setup.append(f"L = np.full(({n}, {p}), np.nan)")
        else:
            b.setup.append("L = 'gain'")
    return options


@st.composite
def common_options(draw: st.DrawFn, b: Builder, md: ModelDraw, layout: Layout) -> dict[str, str]:
    """x0, structure and inputs (shared by all methods)."""
    options: dict[str, str] = {}
    runs = layout.runs if layout.kind == "batch" else None
    if chance(draw, 3):
        options["x0"] = draw(initial_states(md.n, runs))
    if chance(draw, 2):
        b.call.append(f"structure = {draw(structures(md.g, md.p))}")
        options["structure"] = "structure"
    if draw(input_logs(b, md.m, layout)):
        options["inputs"] = "u"
    return options


STRAY = {
    "cm": ["P0=np.eye(1)", "variant='3-om'", "return_trajectory=True", "Q_theta=1.0"],
    "threeom": ["n_lags=2", "filter_gain=np.zeros((1, 1))", "burn_in=0", "constraint='psd'"],
    "ekf": ["variant='ekf'", "n_lags=2", "burn_in=0", "filter_gain=np.zeros((1, 1))"],
}


@st.composite
def cm_cases(draw: st.DrawFn) -> Case:
    """``estimate(model, z, method="cm", ...)``."""
    set_tame(draw)
    b = Builder("estimate-cm", [NP, ESTIMATE_IMPORT])
    md = draw(models())
    b.setup.extend(md.setup)
    layout = draw(layouts(MAX_SAMPLES["estimate-cm"]))
    add_log(b, draw(logs("z", md.p, layout)))
    b.call.append(md.call)
    options = draw(gain_options(b, md))
    options |= draw(common_options(b, md, layout))
    if chance(draw, 3):
        options["n_lags"] = counts(draw, COUNTS)
    if chance(draw, 3):
        options["burn_in"] = counts(draw, BURN_INS)
    if chance(draw, 10):
        options["constraint"] = draw(st.sampled_from(["'none'", "'psd'", "'bogus'"]))
    if oddity(draw, 15):
        options["rank_rtol"] = draw(st.sampled_from(["0.5", "0", "2", "'x'", "1e-300"]))
    stray = f", {draw(st.sampled_from(STRAY['cm']))}" if oddity(draw, 20) else ""
    b.call.append(f"result = estimate(model, z, method='cm'{_kwargs(options)}{stray})")
    return b.case()


@st.composite
def recursive_cases(draw: st.DrawFn) -> Case:
    """``estimate(model, z, method="threeom" | "ekf", ...)``."""
    set_tame(draw)
    b = Builder("estimate-recursive", [NP, ESTIMATE_IMPORT])
    method = draw(st.sampled_from(["threeom", "ekf"]))
    md = draw(models(time_varying=True))
    b.setup.extend(md.setup)
    layout = draw(layouts(MAX_SAMPLES["estimate-recursive"]))
    add_log(b, draw(logs("z", md.p, layout)))
    b.call.append(md.call)
    options: dict[str, str] = {}
    if not oddity(draw, 20):
        b.setup.append(f"Q0 = {draw(covariances(md.g))}")
        options["Q0"] = "Q0"
    if not oddity(draw, 20):
        b.setup.append(f"R0 = {draw(covariances(md.p))}")
        options["R0"] = "R0"
    options |= draw(common_options(b, md, layout))
    if chance(draw, 3):
        options["P0"] = draw(covariances(md.n))
    if chance(draw, 4):
        options["parametrisation"] = draw(st.sampled_from(["'linear'", "'log'", "'bogus'"]))
    if method == "threeom" and chance(draw, 3):
        options["variant"] = draw(st.sampled_from(["'slide'", "'3-om'", "'ekf'", "'bogus'"]))
    if oddity(draw, 8):
        options["P_theta0"] = draw(st.sampled_from(["np.eye(2) * 0.1", "1.0", "np.eye(3)", "-1.0"]))
    if oddity(draw, 10):
        options["Q_theta"] = draw(st.sampled_from(["np.eye(2) * 1e-4", "1e-4", "np.eye(3)"]))
    if oddity(draw, 12):
        options["P_xtheta0"] = draw(st.sampled_from(["0.1", f"np.ones(({md.n}, 2))", "1e300"]))
    if chance(draw, 8):
        options["return_trajectory"] = "True"
    stray = f", {draw(st.sampled_from(STRAY[method]))}" if oddity(draw, 20) else ""
    b.call.append(f"result = estimate(model, z, method={method!r}{_kwargs(options)}{stray})")
    return b.case()


@st.composite
def tune_cases(draw: st.DrawFn) -> Case:
    """``tune(kf, zs, ...)`` for a filterpy ``KalmanFilter`` built from the drawn model."""
    set_tame(draw)
    b = Builder("tune", [NP, "from filterpy.kalman import KalmanFilter"])
    md = draw(models(with_G=False, with_D=False))
    n, p = md.n, md.p
    b.setup.extend(md.setup)
    if n and p:
        b.setup.append(f"kf = KalmanFilter(dim_x={n}, dim_z={p})")
        b.setup += ["kf.F = F", "kf.H = H"]
    else:  # filterpy refuses 0 states or outputs: a duck-typed filter
        b.need("from types import SimpleNamespace")
        b.setup.append(
            f"kf = SimpleNamespace(dim_x={n}, dim_z={p}, F=F, H=H, Q=np.eye({n}), R=np.eye({p}), "
            f"B=None, M=np.zeros(({n}, {p})), x=np.zeros(({n}, 1)), P=np.eye({n}), alpha=1.0)"
        )
    if chance(draw, 2):
        b.setup.append(f"kf.Q = {draw(covariances(n))}")
    if chance(draw, 2):
        b.setup.append(f"kf.R = {draw(covariances(p))}")
    if md.B is not None:
        b.setup.append("kf.B = B")
    if chance(draw, 4):
        b.setup.append(f"kf.x = {draw(initial_states(n, None))}")
    if chance(draw, 4):
        b.setup.append(f"kf.P = {draw(covariances(n))}")
    if oddity(draw, 25):
        b.setup.append(f"kf.alpha = {draw(st.sampled_from(['1.02', 'np.nan', 'None']))}")
    if oddity(draw, 25):
        b.setup.append(f"kf.M = np.ones(({n}, {p}))")
    method = pick(draw, ["'cm'", "'threeom'"], ["'bogus'"], k=20)
    limit = MAX_SAMPLES["tune"] if method != "'threeom'" else 400
    layout = draw(
        layouts(
            limit,
            common=("2-D",),
            rare=("1-D", "wrong channels", "transposed", "3-D column", "batch"),
        )
    )
    add_log(b, draw(logs("zs", p, layout)))
    options: dict[str, str] = {}
    if draw(input_logs(b, md.m, layout, var="us")):
        options["us"] = "us"
    if method != "'cm'":
        options["method"] = method
    b.need("from filterpy_noisecov import tune")
    if chance(draw, 2):
        q = pick(draw, ["'full'", "'diagonal'", "'scale'", "'factor'"], ["spec"], k=4)
        options["q_structure"] = draw(structure_specs(n)) if q == "spec" else q
    if chance(draw, 3):
        options["r_structure"] = draw(structure_specs(p))
    if chance(draw, 6):
        options["max_iterations"] = draw(st.sampled_from(["1", "2", "0", "-1", "1.5", "True"]))
    if chance(draw, 8):
        options["tolerance"] = draw(st.sampled_from(["0.0", "-1.0", "np.nan", "1e300"]))
    if chance(draw, 5):
        options["n_lags"] = counts(draw, COUNTS)
    if chance(draw, 5):
        options["burn_in"] = counts(draw, BURN_INS)
    if chance(draw, 8):
        options["constraint"] = draw(st.sampled_from(["'none'", "'bogus'"]))
    b.call.append(f"result = tune(kf, zs{_kwargs(options)})")
    return b.case()


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------

BAD_JSON = (
    "{",
    "[]",
    "null",
    '{"F": "abc", "H": [[1.0]]}',
    '{"F": [[1.0]]}',
    '{"F": [[1.0], [2.0, 3.0]], "H": [[1.0]]}',
    '{"F": [[NaN]], "H": [[1.0]]}',
    '{"F": {"a": 1}, "H": [[1.0]]}',
    '{"F": [[1e400]], "H": [[1.0]]}',
    '{"F": [[true]], "H": [[1]]}',
    '{"F": [[0.5]], "H": [[1.0]], "Q0": "abc"}',
    '{"F": [[0.5]], "H": [[1.0]], "filter_gain": [[0.1], [0.2, 0.3]]}',
    '{"F": [[0.5]], "H": [[1.0]], "dt": [1, 2]}',
    '{"F": [[0.5]], "H": [[1.0]], "R0": {"x": 1}}',
)
BAD_CSV = (
    "",
    "a,b\n",
    "1.0,2.0\n3.0\n",
    "nan\n1.0\n2.0\n",
    "1e400\n1.0\n2.0\n",
    "1.0,,2.0\n",
    "\ufeff1.0\n2.0\n3.0\n",
    "z\n1.0\n",
    " , \n",
)


@st.composite
def cli_cases(draw: st.DrawFn) -> Case:
    """``cli.main(["estimate", model_file, data_file, ...])`` on files in a temporary directory."""
    set_tame(draw)
    b = Builder("cli", [NP, "import json, os, tempfile", "from filterpy_noisecov.cli import main"])
    b.setup.append("d = tempfile.mkdtemp()")
    md = draw(models(max_p=3))
    n, p = md.n, md.p
    model_format = pick(draw, ["json", "npz"], ["bad json", "bad bytes", "suffix", "missing"], k=8)
    model_name = {"npz": "model.npz", "suffix": "model.yaml"}.get(model_format, "model.json")
    b.setup.append(f"model_path = os.path.join(d, {model_name!r})")
    if model_format in ("json", "npz", "suffix"):
        b.setup.extend(md.setup)
        entries = {"F": "F", "H": "H"} | {
            k: k for k, v in (("G", md.G), ("B", md.B), ("D", md.D)) if v is not None
        }
        if md.dt is not None:
            entries["dt"] = md.dt
        if chance(draw, 4):
            entries["Q0"] = draw(covariances(md.g))
        if chance(draw, 4):
            entries["R0"] = draw(covariances(p))
        if chance(draw, 6):
            L = stabilising_gain(md)
            entries["filter_gain"] = array_src(L) if L is not None else f"np.zeros(({n}, {p}))"
        if oddity(draw, 20):
            entries["P0"] = "np.eye(1)"
        if model_format == "npz":
            b.setup.append(
                f"np.savez(model_path, {', '.join(f'{k}={v}' for k, v in entries.items())})"
            )
        else:
            items = ", ".join(f"{k!r}: {v}" for k, v in entries.items())
            b.setup.append(
                f"with open(model_path, 'w') as f:\n    json.dump({{{items}}}, f, "
                "default=lambda a: np.asarray(a).tolist())"
            )
    elif model_format == "bad json":
        b.setup.append(
            f"with open(model_path, 'w') as f:\n    f.write({draw(st.sampled_from(BAD_JSON))!r})"
        )
    elif model_format == "bad bytes":
        b.setup.append("with open(model_path, 'wb') as f:\n    f.write(b'\\xff\\xfe{')")
    data_format = pick(
        draw,
        ["csv", "npy", "npz"],
        ["bad csv", "bad bytes", "suffix", "missing", "npz without z", "directory"],
        k=8,
    )
    layout = draw(layouts(MAX_SAMPLES["cli"], rare=("batch", "1-D", "wrong channels", "scalar")))
    if data_format in ("csv", "suffix"):  # written with np.savetxt: 1-D or 2-D
        layout = Layout("1-D" if layout.kind == "1-D" else "2-D", layout.samples, layout.runs)
    csv_name = {"npy": "data.npy", "npz": "data.npz", "npz without z": "data.npz"}
    data_name = csv_name.get(data_format, "data.txt" if data_format == "suffix" else "data.csv")
    b.setup.append(
        f"data_path = {'d' if data_format == 'directory' else f'os.path.join(d, {data_name!r})'}"
    )
    m = md.m
    if data_format in ("csv", "npy", "npz", "npz without z", "suffix"):
        numeric_only = data_format in ("csv", "suffix")
        add_log(
            b,
            draw(logs("z", p, layout, containers=(), dtypes=() if numeric_only else DTYPES)),
        )
        with_u = m > 0 and not oddity(draw, 10)
        if with_u:
            add_log(b, draw(logs("u", m, layout, containers=(), dtypes=())))
        if data_format in ("csv", "suffix"):
            table = "np.column_stack([z, u])" if with_u else "z"
            header = (
                draw(st.sampled_from(["", "'z0,z1'", "'# comment'"])) if chance(draw, 4) else ""
            )
            extra = f", header={header}, comments=''" if header else ""
            b.setup.append(f"np.savetxt(data_path, {table}, delimiter=','{extra})")
        elif data_format == "npy":
            b.setup.append("np.save(data_path, z)")
        elif data_format == "npz":
            b.setup.append(
                "np.savez(data_path, z=z, u=u)" if with_u else "np.savez(data_path, z=z)"
            )
        else:
            b.setup.append("np.savez(data_path, y=z)")
    elif data_format == "bad csv":
        b.setup.append(
            f"with open(data_path, 'w') as f:\n    f.write({draw(st.sampled_from(BAD_CSV))!r})"
        )
    elif data_format == "bad bytes":
        b.setup.append("with open(data_path, 'wb') as f:\n    f.write(b'\\xff\\xfe1.0')")
    argv = ["'estimate'", "model_path", "data_path"]
    if chance(draw, 3):
        argv += ["'--method'", draw(st.sampled_from(["'threeom'", "'cm'"]))]
    if chance(draw, 4):
        argv += ["'--q-structure'", "'diagonal'"]
    if chance(draw, 4):
        argv += ["'--r-structure'", "'diagonal'"]
    if chance(draw, 3):
        argv += ["'--json'", "os.path.join(d, 'out.json')"]
    else:
        argv += ["'--json'", "'-'"]
    b.call.append(f"rc = main([{', '.join(argv)}])")
    return b.case()


STRATEGIES = {
    "estimate-cm": cm_cases,
    "estimate-recursive": recursive_cases,
    "tune": tune_cases,
    "cli": cli_cases,
}


# ---------------------------------------------------------------------------------------------
# Reducing a reproducer (source-level delta debugging)
# ---------------------------------------------------------------------------------------------


def case_size(case: Case) -> tuple[int, int]:
    """What "smaller" means for reproducers: fewer statements, then fewer characters."""
    return (len(case.setup) + len(case.call), len(case.source()))


def _nodes(tree: ast.AST, kind: type) -> list[Any]:
    return [node for node in ast.walk(tree) if isinstance(node, kind)]


def statement_variants(statement: str) -> Iterator[str]:
    """Simpler versions of one statement: a keyword argument, a dict entry or a pair of
    list items dropped; a large integer in a tuple (a shape) cut to 30, 5 or 1."""
    try:
        tree = ast.parse(statement)
    except SyntaxError:
        return

    def edited(index: int, kind: type, change: Callable[[Any], bool]) -> str | None:
        copy = ast.parse(statement)
        node = _nodes(copy, kind)[index]
        return ast.unparse(copy) if change(node) else None

    def drop_keyword(k: int) -> Callable[[Any], bool]:
        def change(node: Any) -> bool:
            del node.keywords[k]
            return True

        return change

    def drop_entry(k: int) -> Callable[[Any], bool]:
        def change(node: Any) -> bool:
            del node.keys[k], node.values[k]
            return True

        return change

    def drop_pair(k: int) -> Callable[[Any], bool]:
        def change(node: Any) -> bool:
            del node.elts[k : k + 2]
            return True

        return change

    def cut(k: int, to: int) -> Callable[[Any], bool]:
        def change(node: Any) -> bool:
            element = node.elts[k]
            if isinstance(element, ast.Constant) and type(element.value) is int:
                if element.value > to:
                    element.value = to
                    return True
            return False

        return change

    candidates: list[tuple[int, type, Callable[[Any], bool]]] = []
    for i, call in enumerate(_nodes(tree, ast.Call)):
        candidates += [(i, ast.Call, drop_keyword(k)) for k in range(len(call.keywords))]
    for i, mapping in enumerate(_nodes(tree, ast.Dict)):
        candidates += [(i, ast.Dict, drop_entry(k)) for k in range(len(mapping.keys))]
    for i, items in enumerate(_nodes(tree, ast.List)):
        if all(isinstance(e, ast.Constant) and isinstance(e.value, str) for e in items.elts[3:]):
            candidates += [(i, ast.List, drop_pair(k)) for k in range(3, len(items.elts) - 1)]
    for i, items in enumerate(_nodes(tree, ast.Tuple)):
        for k in range(len(items.elts)):
            candidates += [(i, ast.Tuple, cut(k, to)) for to in (1, 5, 30)]
    for index, kind, change in candidates:
        variant = edited(index, kind, change)
        if variant is not None and variant != statement:
            yield variant


def case_variants(case: Case) -> Iterator[Case]:
    """Every one-step simplification of a case: a statement dropped (not the last call)
    or simplified."""
    parts = {"setup": list(case.setup), "call": list(case.call)}
    for part, lines in parts.items():
        removable = range(len(lines) - 1) if part == "call" else range(len(lines))
        for i in removable:
            others = {**parts, part: lines[:i] + lines[i + 1 :]}
            yield Case(case.target, case.imports, tuple(others["setup"]), tuple(others["call"]))
        for i, line in enumerate(lines):
            for variant in statement_variants(line):
                others = {**parts, part: [*lines[:i], variant, *lines[i + 1 :]]}
                yield Case(case.target, case.imports, tuple(others["setup"]), tuple(others["call"]))


def unused_imports_dropped(case: Case) -> Case:
    body = "\n".join((*case.setup, *case.call))
    keep = []
    for line in case.imports:
        names = [part.split(" as ")[-1].strip() for part in line.split("import", 1)[1].split(",")]
        if any(re.search(rf"\b{re.escape(name.split('.')[0])}\b", body) for name in names):
            keep.append(line)
    return Case(case.target, tuple(keep), case.setup, case.call)


def reduce_case(case: Case, still_fails: Callable[[Case], bool], max_runs: int = 400) -> Case:
    """Greedy delta debugging: take the first one-step simplification that still fails,
    until none does (or ``max_runs`` tries)."""
    runs = 0
    improved = True
    while improved and runs < max_runs:
        improved = False
        for variant in case_variants(case):
            if case_size(variant) >= case_size(case):
                continue
            runs += 1
            if still_fails(variant):
                case, improved = variant, True
                break
            if runs >= max_runs:
                break
    return unused_imports_dropped(case)


# ---------------------------------------------------------------------------------------------
# Merging survey reports
# ---------------------------------------------------------------------------------------------


def merge_reports(reports: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Sum the counters of several survey reports and keep the shortest reproducer."""
    out: dict[str, Any] = {"runs": [], "targets": {}}
    for report in reports:
        out["runs"].extend(report.get("runs", []))
        for target, data in report["targets"].items():
            into = out["targets"].setdefault(target, {"stats": {}, "signatures": {}})
            for key, value in data["stats"].items():
                if isinstance(value, dict):
                    bucket = into["stats"].setdefault(key, {})
                    for k, v in value.items():
                        bucket[k] = bucket.get(k, 0) + v
                else:
                    into["stats"][key] = into["stats"].get(key, 0) + value
            for sig, rec in data["signatures"].items():
                have = into["signatures"].get(sig)
                if have is None:
                    into["signatures"][sig] = dict(rec)
                    continue
                have["count"] += rec["count"]
                for k, v in rec.get("outcomes", {}).items():
                    have["outcomes"][k] = have["outcomes"].get(k, 0) + v
                if len(rec["reproducer"]) < len(have["reproducer"]):
                    have["reproducer"] = rec["reproducer"]
                    have["detail"] = rec["detail"]
    return out


def _main(argv: Sequence[str]) -> int:
    if len(argv) < 3 or argv[0] != "merge":
        print("usage: python -m tests.fuzz_strategies merge OUT.json IN.json [IN.json ...]")
        return 2
    reports = []
    for path in argv[2:]:
        with open(path, encoding="utf-8") as handle:
            reports.append(json.load(handle))
    merged = merge_reports(reports)
    with open(argv[1], "w", encoding="utf-8") as handle:
        json.dump(merged, handle, indent=2)
    markdown = (argv[1][:-5] if argv[1].endswith(".json") else argv[1]) + ".md"
    with open(markdown, "w", encoding="utf-8") as handle:
        handle.write(format_markdown(merged))
    print(format_table(merged))
    return 0


# ---------------------------------------------------------------------------------------------
# Formatting reports
# ---------------------------------------------------------------------------------------------

TARGET_TITLES = {
    "estimate-cm": "estimate(method='cm')",
    "estimate-recursive": "estimate(method='threeom' | 'ekf')",
    "tune": "tune(KalmanFilter, zs)",
    "cli": "noisecov estimate (cli.main)",
}


def _counter_text(counter: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counter.items(), key=lambda kv: -kv[1])) or "-"


def format_table(report: dict[str, Any]) -> str:
    """Plain-text summary: outcome counters and the failure signatures per target."""
    lines = ["=" * 100, "fuzz summary", "=" * 100]
    for target, data in report["targets"].items():
        s = data["stats"]
        lines.append(
            f"{TARGET_TITLES.get(target, target)}: {s['examples']} examples "
            f"({s['seconds']:.1f} s in the library), {s['valid_returns']} valid returns, "
            f"{s['documented_errors']} documented errors, {s['failed_examples']} failed, "
            f"{s['rejected']} rejected by the harness"
        )
        lines.append(f"  documented errors: {_counter_text(s['errors_by_class'])}")
        lines.append(f"  documented warnings: {_counter_text(s['warnings_by_class'])}")
        if s["other_warnings"]:
            lines.append(f"  other warnings (not failures): {_counter_text(s['other_warnings'])}")
        lines.append(f"  failures by kind: {_counter_text(s['failures_by_kind'])}")
        signatures = sorted(data["signatures"].items(), key=lambda kv: -kv[1]["count"])
        for signature, rec in signatures:
            lines.append(f"  {rec['count']:6d}  {signature}")
        lines.append("-" * 100)
    return "\n".join(lines)


def format_markdown(report: dict[str, Any]) -> str:
    """Markdown report: counters, a signature table and one reproducer per signature."""
    seeds = ", ".join(str(r.get("seed")) for r in report.get("runs", []))
    out = ["# Fuzz survey", "", f"Runs (hypothesis seeds): {seeds}", ""]
    for target, data in report["targets"].items():
        s = data["stats"]
        out += [
            f"## {target}: {TARGET_TITLES.get(target, target)}",
            "",
            f"{s['examples']} examples: {s['valid_returns']} valid returns, "
            f"{s['documented_errors']} documented errors, {s['failed_examples']} failed examples, "
            f"{s['rejected']} rejected by the harness.",
            "",
            f"* documented errors: {_counter_text(s['errors_by_class'])}",
            f"* documented warnings: {_counter_text(s['warnings_by_class'])}",
            f"* failures by kind: {_counter_text(s['failures_by_kind'])}",
        ]
        if s["other_warnings"]:
            out.append(f"* other warnings (not failures): {_counter_text(s['other_warnings'])}")
        out += ["", "| # | count | kind | signature |", "|---|---|---|---|"]
        signatures = sorted(data["signatures"].items(), key=lambda kv: -kv[1]["count"])
        for i, (signature, rec) in enumerate(signatures, 1):
            cell = signature.replace("|", "\\|")
            out.append(f"| {target}-{i} | {rec['count']} | {rec['kind']} | `{cell}` |")
        out.append("")
        for i, (signature, rec) in enumerate(signatures, 1):
            out += [
                f"### {target}-{i}: {signature}",
                "",
                f"{rec['count']} examples ({_counter_text(rec.get('outcomes', {}))}).",
                "",
                "```",
                rec.get("detail", "").strip(),
                "```",
                "",
                "```python",
                rec["reproducer"],
                "```",
                "",
            ]
    return "\n".join(out)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_main(sys.argv[1:]))
