"""Exception and warning classes raised by filterpy_noisecov.

Every error subclasses :class:`NoiseCovError`, itself a :class:`ValueError`, so
``except ValueError`` keeps working for callers that do not care about the
details.
"""

from __future__ import annotations

__all__ = [
    "ConvergenceWarning",
    "CovarianceError",
    "DataError",
    "DimensionError",
    "DivergenceError",
    "DivergenceWarning",
    "IdentifiabilityError",
    "IndefiniteEstimateWarning",
    "ModelError",
    "NoiseCovError",
    "NoiseCovWarning",
    "UnstableFilterError",
]


class NoiseCovError(ValueError):
    """Base class of every error raised by filterpy_noisecov."""


class DimensionError(NoiseCovError):
    """An array has the wrong number of dimensions or the wrong shape."""


class DataError(NoiseCovError):
    """Measurement data are unusable: non-finite values or too few samples."""


class ModelError(NoiseCovError):
    """The model cannot be used the way it was asked to (e.g. continuous time)."""


class UnstableFilterError(ModelError):
    """The innovation filter's error dynamics ``F - K_p H`` are not stable."""


class CovarianceError(NoiseCovError):
    """A covariance matrix is not symmetric or not positive (semi)definite."""


class IdentifiabilityError(NoiseCovError):
    """The requested noise parameters cannot be told apart from the data."""


class NoiseCovWarning(UserWarning):
    """Base class of the warnings issued by filterpy_noisecov."""


class IndefiniteEstimateWarning(NoiseCovWarning):
    """An unconstrained estimate of Q or R has a negative eigenvalue."""


class ConvergenceWarning(NoiseCovWarning):
    """An iterative solver stopped at its iteration limit before converging."""


class DivergenceError(NoiseCovError):
    """A recursive estimator produced NaN/inf or lost positive definiteness."""


class DivergenceWarning(NoiseCovWarning):
    """Some runs of a batched recursive estimate diverged (they are flagged)."""
