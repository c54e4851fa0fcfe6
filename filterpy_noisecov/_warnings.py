"""Warnings that point at the caller's line, and collecting them across refinement passes."""

from __future__ import annotations

import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["collected", "reissue", "warn"]

_PACKAGE = __name__.rpartition(".")[0]


def _outside_stacklevel() -> int:
    """``stacklevel`` for :func:`warnings.warn`: the first frame outside this package."""
    frame = sys._getframe(2)  # the caller of warn()
    level = 2
    while frame is not None and frame.f_globals.get("__name__", "").startswith(_PACKAGE):
        frame = frame.f_back  # type: ignore[assignment]
        level += 1
    return level


def warn(message: str, category: type[Warning]) -> None:
    """``warnings.warn`` attributed to the user's code, not to a module of this package."""
    warnings.warn(message, category, stacklevel=_outside_stacklevel())


@contextmanager
def collected() -> Iterator[list[warnings.WarningMessage]]:
    """Catch every warning raised inside (to re-issue only those of the pass that is kept)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield caught


def reissue(caught: list[warnings.WarningMessage]) -> None:
    """Issue caught warnings again, at the caller's line."""
    for item in caught:
        warnings.warn(item.message, item.category, stacklevel=_outside_stacklevel())
