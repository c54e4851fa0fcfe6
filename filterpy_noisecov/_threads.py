"""One BLAS thread for the passes over a whole log.

The data passes multiply tall, skinny arrays (``(N, p) @ (p, n)``, ``(p, N) @ (N, p)``):
a few flops per sample and nothing for a second thread to share. OpenBLAS still
splits them over its threads, and when the other cores are busy (another process,
or a process pool of logs) every product waits for a descheduled thread: 40x
slower products were measured on a 2-core machine. The passes therefore run
with the BLAS limited to one thread; the dense ``n x n`` algebra of the design
keeps the caller's setting.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import wraps
from typing import Any, ParamSpec, TypeVar

from threadpoolctl import ThreadpoolController

__all__ = ["blas_limited", "one_blas_thread"]

_P = ParamSpec("_P")
_T = TypeVar("_T")

_controllers: list[Any] = []  # the BLAS libraries, found once on first use


def _blas_libraries() -> list[Any]:
    if not _controllers:
        found = ThreadpoolController().select(user_api="blas").lib_controllers
        _controllers.extend(found or [None])  # None marks "looked, found none"
    return [lib for lib in _controllers if lib is not None]


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block with every loaded BLAS library limited to one thread (re-entrant)."""
    libraries = _blas_libraries()
    before = [lib.get_num_threads() for lib in libraries]
    changed = [(lib, n) for lib, n in zip(libraries, before, strict=True) if n != 1]
    for lib, _ in changed:
        lib.set_num_threads(1)
    try:
        yield
    finally:
        for lib, n in changed:
            lib.set_num_threads(n)


def blas_limited(function: Callable[_P, _T]) -> Callable[_P, _T]:
    """Decorator: run ``function`` under :func:`one_blas_thread`."""

    @wraps(function)
    def limited(*args: _P.args, **kwargs: _P.kwargs) -> _T:
        with one_blas_thread():
            return function(*args, **kwargs)

    return limited
