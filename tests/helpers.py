"""Small helpers shared by the tests."""

import numpy as np


def readonly_copy(array):
    """A read-only copy, to prove that functions do not write to their inputs."""
    out = np.array(array, dtype=float, copy=True)
    out.flags.writeable = False
    return out
