"""glibc's allocator thresholds, for the process-pool and Dask-worker rows.

A fresh process's allocator maps each block of 128 KiB or more from the system
afresh, and raises that threshold only to the largest block freed so far (a block
of that size is still mapped each time); setting either variable below turns the
adaptation off. ``distributed`` starts its workers with
``MALLOC_TRIM_THRESHOLD_=65536``, and a variable already in ``os.environ`` takes
precedence over its configuration. The rows therefore set (or remove) both
variables in ``os.environ`` while their worker processes start, and restore it.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

__all__ = ["DEFAULT", "RAISED", "environment"]

#: Large blocks from the heap, kept for the next task (up to 128 MiB per process).
RAISED: dict[str, str | None] = {
    "MALLOC_MMAP_THRESHOLD_": str(2**26),
    "MALLOC_TRIM_THRESHOLD_": str(2**27),
}
#: Neither variable set: the machine's (or distributed's) defaults.
DEFAULT: dict[str, str | None] = dict.fromkeys(RAISED)


@contextmanager
def environment(values: Mapping[str, str | None]) -> Iterator[None]:
    """``os.environ`` with ``values`` set (``None``: removed) for the processes started in
    the block, as it was afterwards (also what a ``distributed`` nanny wrote into it)."""
    before = {k: os.environ.get(k) for k in values}
    for key, value in values.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
    try:
        yield
    finally:
        for key, value in before.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
