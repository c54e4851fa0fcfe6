"""Refinement: re-estimate with the gain of the estimate until it stops moving."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from .._gain import usable_filter
from .._linalg import FloatArray
from .._model import LinearModel
from .._result import CMEstimate
from .._warnings import collected, reissue, warn
from ..exceptions import (
    ConvergenceWarning,
    ModelError,
    NoiseCovError,
    UnstableFilterError,
)

__all__ = [
    "DEFAULT_MAX_ITERATIONS",
    "DEFAULT_TOLERANCE",
    "GAIN_MEMORY",
    "check_refine",
    "check_tolerance",
    "refined",
]

#: Most estimation passes of a refined CM.
DEFAULT_MAX_ITERATIONS = 5
#: Refinement stops when no parameter moved by more than this many standard errors.
DEFAULT_TOLERANCE = 0.25
#: Share of the previous pass's covariances mixed into the next pass's gain (see refined).
GAIN_MEMORY = 0.01


def refined(
    model: LinearModel,
    one_pass: Callable[[FloatArray, str], CMEstimate],
    start_gain: FloatArray,
    gain_source: str,
    notes: tuple[str, ...],
    max_iterations: int,
    tolerance: float,
    start: tuple[FloatArray, FloatArray] | None,
    measurement_share: FloatArray | None = None,
    n_samples: int = 1,
) -> CMEstimate:
    """Re-estimate with the gain of each estimate until it stops moving (see estimate_cm).

    ``measurement_share`` (a log with missing samples: the share of samples each output
    reports): a pass whose gain diverges through the gaps (``UnstableFilterError``) is
    made again with the gain of ``R`` scaled by ``1 / share`` (see :func:`share_scaled`),
    which suits a rarely reporting, precise sensor.

    The gain of the next pass is the usable filter (R floored, stability
    margin, see :mod:`filterpy_noisecov._gain`) of ``Q_mean + 0.01 Q_prev`` and
    ``R_mean + 0.01 R_prev``: ``Q_mean`` averages the last two estimates (the
    estimate-then-gain map often overshoots, so plain iteration oscillates about
    its fixed point; the average converges), ``Q_prev``, ``R_prev`` are the
    covariances behind the current gain (``start``, e.g. ``Q0``, ``R0``, at
    first). A noisy first pass from a far-off filter often projects to a
    singular ``Q_hat``; the 1 % memory and the margin keep every gain
    stabilising and cost nothing at the fixed point. Only the last pass's
    warnings are issued.
    """
    gain, source = start_gain, gain_source
    history: list[FloatArray] = []
    previous: CMEstimate | None = None
    Q_prev, R_prev = (None, None) if start is None else start
    moved = np.inf
    for passes in range(1, max_iterations + 1):
        with collected() as caught:
            behind = None if Q_prev is None or R_prev is None else (Q_prev, R_prev)
            est = _pass(model, one_pass, gain, source, behind, measurement_share, n_samples)
        history.append(np.asarray(est.theta))
        if previous is not None:
            se = np.maximum(est.standard_errors, 1e-300)
            moved = float(np.max(np.abs(history[-1] - history[-2]) / se))
            if moved <= tolerance:
                break
        if passes == max_iterations:
            break
        Q_mean = est.Q if previous is None else 0.5 * (est.Q + previous.Q)
        R_mean = est.R if previous is None else 0.5 * (est.R + previous.R)
        previous = est
        Q_next = np.asarray(Q_mean) if Q_prev is None else Q_mean + GAIN_MEMORY * Q_prev
        R_next = np.asarray(R_mean) if R_prev is None else R_mean + GAIN_MEMORY * R_prev
        try:
            usable = usable_filter(
                model, Q_next, R_next, n_samples=est.n_samples, q_scale=_q_scale(est)
            )
        except NoiseCovError:
            break  # keep the last estimate; the loop did not converge
        Q_prev, R_prev = usable.Q, usable.R
        gain, source = usable.gain.filter_gain, "steady-state gain of the previous estimate"
    reissue(caught)
    converged = moved <= tolerance or max_iterations == 1
    if not converged:
        warn(
            f"the refinement did not converge in {len(history)} pass(es): the last pass moved "
            f"a parameter by {moved:.3g} standard errors (tolerance {tolerance:g}); the estimate "
            "may depend on the starting gain: pass max_iterations=... or better Q0, R0.",
            ConvergenceWarning,
        )
    return replace(
        est,
        variant=f"{gain_source}, refined",
        notes=est.notes + notes,
        passes=len(history),
        refinement_converged=converged,
        pass_history=tuple(history),
    )


def _pass(
    model: LinearModel,
    one_pass: Callable[[FloatArray, str], CMEstimate],
    gain: FloatArray,
    source: str,
    behind: tuple[FloatArray, FloatArray] | None,
    share: FloatArray | None,
    n_samples: int,
) -> CMEstimate:
    """One pass; where its gain diverges through the gaps of the log, one with the gain of
    the covariances ``behind`` it, ``R`` per reporting ``share``."""
    try:
        return one_pass(gain, source)
    except UnstableFilterError:
        if share is None or behind is None:
            raise
    Q, R = behind
    gain = usable_filter(model, Q, share_scaled(R, share), n_samples=n_samples).gain.filter_gain
    return one_pass(gain, source + ", R per reporting share (the plain gain diverges in the gaps)")


def share_scaled(R: FloatArray, share: FloatArray | None) -> FloatArray:
    """``D^-1/2 R D^-1/2`` with ``D = diag(share)``: the measurement noise per unit of
    information of outputs that report a share of the time (``R`` itself for None).

    A sensor that reports every 10th step with variance ``r`` carries the information of
    one with variance ``10 r`` at every step; the steady-state gain of the scaled ``R``
    suits the filter that runs through the gaps (the gain of the unscaled one can make it
    unstable: a precise, rare sensor would get a gain fit for a precise, constant one).
    """
    if share is None:
        return R
    root = 1.0 / np.sqrt(np.maximum(share, 1e-12))
    return np.asarray(R * root[:, None] * root[None, :])


def _q_scale(est: CMEstimate) -> float:
    """Largest standard error of the Q parameters (where a lift search starts)."""
    k_q = est.structure.Q.n_parameters
    se = np.asarray(est.standard_errors)[:k_q]
    return float(np.nanmax(se, initial=0.0)) if se.size else 0.0


def check_refine(refine: object, batched: bool) -> bool:
    if not isinstance(refine, (bool, np.bool_)):
        raise ModelError(f"refine must be True or False, got {refine!r}.")
    if refine and batched:
        raise ModelError(
            "refine=True runs per log but measurements hold a batch of logs; loop over the runs "
            "(one estimate each), or use refine=False for one vectorised pass."
        )
    return bool(refine)


def check_tolerance(tolerance: object) -> float:
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float, np.floating)):
        raise ModelError(
            f"tolerance must be a positive number of standard errors, got {tolerance!r}."
        )
    value = float(tolerance)
    if not (np.isfinite(value) and value > 0):
        raise ModelError(
            f"tolerance must be a positive number of standard errors, got {tolerance!r}."
        )
    return value
