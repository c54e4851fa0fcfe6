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


def far_off_logs(n_runs=24, n_far=3, rng=3):
    """Nile-like logs shifted to start at 5, the last ``n_far`` left near 1000 (far outside
    a prior at 0): with rng=3 and 24 runs, runs 21, 22 and 23 diverge at samples 45, 19
    and 17 under 3-OM (the others do not)."""
    r = np.random.default_rng(rng)
    level = 1000.0 + np.cumsum(r.standard_normal((n_runs, 100)) * 40.0, axis=1)
    z = (level + r.standard_normal((n_runs, 100)) * 120.0)[..., None]
    shifted = z - z[:, :1] + 5.0
    shifted[n_runs - n_far :] = z[n_runs - n_far :]
    return shifted
