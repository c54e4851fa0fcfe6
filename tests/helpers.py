"""Small helpers shared by the tests."""

import contextlib
import warnings

import numpy as np


def readonly_copy(array):
    """A read-only copy, to prove that functions do not write to their inputs."""
    out = np.array(array, dtype=float, copy=True)
    out.flags.writeable = False
    return out


@contextlib.contextmanager
def expect_warnings(*categories):
    """Every listed warning category must be issued, and nothing else.

    ``pytest.warns`` checks one category and passes the rest on; estimates on short or
    degenerate logs legitimately issue several documented warnings at once.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield caught
    seen = {w.category for w in caught}
    missing = [c.__name__ for c in categories if not any(issubclass(s, c) for s in seen)]
    extra = [str(w.message) for w in caught if not issubclass(w.category, categories)]
    assert not missing, f"expected {missing}, got {[w.category.__name__ for w in caught]}"
    assert not extra, f"unexpected warnings: {extra}"
