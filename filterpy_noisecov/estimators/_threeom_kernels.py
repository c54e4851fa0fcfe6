"""The 3-OM recursion as kernels: a state record, one measurement update, one time update,
the variants as strategy objects, and a cheap divergence check (see
:mod:`filterpy_noisecov.estimators.threeom` for the equations).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from .._linalg import FloatArray, inverse_and_logdet, min_eigenvalues, project_psd
from .._model import LinearModel
from .._parametrisation import MatrixParametrisation
from .._result import BoolArray

__all__ = [
    "PLAUSIBILITY_BAND",
    "VARIANTS",
    "Evaluator",
    "Facts",
    "NoMoments",
    "Problem",
    "RunOutput",
    "SlideMoments",
    "State",
    "Step",
    "ThirdMoments",
    "Update",
    "advance",
    "diverged",
    "initial_state",
    "measurement_update",
    "reason",
    "reasons_of",
    "run_recursion",
    "time_update",
]

#: A noise covariance more than this many times the data's mean square is a runaway.
PLAUSIBILITY_BAND = 1e6


class State(NamedTuple):
    """Everything the recursion carries from one step to the next (batched over runs)."""

    x: FloatArray  # (M, n) state mean
    Px: FloatArray  # (M, n, n)
    Pxt: FloatArray  # (M, n, k) cross covariance of state and theta
    Pt: FloatArray  # (M, k, k)
    moments: FloatArray  # (M, k, n, n) third moments (unused by the EKF)
    theta: FloatArray  # (M, k)
    R: FloatArray  # (M, p, p) at theta
    dR: FloatArray  # (M, kr, p, p)


class Update(NamedTuple):
    """What one measurement update returns besides the new state."""

    dtheta: FloatArray
    fisher: FloatArray
    loglik: FloatArray
    sign: FloatArray


@dataclass(frozen=True, eq=False)
class Evaluator:
    """:meth:`MatrixParametrisation.evaluate` with the structure facts (which parameters are
    log coordinates, where each Cholesky entry sits) worked out once, not at every step."""

    param: MatrixParametrisation
    diag: BoolArray
    index: np.ndarray[Any, np.dtype[np.intp]]

    @classmethod
    def of(cls, param: MatrixParametrisation) -> Evaluator:
        """The cached evaluator of one parametrisation."""
        return cls(param, *param.facts())

    @property
    def n_parameters(self) -> int:
        """Number of free parameters."""
        return self.param.n_parameters

    def evaluate(self, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``M(theta)`` and ``dM/dtheta`` (the parametrisation's, with the facts cached)."""
        return self.param.evaluate_with(theta, self.diag, self.index)


class Facts(NamedTuple):
    """What one call works out once: the evaluators, the divergence band and ``||H||^2``."""

    Q: Evaluator
    R: Evaluator
    band: FloatArray  # (M,) PLAUSIBILITY_BAND x mean square of each run's data
    linear: bool  # linear parametrisation: Q and R may lose definiteness
    h2: float | None  # ||H||_2^2 of a constant H (None when H varies)

    @classmethod
    def of(cls, problem: Problem) -> Facts:
        """The facts of one problem."""
        z, model = problem.z, problem.model
        if problem.observed is None:
            squares = np.einsum("mnp,mnp->m", z, z) / max(z.shape[1], 1)
        else:  # the mean square of each output over its observed samples, summed
            seen = problem.observed
            filled = np.where(seen, z, 0.0)
            sums = np.einsum("mnp,mnp->mp", filled, filled)
            squares = (sums / np.maximum(np.count_nonzero(seen, axis=1), 1)).sum(axis=1)
        band = PLAUSIBILITY_BAND * np.maximum(squares, 1e-300)
        h2 = None if model.H.ndim == 3 else _norm2(model.H)
        evaluators = Evaluator.of(problem.param_Q), Evaluator.of(problem.param_R)
        return cls(*evaluators, band, problem.linear, h2)

    def at(self, rows: np.ndarray[Any, np.dtype[Any]]) -> Facts:
        """The same facts for some of the runs."""
        return self._replace(band=self.band[rows])


