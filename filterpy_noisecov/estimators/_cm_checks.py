"""Checks of the correlation method's start-up, shared by its gap-free and gapped passes."""

from __future__ import annotations

import numpy as np

from .._linalg import FloatArray
from .._model import LinearModel
from .._warnings import warn
from ..exceptions import DataError, ShortLogWarning
from ._memo import GainFacts

__all__ = ["BURN_IN_WARN", "MAX_START_ERROR", "check_start", "warn_capped_burn_in"]


#: A first innovation this many times the data's RMS means x0 does not describe the log.
MAX_START_ERROR = 1e10


def check_start(
    model: LinearModel,
    z: FloatArray,
    u: FloatArray,
    start: FloatArray,
    rms: float,
    observed: np.ndarray | None = None,
) -> None:
    """Refuse an x0 so far from the data that its start-up transient would swamp the log
    (``observed``: the mask of a log with missing entries, zero in ``z``)."""
    first = z[..., 0, :]
    if start.any():  # the default x0 = 0 predicts zero
        first = first - start @ model.H.T
    if model.n_inputs:
        first = first - u[..., 0, :] @ model.D.T
    if observed is not None:
        first = first * observed[..., 0, :]
    with np.errstate(over="ignore", invalid="ignore"):
        worst = float(np.max(np.abs(first), initial=0.0))
    if not np.isfinite(worst) or worst > MAX_START_ERROR * max(rms, np.finfo(float).tiny):
        raise DataError(
            f"x0 puts the first innovation at {worst:.3g}, more than {MAX_START_ERROR:.0e} times "
            f"the measurements' RMS ({rms:.3g}): the filter's start-up transient would swamp "
            "the estimate; give x0 near the state of the first measurement (default: zeros)."
        )


#: A default burn-in that leaves more than this share of the start-up transient warns.
BURN_IN_WARN = 0.1


def warn_capped_burn_in(facts: GainFacts, burn: int) -> None:
    """ShortLogWarning when the capped default burn-in leaves much of the start-up transient."""
    left = facts.transient_left(burn)
    if left > BURN_IN_WARN:
        warn(
            f"the log is short for this filter's start-up: the default burn-in ({burn} samples, "
            f"10 % of the log) leaves {100 * left:.0f} % of the initial error "
            f"(||Fbar^{burn}|| = {left:.2g}); the estimate may be biased by x0: give x0 near the "
            "first state, a faster filter gain, or a longer log (burn_in=... to override).",
            ShortLogWarning,
        )
