"""Shared fixtures and the Hypothesis profiles.

The default profile (what ``python -m pytest`` runs, on every machine) is
deterministic: the examples are derived from each test function, not from a
random seed or a local example database, so the README's test command gives the
same verdict everywhere. Explore with ``--hypothesis-seed=N`` (switches to the
``random`` profile, since a derandomized run ignores the seed) or
``HYPOTHESIS_PROFILE=random`` / ``thorough``. A failure found that way is a bug
to fix (and a case to add), never to hide.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

_COMMON = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow], "print_blob": True}
settings.register_profile("default", derandomize=True, database=None, max_examples=40, **_COMMON)
# "default" replaces Hypothesis's own default, which every other profile inherits from:
# the exploring profiles must switch derandomize off themselves, or a seed changes nothing.
settings.register_profile("random", derandomize=False, max_examples=40, **_COMMON)
settings.register_profile("thorough", derandomize=False, max_examples=2000, **_COMMON)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


def pytest_configure(config: pytest.Config) -> None:
    """``--hypothesis-seed`` means "explore with this seed": use the random profile."""
    seed = config.getoption("hypothesis_seed", default=None)
    if seed is not None and "HYPOTHESIS_PROFILE" not in os.environ:
        settings.load_profile("random")


@pytest.fixture
def seed_model():
    from filterpy_noisecov import LinearModel

    return LinearModel([[0.9]], [[1.0]])


@pytest.fixture
def two_state():
    """A 2-state, 2-output model with full Q and R, and its true covariances."""
    from filterpy_noisecov import LinearModel

    F = np.array([[0.8, 0.3], [-0.2, 0.6]])
    H = np.array([[1.0, 0.0], [0.5, 1.0]])
    Q = np.array([[0.4, 0.1], [0.1, 0.3]])
    R = np.array([[0.5, 0.2], [0.2, 0.8]])
    return LinearModel(F, H), Q, R