def _norm2(H: FloatArray) -> float:
    """``||H||_2^2`` (zero for an empty ``H``)."""
    return float(np.linalg.norm(H, 2) ** 2) if H.size else 0.0


class ThirdMoments:
    """3-OM: third moments for the Q and R parts, and the quadratic innovation term."""

    def innovation_moments(self, H: FloatArray, s: State, N: FloatArray) -> FloatArray:
        """``G(i) = E[theta~_i e e^T] = H M(i) H^T + N(i)``."""
        return np.asarray(H @ s.moments @ H.T + N)

    def step(
        self, C: FloatArray, S_inv: FloatArray, Sie: FloatArray, Gi: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Increment of theta and the information it gains, quadratic term included."""
        dtheta, fisher = self.linear_step(C, S_inv, Sie)
        T = S_inv[:, None] @ Gi  # S^-1 G(i)
        dtheta = dtheta + 0.5 * (
            np.einsum("ma,mkab,mb->mk", Sie, Gi, Sie) - np.einsum("mkaa->mk", T)
        )
        return dtheta, fisher + 0.5 * np.einsum("miab,mjba->mij", T, T)

    @staticmethod
    def linear_step(
        C: FloatArray, S_inv: FloatArray, Sie: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """The increment linear in the innovation (what an EKF gets from ``P_xtheta``)."""
        return np.einsum("mkp,mp->mk", C, Sie), C @ S_inv @ np.swapaxes(C, 1, 2)

    def corrected(
        self, s: State, A: FloatArray, K: FloatArray, N: FloatArray, Sie: FloatArray, H: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """``P_xtheta`` and ``M`` after the measurement update."""
        drive = np.einsum("mkab,mb->mak", s.moments, Sie @ H)
        Pxt = A @ (s.Pxt + drive) - K @ np.einsum("mkab,mb->mak", N, Sie)
        KT = np.swapaxes(K, 1, 2)[:, None]
        moments = A[:, None] @ s.moments @ np.swapaxes(A, 1, 2)[:, None] + K[:, None] @ N @ KT
        return Pxt, moments

    def predicted_moments(
        self, F: FloatArray, G: FloatArray, moments: FloatArray, Pt: FloatArray, dQ: FloatArray
    ) -> FloatArray:
        """``M(i) = F M(i) F^T + G (sum_j P_theta[i, j] dQ_j) G^T``."""
        kq = dQ.shape[1]
        out = F @ moments @ F.T
        if kq:
            out = out + G @ np.einsum("mij,mjab->miab", Pt[:, :, :kq], dQ) @ G.T
        return np.asarray(out)


class SlideMoments(ThirdMoments):
    """The update printed in the SYSID 2009 slides: third moments, no quadratic term."""

    def step(
        self, C: FloatArray, S_inv: FloatArray, Sie: FloatArray, Gi: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Only the term linear in the innovation."""
        return self.linear_step(C, S_inv, Sie)


class NoMoments(ThirdMoments):
    """The plain augmented EKF: no third moments, no quadratic term."""

    def innovation_moments(self, H: FloatArray, s: State, N: FloatArray) -> FloatArray:
        """No moments: ``G(i)`` is only the R part (zero for the EKF)."""
        return N

    def step(
        self, C: FloatArray, S_inv: FloatArray, Sie: FloatArray, Gi: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Only the term linear in the innovation."""
        return self.linear_step(C, S_inv, Sie)

    def corrected(
        self, s: State, A: FloatArray, K: FloatArray, N: FloatArray, Sie: FloatArray, H: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """``P_xtheta`` through the Kalman update alone; no moments to carry."""
        return A @ s.Pxt, s.moments

    def predicted_moments(
        self, F: FloatArray, G: FloatArray, moments: FloatArray, Pt: FloatArray, dQ: FloatArray
    ) -> FloatArray:
        """Nothing to propagate."""
        return moments


#: The recursion of each variant.
VARIANTS: dict[str, ThirdMoments] = {
    "3-om": ThirdMoments(),
    "slide": SlideMoments(),
    "ekf": NoMoments(),
}


def measurement_update(
    s: State,
    z: FloatArray,
    u: FloatArray,
    H: FloatArray,
    D: FloatArray,
    kq: int,
    variant: ThirdMoments,
    observed: BoolArray | None = None,
) -> tuple[State, Update]:
    """Condition the augmented state on one measurement (R, dR at theta[k|k-1]).

    ``observed`` ``(M, p)`` marks the entries of ``z`` that were measured (None: all of
    them, the gap-free path); see :func:`_observed_inverse` for the others.
    """
    p = H.shape[0]
    e = z - s.x @ H.T - u @ D.T
    S = H @ s.Px @ H.T + s.R
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    if observed is None:
        S_inv, logdet, sign = inverse_and_logdet(S)
        n_seen: Any = p
    else:
        e, S_inv, logdet, sign, n_seen = _observed_inverse(e, S, observed)
    K = s.Px @ H.T @ S_inv
    A = np.eye(s.x.shape[1]) - K @ H
    Sie = np.einsum("mab,mb->ma", S_inv, e)
    loglik = -0.5 * (logdet + np.einsum("mp,mp->m", e, Sie) + n_seen * np.log(2 * np.pi))
    if isinstance(variant, NoMoments) or s.dR.shape[1] == 0:
        N = np.zeros((*s.Pt.shape[:2], p, p))
    else:
        N = np.einsum("mij,mjab->miab", s.Pt[:, :, kq:], s.dR)
    Gi = variant.innovation_moments(H, s, N)
    C = np.einsum("mnk,pn->mkp", s.Pxt, H)
    dtheta, fisher = variant.step(C, S_inv, Sie, Gi)
    Pxt, moments = variant.corrected(s, A, K, N, Sie, H)
    x = s.x + np.einsum("mnp,mp->mn", K, e)
    Px = A @ s.Px @ np.swapaxes(A, 1, 2) + K @ s.R @ np.swapaxes(K, 1, 2)
    new = s._replace(x=x, Px=Px, Pxt=Pxt, moments=moments)
    return new, Update(dtheta, fisher, loglik, sign)


def _observed_inverse(
    e: FloatArray, S: FloatArray, observed: BoolArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The measurement update restricted to the observed entries, as a mask.

    With ``E`` the rows of the identity of the observed entries, the update on the
    observed sub-vector ``E z`` (rows ``E H``, ``E D``, block ``E R E^T``, parameter
    maps ``E dR_j E^T``) is the full update with ``S^-1`` replaced by
    ``W = E^T (E S E^T)^-1 E`` and the innovation's missing entries by zero: every
    term uses ``S^-1`` next to ``H``, ``e``, ``R`` or ``N(i)``, and ``W`` picks their
    observed block (``K = P H^T W``, ``tr(W G(i))``, ``tr(W G(i) W G(j))``, ...). ``W``
    is the inverse of ``S`` with its missing rows and columns replaced by those of the
    identity (a well-conditioned dummy block, decoupled from the observed one, with
    log-determinant 0), zeroed there afterwards. An entirely missing step gets
    ``W = 0``: zero gain, ``A = I``, no increment of ``theta``, only the time update.

    Returns the innovation (zero where missing), ``W``, the log-determinant and sign of
    ``E S E^T`` and the number of observed entries, per run.
    """
    p = S.shape[-1]
    both = observed[:, :, None] & observed[:, None, :]
    S_inv, logdet, sign = inverse_and_logdet(np.where(both, S, np.eye(p)))
    return (
        np.where(observed, e, 0.0),
        np.where(both, S_inv, 0.0),
        logdet,
        sign,
        np.count_nonzero(observed, axis=1),
    )


def time_update(
    s: State,
    u: FloatArray,
    F: FloatArray,
    G: FloatArray,
    B: FloatArray,
    facts: Facts,
    Q_theta: FloatArray,
    variant: ThirdMoments,
) -> tuple[State, FloatArray]:
    """Predict one step ahead with ``Q(theta[k|k])``; returns the state and ``Q``."""
    kq = facts.Q.n_parameters
    Q, dQ = facts.Q.evaluate(s.theta[:, :kq])
    Px = F @ s.Px @ F.T + G @ Q @ G.T
    R, dR = facts.R.evaluate(s.theta[:, kq:])
    new = State(
        x=s.x @ F.T + u @ B.T,
        Px=0.5 * (Px + np.swapaxes(Px, 1, 2)),
        Pxt=F @ s.Pxt,
        Pt=s.Pt + Q_theta,
        moments=variant.predicted_moments(F, G, s.moments, s.Pt, dQ),
        theta=s.theta,
        R=R,
        dR=np.asarray(dR),
    )
    return new, Q


def _safeguard(Px: FloatArray, Pxt: FloatArray, Pt: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Linear coordinates: clip ``P_theta`` to PSD and keep the joint covariance PSD by
    scaling ``P_xtheta`` when ``sigma_max(P_x^-1/2 P_xtheta P_theta^-1/2) > 0.99``.

    A run with a non-finite ``P_x``, ``P_xtheta`` or ``P_theta`` keeps its values
    (the divergence test flags it) instead of stopping LAPACK for the whole batch.
    """
    total = Px.sum(axis=(1, 2)) + Pxt.sum(axis=(1, 2)) + Pt.sum(axis=(1, 2))
    finite = np.isfinite(total)
    if finite.all():  # the usual step
        return _scaled(Px, Pxt, project_psd(Pt))
    keep = finite[:, None, None]
    Px_c, Pxt_c, Pt_c = (np.where(keep, a, 0.0) for a in (Px, Pxt, Pt))
    Pt_c, Pxt_c = _scaled(Px_c, Pxt_c, project_psd(Pt_c))
    return np.where(keep, Pt_c, Pt), np.where(keep, Pxt_c, Pxt)


def _scaled(Px: FloatArray, Pxt: FloatArray, Pt: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``P_theta`` (PSD) and ``P_xtheta`` scaled as :func:`_safeguard` says (finite inputs;
    a run whose whitened cross covariance overflows gets ``P_xtheta = 0``, its limit)."""
    wx, vx = np.linalg.eigh(Px)
    wt, vt = np.linalg.eigh(Pt)
    inv_x = (vx / np.sqrt(np.maximum(wx, 1e-300))[:, None, :]) @ np.swapaxes(vx, 1, 2)
    inv_t = (vt / np.sqrt(np.maximum(wt, 1e-300))[:, None, :]) @ np.swapaxes(vt, 1, 2)
    whitened = inv_x @ Pxt @ inv_t
    finite = np.isfinite(whitened.sum(axis=(1, 2)))
    if finite.all():  # the usual step
        rho = np.linalg.norm(whitened, ord=2, axis=(1, 2))
    else:
        whitened = np.where(finite[:, None, None], whitened, 0.0)
        rho = np.where(finite, np.linalg.norm(whitened, ord=2, axis=(1, 2)), np.inf)
    factor = np.where(rho > 0.99, 0.99 / np.maximum(rho, 1e-300), 1.0)
    return Pt, Pxt * factor[:, None, None]


def _indefinite(matrices: FloatArray) -> BoolArray:
    """Which matrices of a stack have an eigenvalue below -1e-9 of their largest diagonal."""
    scale = np.abs(np.einsum("mii->mi", matrices)).max(axis=1, initial=0.0)
    return np.asarray(min_eigenvalues(matrices) < -1e-9 * np.maximum(scale, 1e-300))


def diverged(
    s: State, sign_S: FloatArray, Q: FloatArray, H: FloatArray, G: FloatArray, facts: Facts
) -> BoolArray:
    """Runs whose step went wrong (see the module docstring).

    One vectorised test first: when every value is finite and every innovation covariance
    positive (the usual step), the remaining tests run on the stacks as they are.
    """
    total = s.theta.sum(axis=1) + s.Pt.sum(axis=(1, 2)) + s.Px.sum(axis=(1, 2))
    total += Q.sum(axis=(1, 2)) + s.R.sum(axis=(1, 2))
    if not (np.isfinite(total).all() and (sign_S > 0).all()):
        return _diverged(s, sign_S, Q, H, G, facts)
    bad = _indefinite_screened(s.Pt)
    if facts.linear:
        bad |= _indefinite(Q) | _indefinite(s.R)
    return np.asarray(bad | _runaway(Q, s.R, H, G, facts))


def _indefinite_screened(matrices: FloatArray) -> BoolArray:
    """:func:`_indefinite` of finite stacks; above 2 x 2 a Cholesky factorisation of each
    matrix shifted by half the tolerance clears the whole stack at once when it succeeds."""
    size = matrices.shape[-1]
    if size > 2:
        scale = np.abs(np.einsum("mii->mi", matrices)).max(axis=1, initial=0.0)
        shift = 0.5e-9 * np.maximum(scale, 1e-300)[:, None, None] * np.eye(size)
        try:
            np.linalg.cholesky(matrices + shift)
        except np.linalg.LinAlgError:
            return _indefinite(matrices)
        return np.zeros(len(matrices), dtype=bool)
    return _indefinite(matrices)


def _diverged(
    s: State, sign_S: FloatArray, Q: FloatArray, H: FloatArray, G: FloatArray, facts: Facts
) -> BoolArray:
    """The full test, with non-finite runs masked before the eigenvalue tests."""
    finite = np.asarray(np.isfinite(s.theta).all(axis=1) & np.isfinite(s.Pt).all(axis=(1, 2)))
    finite &= np.isfinite(s.Px).all(axis=(1, 2)) & np.isfinite(Q).all(axis=(1, 2))
    finite &= np.isfinite(s.R).all(axis=(1, 2))
    bad = np.asarray(~finite | (sign_S <= 0))

    def clean(stack: FloatArray) -> FloatArray:
        return np.asarray(np.where(finite[:, None, None], stack, 0.0))

    bad |= _indefinite(clean(s.Pt))
    if facts.linear:
        bad |= _indefinite(clean(Q)) | _indefinite(clean(s.R))
    bad |= _runaway(clean(Q), clean(s.R), H, G, facts)
    return np.asarray(bad)


def _runaway(Q: FloatArray, R: FloatArray, H: FloatArray, G: FloatArray, facts: Facts) -> BoolArray:
    """Noise far larger than the data it would have produced (see PLAUSIBILITY_BAND)."""
    h2 = _norm2(H) if facts.h2 is None else facts.h2
    process = h2 * np.einsum("mii->m", G @ Q @ G.T)
    band = facts.band
    return np.asarray((np.einsum("mii->m", R) > band) | (process > band))


def reason(
    s: State, sign_S: float, Q: FloatArray, H: FloatArray, G: FloatArray, band: float
) -> str:
    """Why one run (unbatched arrays) was flagged by :func:`diverged`."""
    pieces = (s.theta, s.Pt, s.Px, Q, s.R)
    if not all(np.all(np.isfinite(a)) for a in pieces):
        return "NaN or infinite values"
    if sign_S <= 0:
        return "innovation covariance not positive definite"
    for name, matrix in (("P_theta", s.Pt), ("Q(theta)", Q), ("R(theta)", s.R)):
        if _indefinite(matrix[None])[0]:
            smallest = float(min_eigenvalues(matrix[None])[0])
            return f"{name} lost positive semidefiniteness (smallest eigenvalue {smallest:.3g})"
    h2 = _norm2(H)
    for name, size in (
        ("tr R(theta)", np.trace(s.R)),
        ("||H||^2 tr(G Q G^T)", h2 * np.trace(G @ Q @ G.T)),
    ):
        if size > band:
            return (
                f"a runaway: {name} = {size:.3g} is more than {PLAUSIBILITY_BAND:.0e} times the "
                f"mean square of the measurements ({band / PLAUSIBILITY_BAND:.3g})"
            )
    return "unknown"


def _freeze_diverged(bad: BoolArray, new: State, old: State) -> State:
    """Keep the previous values of the diverged runs (others move on).

    Applied at every step once some run has diverged, so a diverged run keeps the
    values it had before the step that diverged for the rest of the log.
    """

    def pick(a: FloatArray, b: FloatArray) -> FloatArray:
        return np.where(bad.reshape(-1, *([1] * (a.ndim - 1))), b, a)

    return State(*(pick(a, b) for a, b in zip(new, old, strict=True)))


class RunOutput(NamedTuple):
    theta: FloatArray
    P_theta: FloatArray
    score: FloatArray
    loglik: FloatArray
    diverged_at: np.ndarray[Any, np.dtype[np.int64]]
    reasons: list[str]
    trajectory_theta: FloatArray | None
    trajectory_P: FloatArray | None
    innovation_covariance: FloatArray


@dataclass(frozen=True)
class Problem:
    """Validated inputs of one batched recursion."""

    model: LinearModel
    z: FloatArray  # (M, N, p), NaN where missing
    u: FloatArray  # (M, N, m)
    param_Q: MatrixParametrisation
    param_R: MatrixParametrisation
    Q_theta: FloatArray
    variant: ThirdMoments
    linear: bool
    observed: BoolArray | None = None  # (M, N, p) measured entries of z (None: all)

    def seen(self, step: int) -> BoolArray | None:
        """The observed entries of one step, ``(M, p)`` (None for a gap-free log)."""
        return None if self.observed is None else self.observed[:, step]


def initial_state(
    problem: Problem,
    theta0: FloatArray,
    P_theta0: FloatArray,
    x0: FloatArray,
    P0: FloatArray,
    P_xtheta0: FloatArray,
) -> State:
    runs = problem.z.shape[0]
    n, k = problem.model.n_states, theta0.size
    kq = problem.param_Q.n_parameters
    theta = np.array(np.broadcast_to(theta0, (runs, k)))
    R, dR = problem.param_R.evaluate(theta[:, kq:])
    return State(
        x=np.array(np.broadcast_to(x0, (runs, n)), dtype=np.float64),
        Px=np.array(np.broadcast_to(P0, (runs, n, n))),
        Pxt=np.array(np.broadcast_to(P_xtheta0, (runs, n, k))),
        Pt=np.array(np.broadcast_to(P_theta0, (runs, k, k))),
        moments=np.zeros((runs, k, n, n)),
        theta=theta,
        R=R,
        dR=np.asarray(dR),
    )


class Step(NamedTuple):
    """One step of the recursion for all runs: before and after the time update."""

    updated: State  # after the measurement update (what the trajectory records)
    inc: Update
    predicted: State
    Q: FloatArray
    bad: BoolArray  # the divergence test of ``predicted`` (all runs, alive or not)
    H: FloatArray
    G: FloatArray


def advance(problem: Problem, facts: Facts, state: State, step: int, freeze: bool) -> Step:
    """Measurement update, theta update, time update and divergence test of one step."""
    F, H, G, B, D = problem.model.at(step)
    u = problem.u[:, step]
    with np.errstate(all="ignore"):  # overflow becomes a divergence flag, not a warning
        kq = facts.Q.n_parameters
        z, seen = problem.z[:, step], problem.seen(step)
        updated, inc = measurement_update(state, z, u, H, D, kq, problem.variant, seen)
        if not freeze:
            Pt = updated.Pt - inc.fisher
            Pt = 0.5 * (Pt + np.swapaxes(Pt, 1, 2))
            Pxt = updated.Pxt
            if problem.linear:
                Pt, Pxt = _safeguard(updated.Px, Pxt, Pt)
            updated = updated._replace(theta=updated.theta + inc.dtheta, Pt=Pt, Pxt=Pxt)
        predicted, Q = time_update(updated, u, F, G, B, facts, problem.Q_theta, problem.variant)
        bad = diverged(predicted, inc.sign, Q, H, G, facts)
    return Step(updated, inc, predicted, Q, bad, H, G)


def reasons_of(done: Step, rows: np.ndarray[Any, np.dtype[Any]], facts: Facts) -> list[str]:
    """The divergence reason of each of ``rows``."""
    out = []
    for r in rows:
        one = State(*(a[r] for a in done.predicted))
        out.append(
            reason(one, float(done.inc.sign[r]), done.Q[r], done.H, done.G, float(facts.band[r]))
        )
    return out


def run_recursion(
    problem: Problem,
    state: State,
    *,
    freeze: bool = False,
    keep_trajectory: bool = False,
) -> RunOutput:
    """The batched recursion over all samples (inputs validated).

    With ``freeze`` theta and P_theta stay at their start and ``score`` sums
    the increments (``P_theta0`` times the log-likelihood gradient). The masks
    for diverged runs are applied only once some run has diverged; from then on
    every diverged run keeps the state it had before the step that diverged.
    """
    runs, n_samples, p = problem.z.shape
    k = state.theta.shape[1]
    facts = Facts.of(problem)
    score, loglik = np.zeros((runs, k)), np.zeros(runs)
    diverged_at = np.full(runs, -1, dtype=np.int64)
    reasons = [""] * runs
    traj_theta = np.empty((runs, n_samples, k)) if keep_trajectory else None
    traj_P = np.empty((runs, n_samples, k, k)) if keep_trajectory else None
    S_last = np.full((runs, p, p), np.nan)
    for step in range(n_samples):
        done = advance(problem, facts, state, step, freeze)
        if freeze:
            score += done.inc.dtheta
        alive = diverged_at < 0
        some_dead = not alive.all()
        loglik += np.where(alive, done.inc.loglik, 0.0) if some_dead else done.inc.loglik
        if traj_theta is not None and traj_P is not None:
            theta, Pt = done.updated.theta, done.updated.Pt
            traj_theta[:, step] = np.where(alive[:, None], theta, np.nan) if some_dead else theta
            traj_P[:, step] = np.where(alive[:, None, None], Pt, np.nan) if some_dead else Pt
        bad = done.bad & alive
        predicted, fresh = done.predicted, bool(np.any(bad))
        if fresh:
            rows = np.nonzero(bad)[0]
            diverged_at[rows] = step
            for r, text in zip(rows, reasons_of(done, rows, facts), strict=True):
                reasons[r] = text
        if some_dead or fresh:  # a diverged run stays at its last good state
            predicted = _freeze_diverged(diverged_at >= 0, predicted, state)
        if step == n_samples - 1:  # the innovation covariance of the last measurement
            with np.errstate(all="ignore"):  # a diverged run's NaN stays NaN, silently
                S = done.H @ state.Px @ done.H.T + state.R
                S_last = np.where((diverged_at < 0)[:, None, None], S, S_last)
        state = predicted
    return RunOutput(
        state.theta, state.Pt, score, loglik, diverged_at, reasons, traj_theta, traj_P, S_last
    )
