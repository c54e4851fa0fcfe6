"""Exception and warning classes raised by filterpy_noisecov.

Every error subclasses :class:`NoiseCovError`, itself a :class:`ValueError`, so
``except ValueError`` keeps working for callers that do not care about the
details.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "BoundaryWarning",
    "ConvergenceWarning",
    "CovarianceError",
    "DataError",
    "DimensionError",
    "DivergenceError",
    "DivergenceWarning",
    "FileFormatError",
    "FlatLikelihoodWarning",
    "IdentifiabilityError",
    "IndefiniteEstimateWarning",
    "ModelError",
    "NoiseCovError",
    "NoiseCovWarning",
    "ShortLogWarning",
    "StartWarning",
    "TuningWarning",
    "UnstableFilterError",
]


class NoiseCovError(ValueError):
    """Base class of every error raised by filterpy_noisecov."""


class FileFormatError(NoiseCovError):
    """A model or data file of the command line, or a saved ``CMStatistics`` file, cannot be
    read or has the wrong content (or file version)."""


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
    """The requested noise parameters cannot be told apart from the data.

    Attributes
    ----------
    report : IdentifiabilityReport or None
        The rank test that failed (rank, invisible directions).
    hints : tuple
        The structure changes that were checked to be identifiable, as
        ``Hint`` records (the message spells them out).
    context : dict
        What an adapter needs to re-check its own fixes (model, structure,
        filter gain, lags).
    """

    def __init__(
        self,
        message: str,
        *,
        report: Any = None,
        hints: tuple[Any, ...] = (),
        context: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(message)
        self.report = report
        self.hints = hints
        self.context = {} if context is None else context


class NoiseCovWarning(UserWarning):
    """Base class of the warnings issued by filterpy_noisecov."""


class IndefiniteEstimateWarning(NoiseCovWarning):
    """An unconstrained estimate of Q or R has a negative eigenvalue."""


class BoundaryWarning(NoiseCovWarning):
    """The PSD-constrained estimate has a zero eigenvalue of Q or R (it sits on the boundary).

    The data are consistent with zero in that direction, but a filter needs
    ``R > 0`` and a stabilising gain; the tuning adapters write back a floored
    copy and report the floor.
    """


class ShortLogWarning(NoiseCovWarning):
    """A parameter's standard error is larger than half its size: the log is too short."""


class StartWarning(NoiseCovWarning):
    """The first measurement lies far outside the prior of the first state (``x0``, ``P0``):
    the likelihood then explains the jump with noise, and the estimate is biased by the start."""


class TuningWarning(NoiseCovWarning):
    """The tuned filter needed a floor to be usable, or fails the innovation tests."""


class FlatLikelihoodWarning(NoiseCovWarning):
    """The likelihood of a nonlinear filter is flat in some direction of ``(Q, R)``: the
    data cannot tell those parameters apart (the warning names the direction), so their
    standard errors are NaN and the estimate along it is arbitrary."""


class ConvergenceWarning(NoiseCovWarning):
    """An iterative solver stopped at its iteration limit before converging."""


class DivergenceError(NoiseCovError):
    """A recursive estimator produced NaN/inf or lost positive definiteness."""


class DivergenceWarning(NoiseCovWarning):
    """Some runs of a batched recursive estimate diverged (they are flagged)."""
