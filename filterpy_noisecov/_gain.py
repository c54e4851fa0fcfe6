"""Steady-state Kalman gains, and the rule that makes an estimate a usable filter.

Gain forms (see the Theory docs): the *filter* gain ``L`` (filterpy's ``K``)
updates ``x[k|k] = x[k|k-1] + L e[k]``; the *predictor* gain ``K_p = F L`` (what
``control.dlqe`` returns) propagates ``x[k+1|k] = F x[k|k-1] + K_p e[k]``.

An estimate may sit on the PSD boundary (``R = 0``, or ``Q`` singular along
some direction): the data allow it, but a filter built from it may not be
usable (``R`` must be invertible; a direction with no process noise makes the
filter stop correcting it, so its error dynamics become marginally stable).
:func:`usable_filter` applies two documented rules before anything is written
back to a filter:

* **R floor**: ``R`` is raised where needed so that ``S^-1/2 R S^-1/2 >=``
  :data:`R_FLOOR` ``I``, with ``S = H P H^T + R`` the innovation covariance
  (the same rule in any units of each output channel);
* **stability margin**: the closed loop ``F - K_p H`` must forget its start
  within a tenth of the log: its time constant ``-1 / log(rho)`` may be at most
  ``n_samples /`` :data:`MIN_TIME_CONSTANTS` samples (a filter with a longer
  memory cannot be checked against the log it was tuned on). When it is not,
  ``Q`` is raised along its zero-eigenvalue directions by the smallest amount
  that meets the margin.

Both adjustments are reported, never hidden.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from ._linalg import FloatArray, project_psd, spectral_radius
from ._model import LinearModel
from ._validation import as_covariance
from .exceptions import CovarianceError, ModelError, NoiseCovError

__all__ = [
    "BURN_IN_DECAY",
    "BURN_IN_MAX_FRACTION",
    "MIN_TIME_CONSTANTS",
    "R_FLOOR",
    "SteadyStateGain",
    "UsableFilter",
    "burn_in_for",
    "steady_state_gain",
    "transient_left",
    "usable_filter",
]

#: Eigenvalues of a written-back R are at least this fraction of the innovation covariance's.
R_FLOOR = 1e-6
#: A usable filter's closed loop has a time constant of at most n_samples / MIN_TIME_CONSTANTS.
MIN_TIME_CONSTANTS = 10.0
#: Eigenvalues of Q below this fraction of its scale are the directions a lift may raise.
Q_NULL_RTOL = 1e-8
#: Default burn-in: drop innovations until ``||Fbar^b||_2`` has decayed to this ...
BURN_IN_DECAY = 1e-2
#: ... but never more than this fraction of the log.
BURN_IN_MAX_FRACTION = 0.1


class SteadyStateGain(NamedTuple):
    """Steady-state Kalman filter for given noise covariances.

    Attributes
    ----------
    filter_gain : (n, p) array
        ``L = P H^T S^-1`` (filterpy's ``K``).
    predictor_gain : (n, p) array
        ``K_p = F L`` (``control.dlqe``'s gain).
    prior_covariance : (n, n) array
        ``P = Cov(x[k] - x[k|k-1])``, the stabilising DARE solution.
    posterior_covariance : (n, n) array
        ``Cov(x[k] - x[k|k]) = (I - L H) P``.
    innovation_covariance : (p, p) array
        ``S = H P H^T + R``.
    """

    filter_gain: FloatArray
    predictor_gain: FloatArray
    prior_covariance: FloatArray
    posterior_covariance: FloatArray
    innovation_covariance: FloatArray


def steady_state_gain(model: LinearModel, Q: ArrayLike, R: ArrayLike) -> SteadyStateGain:
    """Steady-state Kalman gain of ``model`` for noise covariances ``(Q, R)``.

    Solves the filter DARE ``P = F P F^T - F P H^T (H P H^T + R)^-1 H P F^T + G Q G^T``.

    Parameters
    ----------
    model : LinearModel
        Discrete-time model.
    Q : (g, g) array_like
        Process-noise covariance (PSD) in the coordinates of ``model.G``.
    R : (p, p) array_like
        Measurement-noise covariance (positive definite).

    Returns
    -------
    SteadyStateGain

    Raises
    ------
    CovarianceError
        ``Q`` not symmetric PSD or ``R`` not symmetric positive definite.
    ModelError
        No stabilising solution exists (e.g. an unstable mode that is not
        detectable through ``H`` or not excited by ``G Q G^T``, such as a
        random walk with ``Q = 0``).

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, steady_state_gain
    >>> gain = steady_state_gain(LinearModel([[0.9]], [[1.0]]), 0.5, 1.0)
    >>> P = float(gain.prior_covariance[0, 0])
    >>> bool(abs(P - (0.81 * P - 0.81 * P**2 / (P + 1) + 0.5)) < 1e-12)  # the scalar DARE
    True
    >>> round(float(gain.filter_gain[0, 0]), 4), round(float(gain.predictor_gain[0, 0]), 4)
    (0.4678, 0.421)
    """
    model.require_discrete("a steady-state Kalman gain")
    model.require_time_invariant("a steady-state Kalman gain")
    Q_arr = as_covariance(Q, "Q", model.n_noise)
    R_arr = as_covariance(R, "R", model.n_outputs, positive_definite=True)
    return _dare_gain(model, Q_arr, R_arr)


def _dare_gain(model: LinearModel, Q: FloatArray, R: FloatArray) -> SteadyStateGain:
    """:func:`steady_state_gain` on validated covariances."""
    F, H, G = model.F, model.H, model.G
    advice = (
        "check that every unstable mode of F is observable through H and excited by G Q G^T "
        "(a mode with no process noise is never corrected)"
    )
    try:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            # an ill-conditioned pencil makes scipy warn (LinAlgWarning) and return garbage:
            # treated as no stabilising solution, checked below
            warnings.simplefilter("error", scipy.linalg.LinAlgWarning)
            P = scipy.linalg.solve_discrete_are(F.T, H.T, G @ Q @ G.T, R)
    except (np.linalg.LinAlgError, ValueError, scipy.linalg.LinAlgWarning) as exc:
        raise ModelError(
            f"no stabilising steady-state Kalman gain exists for these Q and R ({exc}); {advice}."
        ) from exc
    with np.errstate(all="ignore"):
        P = 0.5 * (P + P.T)
        S = 0.5 * (H @ P @ H.T + R + (H @ P @ H.T + R).T)
    no_gain = f"no stabilising steady-state Kalman gain exists for these Q and R; {advice}."
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(S))):
        raise ModelError(no_gain)
    try:
        L = np.linalg.solve(S, H @ P).T
    except np.linalg.LinAlgError as exc:
        raise ModelError(no_gain) from exc
    with np.errstate(all="ignore"):
        closed = F - F @ L @ H
    if not np.all(np.isfinite(closed)):
        raise ModelError(no_gain)
    rho = spectral_radius(closed)
    if rho >= 1.0:
        raise ModelError(
            f"no stabilising steady-state Kalman gain exists for these Q and R: the DARE solution "
            f"gives rho(F - K_p H) = {rho:.6g} >= 1; {advice}."
        )
    posterior = (np.eye(model.n_states) - L @ H) @ P
    return SteadyStateGain(L, F @ L, P, 0.5 * (posterior + posterior.T), S)


def burn_in_for(
    closed_loop: FloatArray,
    n_samples: int,
    *,
    decay: float = BURN_IN_DECAY,
    cap: int | None = None,
) -> int:
    """Steps ``b`` until ``||closed_loop^b||_2 <= decay``, capped at 10 % of ``n_samples``
    (or at ``cap``).

    Found by doubling then bisection on powers built by repeated squaring, so
    the cost is ``O(n^3 log b)`` whatever the cap (a step-by-step search cost
    ``O(n^3 b)``). It is the smallest such ``b`` whenever the norm of the powers
    decreases, as it does for the filters here; otherwise a ``b`` at which the
    norm has crossed ``decay``. Each candidate is first judged by ``O(n^2)``
    bounds on the spectral norm (:func:`_norm_at_most`); the SVD runs only
    when they cannot settle it, so the answer is the one the SVD gives.
    """
    limit = int(BURN_IN_MAX_FRACTION * n_samples) if cap is None else int(cap)
    n = closed_loop.shape[0]
    if n == 0 or limit <= 0 or decay >= 1.0:
        return 0

    def small(power: FloatArray) -> bool:
        return _norm_at_most(power, decay)

    squares = [np.asarray(closed_loop, dtype=np.float64)]  # A^(2^j)
    while not small(squares[-1]) and 2 ** (len(squares) - 1) < limit:
        with np.errstate(all="ignore"):
            squares.append(squares[-1] @ squares[-1])
        if not np.all(np.isfinite(squares[-1])):
            return limit
    high = 2 ** (len(squares) - 1)
    if not small(squares[-1]):
        return limit
    # bisection on [high / 2, high]: A^b from the binary digits of b
    low, low_power = (high // 2, squares[-2]) if len(squares) > 1 else (0, np.eye(n))
    for j in range(len(squares) - 2, -1, -1):
        middle = low + 2**j
        if middle >= high:
            continue
        power = low_power @ squares[j]
        if small(power):
            high = middle
        else:
            low, low_power = middle, power
    return int(min(high, limit))


#: Relative margin by which a bound must clear the threshold to settle it without the SVD
#: (far above the round-off of the bounds and of the SVD's largest singular value).
NORM_BOUND_MARGIN = 1e-8


def _norm_at_most(matrix: FloatArray, threshold: float) -> bool:
    """``||matrix||_2 <= threshold``, by cheap bounds where they settle it, else the SVD.

    ``max_j ||a_j|| <= ||A||_2`` and ``||A||_F / sqrt(n) <= ||A||_2 <=
    min(||A||_F, sqrt(||A||_1 ||A||_inf))``; a bound that clears the threshold by
    ``NORM_BOUND_MARGIN`` decides exactly as the SVD would.
    """
    if matrix.shape == (1, 1):  # a scalar's norm is its size
        return bool(abs(float(matrix[0, 0])) <= threshold)
    with np.errstate(all="ignore"):
        columns = np.sqrt(np.einsum("ij,ij->j", matrix, matrix))
        frobenius = float(np.sqrt(np.sum(columns * columns)))
        one, inf = float(np.abs(matrix).sum(axis=0).max()), float(np.abs(matrix).sum(axis=1).max())
    if np.isfinite(frobenius):
        upper = min(frobenius, float(np.sqrt(one * inf)))
        lower = max(float(columns.max()), frobenius / np.sqrt(min(matrix.shape)))
        if upper <= threshold * (1.0 - NORM_BOUND_MARGIN):
            return True
        if lower >= threshold * (1.0 + NORM_BOUND_MARGIN):
            return False
    return bool(np.linalg.norm(matrix, 2) <= threshold)


def transient_left(closed_loop: FloatArray, steps: int) -> float:
    """``||closed_loop^steps||_2``: the share of a start-up error left after ``steps``."""
    power = np.linalg.matrix_power(np.asarray(closed_loop, dtype=np.float64), max(int(steps), 0))
    return float(np.linalg.norm(power, 2)) if power.size else 0.0


class UsableFilter(NamedTuple):
    """A steady-state filter built from an estimate under the rules of this module.

    Attributes
    ----------
    Q, R : ndarray
        The covariances to write back (PSD ``Q``, positive definite ``R``).
    gain : SteadyStateGain
        Their steady-state filter.
    r_floor : float
        The smallest eigenvalue of the written-back ``R`` (raised, where it was below
        ``R_FLOOR`` relative to the innovation covariance).
    r_raised : bool
        True when the floor changed ``R``.
    q_lift : float
        Amount added to ``Q`` along ``q_lift_directions`` (0: none).
    q_lift_directions : (g, d) ndarray
        Orthonormal directions along which ``Q`` was raised.
    time_constant : float
        ``-1 / log(rho(F - K_p H))`` in samples.
    max_time_constant : float
        The margin: ``n_samples / MIN_TIME_CONSTANTS``.
    """

    Q: FloatArray
    R: FloatArray
    gain: SteadyStateGain
    r_floor: float
    r_raised: bool
    q_lift: float
    q_lift_directions: FloatArray
    time_constant: float
    max_time_constant: float

    @property
    def margin_met(self) -> bool:
        """True when the closed loop forgets its start within the margin."""
        return self.time_constant <= self.max_time_constant

    def describe(self) -> list[str]:
        """What was changed to make the filter usable (empty when nothing was)."""
        lines = []
        if self.r_raised:
            lines.append(
                f"R was raised to R_FLOOR = {R_FLOOR:g} of the innovation covariance where it "
                f"was smaller (S^-1/2 R S^-1/2 >= {R_FLOOR:g} I; smallest eigenvalue now "
                f"{self.r_floor:.3g}) so that R is positive definite"
            )
        if self.q_lift > 0:
            dirs = "; ".join(np.array2string(v, precision=3) for v in self.q_lift_directions.T)
            lines.append(
                f"Q was raised by {self.q_lift:.3g} along {dirs} (a zero-eigenvalue direction) "
                f"so that the filter forgets its start within {self.max_time_constant:.0f} "
                f"samples (time constant now {self.time_constant:.1f})"
            )
        if not self.margin_met:
            lines.append(
                f"the filter's time constant ({self.time_constant:.3g} samples) exceeds a tenth "
                f"of the log ({self.max_time_constant:.0f} samples): the log cannot validate it"
            )
        return lines


def _time_constant(model: LinearModel, gain: SteadyStateGain) -> float:
    rho = spectral_radius(model.F - gain.predictor_gain @ model.H)
    if rho <= 0.0:
        return 0.0
    return float(np.inf) if rho >= 1.0 else float(-1.0 / np.log(rho))


def _floored_r(model: LinearModel, Q: FloatArray, R: FloatArray) -> tuple[FloatArray, float]:
    """``R`` raised, where needed, so that ``S^-1/2 R S^-1/2 >= R_FLOOR I``.

    ``S`` is the innovation covariance of the filter. Measured against ``S`` (not against
    its largest eigenvalue) the floor is the same in any units of each output channel, so
    a quiet sensor next to a loud one keeps its own small R. Returns the covariance and its
    smallest eigenvalue.
    """
    w, v = np.linalg.eigh(R)
    with np.errstate(over="ignore", invalid="ignore"):
        output_q = model.H @ model.G @ Q @ model.G.T @ model.H.T
    top = max(float(w.max(initial=0.0)), float(np.abs(output_q).max(initial=0.0)))
    if not np.isfinite(top):
        raise CovarianceError(
            f"Q (largest entry {np.abs(Q).max():.3g}) seen through H G overflows float64 "
            f"(H G Q G^T H^T is beyond {np.finfo(float).max:.3g}); give Q0/R0 in the units of "
            "the data (or rescale the model)."
        )
    tiny = max(1e-12 * top, np.finfo(float).tiny)
    try:
        S = _dare_gain(model, Q, (v * np.maximum(w, tiny)) @ v.T).innovation_covariance
    except NoiseCovError:
        S = output_q + R  # no steady-state filter yet: the one-step covariance
    ws, vs = np.linalg.eigh(0.5 * (S + S.T))
    ws = np.maximum(ws, tiny)
    root, inv_root = (vs * np.sqrt(ws)) @ vs.T, (vs / np.sqrt(ws)) @ vs.T
    ww, vw = np.linalg.eigh(inv_root @ R @ inv_root)
    if ww.size == 0 or ww[0] >= R_FLOOR:
        return R, float(w.min(initial=0.0))
    raised = root @ ((vw * np.maximum(ww, R_FLOOR)) @ vw.T) @ root
    raised = 0.5 * (raised + raised.T)
    return np.asarray(raised), float(np.linalg.eigvalsh(raised)[0])


def usable_filter(
    model: LinearModel,
    Q: ArrayLike,
    R: ArrayLike,
    *,
    n_samples: int,
    q_scale: float | None = None,
    consistent: Callable[[SteadyStateGain], bool] | None = None,
    directions: FloatArray | None = None,
) -> UsableFilter:
    """The steady-state filter of an estimate, floored and lifted by the module's rules.

    Parameters
    ----------
    model : LinearModel
        Time-invariant discrete model.
    Q, R : array_like
        Estimated covariances (PSD-projected here).
    n_samples : int
        Length of the log the estimate came from (sets the stability margin).
    q_scale : float, optional
        Size of a plausible change of ``Q`` (e.g. its largest standard error);
        where the search for a lift starts. Defaults to ``Q``'s largest eigenvalue.
    consistent : callable, optional
        A test of a candidate filter against the data (e.g. its NIS on the log).
        When ``Q`` has liftable directions and the filter fails the test, ``Q``
        is raised along them by the smallest amount that passes it (a direction
        the data allow to be zero but whose filter the same data reject).
        Ignored when no lift passes it.
    directions : (g, d) array, optional
        Orthonormal directions along which ``Q`` may be raised; default: its
        zero-eigenvalue directions (e.g. those within two standard errors of
        zero, see :func:`filterpy_noisecov._uncertainty.weak_directions`).

    Returns
    -------
    UsableFilter

    Raises
    ------
    ModelError
        No stabilising filter exists even after lifting ``Q`` (e.g. an
        unstable mode that ``H`` cannot see).

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel
    >>> from filterpy_noisecov._gain import usable_filter
    >>> tracker = LinearModel([[1.0, 0.1], [0.0, 1.0]], [[1.0, 0.0]])
    >>> usable = usable_filter(tracker, np.diag([0.04, 0.0]), [[0.0]], n_samples=2000)
    >>> bool(usable.R[0, 0] > 0), bool(usable.q_lift > 0), usable.margin_met
    (True, True, True)
    """
    Q_psd = project_psd(np.asarray(Q, dtype=np.float64))
    R_psd = project_psd(np.asarray(R, dtype=np.float64))
    R_use, floor = _floored_r(model, Q_psd, R_psd)
    r_raised = bool(np.any(np.abs(R_use - R_psd) > 1e-15 * max(float(np.abs(R_use).max()), 1e-300)))
    limit = n_samples / MIN_TIME_CONSTANTS
    w, v = np.linalg.eigh(Q_psd)
    scale_q = max(float(w.max(initial=0.0)), q_scale or 0.0)
    if directions is None:
        directions = v[:, w <= Q_NULL_RTOL * scale_q] if w.size else np.zeros((model.n_noise, 0))
    lifts = _Lifts(model, Q_psd, R_use, directions, floor, r_raised, limit)
    if not directions.shape[1]:
        _dare_gain(model, Q_psd, R_use)  # raises the ModelError that explains a failure
        return lifts(0.0)  # type: ignore[return-value]
    start = 1e-6 * (scale_q if scale_q > 0 else float(np.abs(R_use).max()) or 1.0)
    usable = lifts(0.0)
    if usable is None or not usable.margin_met:
        usable = _smallest(lifts, lambda u: u.margin_met, start)
        if usable is None:
            raise ModelError(
                "no usable filter exists for this estimate: even with Q raised along its zero "
                "directions the filter does not forget its start within a tenth of the log; "
                "check that every unstable mode of F is observable through H."
            )
    if consistent is not None and not consistent(usable.gain):
        better = _smallest(
            lifts, lambda u: u.margin_met and consistent(u.gain), max(usable.q_lift, start)
        )
        usable = better if better is not None else usable
    return usable


@dataclass(frozen=True, eq=False)
class _Lifts:
    """The usable filter of ``Q + lift V V^T`` for any lift (None without a stabilising gain)."""

    model: LinearModel
    Q: FloatArray
    R: FloatArray
    directions: FloatArray
    floor: float
    r_raised: bool
    limit: float

    def __call__(self, lift: float) -> UsableFilter | None:
        Q_lift = self.Q + lift * self.directions @ self.directions.T
        try:
            gain = _dare_gain(self.model, Q_lift, self.R)
        except ModelError:
            return None
        tau = _time_constant(self.model, gain)
        used = self.directions if lift > 0 else self.directions[:, :0]
        return UsableFilter(
            Q_lift, self.R, gain, self.floor, self.r_raised, lift, used, tau, self.limit
        )


def _smallest(
    build: Callable[[float], UsableFilter | None],
    accept: Callable[[UsableFilter], bool],
    start: float,
) -> UsableFilter | None:
    """The filter of the smallest lift (to 5 %) that ``accept`` passes, or None.

    Grows the lift by 10 from ``start`` (at most 1e12 times), then bisects in
    log scale; assumes a larger lift passes more easily, as a larger Q makes
    a faster, less confident filter.
    """
    low, high = 0.0, start
    best = build(high)
    for _ in range(12):
        if best is not None and accept(best):
            break
        low, high = high, high * 10.0
        best = build(high)
    else:
        return None
    while low > 0 and high > 1.05 * low:
        middle = float(np.sqrt(low * high))
        trial = build(middle)
        if trial is not None and accept(trial):
            high, best = middle, trial
        else:
            low = middle
    return best
