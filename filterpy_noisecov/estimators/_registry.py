"""The estimator registry: one options dataclass and one entry function per method.

Every estimator is a module under ``estimators/`` with

* a frozen options dataclass derived from :class:`Options` (every knob, its
  default and its documentation in one place; ``cli`` metadata on a field
  makes it a command-line flag), and
* one entry function ``run(model, data, options) -> NoiseCovEstimate``,

registered with :func:`register`. :func:`filterpy_noisecov.estimate`, the
adapters (``tune``, ``estimate_statespace``) and the command line find methods
and validate option names here, so adding an estimator touches none of them.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

from numpy.typing import ArrayLike

from .._model import LinearModel, NoiseStructure
from .._result import NoiseCovEstimate
from ..exceptions import ModelError

__all__ = [
    "Data",
    "Estimator",
    "Options",
    "cli_option",
    "count_flag",
    "documented",
    "get",
    "make_options",
    "methods",
    "positive_flag",
    "register",
    "unregister",
]


@dataclass(frozen=True)
class Data:
    """One log (or a batch of equal-length logs) and how it starts.

    Attributes
    ----------
    measurements : (N, p) or (n_runs, N, p) array_like, or list of (N_i, p)
        Time-first measurements; a list of logs is a pooled fleet (methods
        registered with ``fleets=True``).
    inputs : (N, m) or (n_runs, N, m) array_like, optional
        Known inputs (required when the model has ``B``/``D``); a list per log
        for a fleet.
    x0 : (n,) or (n_runs, n) array_like, optional
        Prior state estimate ``x[0|-1]`` of the first measurement (zeros); a list
        per log for a fleet.
    """

    measurements: ArrayLike
    inputs: ArrayLike | None = None
    x0: ArrayLike | None = None


def count_flag(minimum: int) -> Callable[[str], int]:
    """A command-line parser of integers of at least ``minimum``."""

    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise ValueError(f"expected an integer >= {minimum}, got {value}")
        return value

    return parse


def positive_flag(text: str) -> float:
    """A command-line parser of finite positive numbers."""
    value = float(text)
    if not 0 < value < float("inf"):
        raise ValueError(f"expected a positive number, got {text!r}")
    return value


def cli_option(default: Any, parse: Callable[[str], Any], help: str) -> Any:
    """A dataclass field that is also a ``noisecov estimate`` flag (``--name-with-dashes``)."""
    return field(default=default, metadata={"cli": {"type": parse, "help": help}})


@dataclass(frozen=True)
class Options:
    """Options every estimator takes.

    Parameters
    ----------
    Q0, R0 : array_like, optional
        Initial guesses of ``Q`` (in the coordinates of the model's ``G``) and ``R``.
    structure : NoiseStructure, optional
        Which entries of ``Q`` and ``R`` are free (default: both full).
    """

    Q0: ArrayLike | None = None
    R0: ArrayLike | None = None
    structure: NoiseStructure | None = None

    #: Options the tuning adapters set (unless the caller does), e.g. ``{"refine": True}``.
    TUNING: ClassVar[Mapping[str, Any]] = {}


OptionsT = TypeVar("OptionsT", bound=Options)


@dataclass(frozen=True)
class Estimator:
    """A registered method.

    Attributes
    ----------
    name : str
        The ``method=`` name.
    options : type
        Its options dataclass (a subclass of :class:`Options`).
    run : callable
        ``run(model, data, options) -> NoiseCovEstimate``.
    description : str
        One line for help texts.
    fleets : bool, default False
        Whether ``run`` takes a list of logs of any lengths (a pooled fleet) as
        ``data.measurements``; :func:`filterpy_noisecov.estimate` refuses one for the
        other methods.
    """

    name: str
    options: type[Options]
    run: Callable[[LinearModel, Data, Any], NoiseCovEstimate]
    description: str
    fleets: bool = False

    def option_names(self) -> tuple[str, ...]:
        """The options this method takes."""
        return tuple(f.name for f in dataclasses.fields(self.options))


_REGISTRY: dict[str, Estimator] = {}


def register(estimator: Estimator) -> Estimator:
    """Make ``estimator`` available under its name (replacing one of the same name)."""
    if not issubclass(estimator.options, Options):
        raise ModelError(f"the options of {estimator.name!r} must derive from Options.")
    _REGISTRY[estimator.name] = estimator
    return estimator


def unregister(name: str) -> None:
    """Remove a registered method (for tests that register a toy one)."""
    _REGISTRY.pop(name, None)


def methods() -> tuple[str, ...]:
    """Names of the registered methods, in registration order."""
    return tuple(_REGISTRY)


def get(method: object) -> Estimator:
    """The registered estimator called ``method``."""
    if not isinstance(method, str) or method not in _REGISTRY:
        raise ModelError(f"method must be one of {methods()}, got {method!r}.")
    return _REGISTRY[method]


def make_options(
    method: str,
    given: Mapping[str, Any],
    *,
    tuning: Mapping[str, Any] | None = None,
    sources: Mapping[str, str] | None = None,
) -> Options:
    """The options object of ``method`` from keyword arguments, checking every name.

    ``tuning`` holds what an adapter knows (``Q0``, ``R0``, ``structure``,
    ``P0``...): those the method takes are used, with the method's
    :attr:`Options.TUNING` defaults, and the caller may not set them again
    (``sources`` says where the adapter takes each of them from, for the message).
    A name no method takes, or one that belongs to another method, raises a
    :class:`ModelError` that says which method owns it.
    """
    estimator = get(method)
    names = set(estimator.option_names())
    stray = sorted(set(given) - names)
    if stray:
        raise ModelError(_stray_message(method, stray))
    values = dict(estimator.options.TUNING) if tuning is not None else {}
    if tuning is not None:
        taken = sorted(set(given) & {k for k in tuning if k in names})
        if taken:
            where = sources or {}
            spelled = "; ".join(
                f"{name}: set {where[name]}" if name in where else name for name in taken
            )
            raise ModelError(
                f"option(s) {', '.join(taken)} come from the filter or system being tuned, not "
                f"from keyword options ({spelled})."
            )
        values.update({k: v for k, v in tuning.items() if k in names})
    values.update(given)
    return estimator.options(**values)


def _stray_message(method: str, stray: list[str]) -> str:
    owners = {name: [m for m, e in _REGISTRY.items() if name in e.option_names()] for name in stray}
    described = ", ".join(
        f"{name} (for method={owners[name]})" if owners[name] else f"{name} (no method takes it)"
        for name in stray
    )
    return f"option(s) {described} do not apply to method={method!r}; remove them."


def option_docs(options: type[Options]) -> str:
    """The numpydoc ``Parameters`` entries of an options class and its bases."""
    blocks = []
    for cls in reversed(options.__mro__):
        doc = inspect.getdoc(cls) if cls is not object else None
        match = re.search(r"Parameters\n-+\n(.*?)(?:\n\n[A-Z][a-z]+\n-+\n|\Z)", doc or "", re.S)
        if match and "Options" in cls.__name__:
            blocks.append(match.group(1).rstrip())
    return "\n".join(blocks)


F = TypeVar("F", bound=Callable[..., Any])


def documented(options: type[Options]) -> Callable[[F], F]:
    """Give a ``(model, data..., **options)`` function the options as keyword parameters.

    Its ``__signature__`` lists every field of ``options`` (with its default)
    and its docstring's ``{options}`` placeholder becomes their documentation,
    so each option is written once, in the options class.
    """

    def decorate(function: F) -> F:
        signature = inspect.signature(function)
        params = [p for p in signature.parameters.values() if p.kind is not p.VAR_KEYWORD]
        params += [
            inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=f.default)
            for f in dataclasses.fields(options)
        ]
        function.__signature__ = signature.replace(parameters=params)  # type: ignore[attr-defined]
        indent = " " * 4
        text = "\n".join(
            indent + line if line else line for line in option_docs(options).split("\n")
        )
        function.__doc__ = (function.__doc__ or "").replace(indent + "{options}", text)
        return function

    return decorate
