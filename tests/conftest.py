"""Shared fixtures and the Hypothesis profiles (``ci`` is selected by .ci/run)."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    derandomize=True,
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    print_blob=True,
)
settings.register_profile("dev", max_examples=60, deadline=None)
settings.register_profile("thorough", max_examples=2000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))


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
