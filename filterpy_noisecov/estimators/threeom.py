"""Third-order-moment estimator (3-OM) and the plain augmented EKF.

References
----------
P. Wiberg, L. Powell, B. Ljungquist, the third-order-moment parameter
estimator, IEEE Transactions on Automatic Control (2000), as cited by the
SYSID 2009 paper below.
J. Duník, M. Šimandl, O. Straka, "Methods for estimating state and measurement
noise covariance matrices: aspects and comparison", SYSID 2009 (why the plain
EKF cannot identify Q).

The recursion augments the state with ``theta`` (free parameters of ``Q`` and
``R``) and carries, besides ``P_x``, ``P_xtheta`` and ``P_theta``, the third
moments ``M(i) = E[theta~_i x~ x~^T]``. In the measurement update (right-hand
sides at ``k|k-1``; ``dQ_j``, ``dR_j`` the Jacobians of the parametrisation)::

    e = z - H x;  S = H P_x H^T + R;  K = P_x H^T S^-1;  A = I - K H
    N(i) = sum_j P_theta[i, j] dR_j;      G(i) = H M(i) H^T + N(i)
    C = P_xtheta^T H^T
    theta_i  += (C S^-1 e)_i + 1/2 tr(S^-1 G(i) S^-1 (e e^T - S))
    P_theta  -= C S^-1 C^T + 1/2 [tr(S^-1 G(i) S^-1 G(j))]_ij
    P_xtheta[:, i] = A (P_xtheta[:, i] + M(i) H^T S^-1 e) - K N(i) S^-1 e
    M(i)      = A M(i) A^T + K N(i) K^T
    x += K e;  P_x = A P_x A^T + K R K^T

and in the time update ``x = F x + B u``, ``P_x = F P_x F^T + G Q G^T``,
``P_xtheta = F P_xtheta``, ``M(i) = F M(i) F^T + G (sum_j P_theta[i, j] dQ_j) G^T``,
``P_theta += Q_theta``. With ``theta`` and ``P_theta`` frozen the increments
are ``P_theta`` times the score of the Kalman filter's log-likelihood (tested
against finite differences), so 3-OM is a recursive Gauss-Newton maximum
likelihood estimator. The quadratic term is what lets it learn ``Q`` and ``R``
rather than only their ratio; the slide-literal variant drops it. Without
third moments (``M = 0``, ``N = 0``) and the quadratic term the recursion is
the plain augmented EKF, whose ``P_xtheta`` stays zero from a zero start:
``theta`` never moves.

Divergence is checked after every step: NaN/inf, an indefinite ``P_theta``,
``Q(theta)`` or ``R(theta)``, a non-positive innovation covariance, or a
finite runaway: ``tr R`` or ``||H||^2 tr(G Q G^T)`` above
:data:`PLAUSIBILITY_BAND` times the mean square of the measurements (no noise
can be a million times larger than the data it produced).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from .._gain import usable_filter
from .._innovations import as_initial_state, as_inputs
from .._linalg import FloatArray, inverse_and_logdet, min_eigenvalues, project_psd
from .._model import LinearModel, NoiseStructure, ResolvedStructure, resolve_noise_structure
from .._parametrisation import MatrixParametrisation, Parametrisation
from .._result import ThreeOMEstimate, Trajectory
from .._uncertainty import boundary_mask, relative_standard_errors, warn_short_log
from .._validation import (
    as_covariance,
    as_matrix,
    as_time_series,
    check_informative,
    check_model,
    data_scale,
)
from .._warnings import warn
from ..exceptions import (
    CovarianceError,
    DataError,
    DivergenceError,
    DivergenceWarning,
    ModelError,
    NoiseCovError,
    ShortLogWarning,
)

__all__ = ["PLAUSIBILITY_BAND", "VARIANT_NAMES", "estimate_threeom", "frozen_score"]

Variant = Literal["3-om", "slide", "ekf"]

#: Human-readable names of the variants.
VARIANT_NAMES = {
    "3-om": "3-OM (third moments, quadratic term)",
    "slide": "slide-literal 3-OM (no quadratic innovation term)",
    "ekf": "plain augmented EKF",
}

#: A noise covariance more than this many times the data's mean square is a runaway.
PLAUSIBILITY_BAND = 1e6
#: A parameter whose variance stays above this fraction of its prior learnt nothing.
NOTHING_LEARNT = 0.99

BoolArray = np.ndarray[Any, np.dtype[np.bool_]]


class _State(NamedTuple):
    """Everything the recursion carries from one step to the next (batched over runs)."""

    x: FloatArray  # (M, n) state mean
    Px: FloatArray  # (M, n, n)
    Pxt: FloatArray  # (M, n, k) cross covariance of state and theta
    Pt: FloatArray  # (M, k, k)
    moments: FloatArray  # (M, k, n, n) third moments (unused by the EKF)
    theta: FloatArray  # (M, k)
    R: FloatArray  # (M, p, p) at theta
    dR: FloatArray  # (M, kr, p, p)


class _Update(NamedTuple):
    """What one measurement update returns besides the new state."""

    dtheta: FloatArray
    fisher: FloatArray
    loglik: FloatArray
    sign: FloatArray


@dataclass(frozen=True)
class _ThirdMoments:
    """3-OM: third moments for the Q and R parts, with or without the quadratic term."""

    quadratic: bool

    def innovation_moments(self, H: FloatArray, s: _State, N: FloatArray) -> FloatArray:
        """``G(i) = E[theta~_i e e^T] = H M(i) H^T + N(i)``."""
        return np.asarray(H @ s.moments @ H.T + N)

    def step(
        self, C: FloatArray, S_inv: FloatArray, Sie: FloatArray, Gi: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Increment of theta and the information it gains."""
        dtheta = np.einsum("mkp,mp->mk", C, Sie)
        fisher = C @ S_inv @ np.swapaxes(C, 1, 2)
        if self.quadratic:
            T = S_inv[:, None] @ Gi  # S^-1 G(i)
            dtheta = dtheta + 0.5 * (
                np.einsum("ma,mkab,mb->mk", Sie, Gi, Sie) - np.einsum("mkaa->mk", T)
            )
            fisher = fisher + 0.5 * np.einsum("miab,mjba->mij", T, T)
        return dtheta, fisher

    def corrected(
        self, s: _State, A: FloatArray, K: FloatArray, N: FloatArray, Sie: FloatArray, H: FloatArray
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


@dataclass(frozen=True)
class _NoMoments:
    """The plain augmented EKF: no third moments, no quadratic term."""

    quadratic: bool = False

    def innovation_moments(self, H: FloatArray, s: _State, N: FloatArray) -> FloatArray:
        return N

    def step(
        self, C: FloatArray, S_inv: FloatArray, Sie: FloatArray, Gi: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        return np.einsum("mkp,mp->mk", C, Sie), C @ S_inv @ np.swapaxes(C, 1, 2)

    def corrected(
        self, s: _State, A: FloatArray, K: FloatArray, N: FloatArray, Sie: FloatArray, H: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        return A @ s.Pxt, s.moments

    def predicted_moments(
        self, F: FloatArray, G: FloatArray, moments: FloatArray, Pt: FloatArray, dQ: FloatArray
    ) -> FloatArray:
        return moments


VARIANTS: dict[str, _ThirdMoments | _NoMoments] = {
    "3-om": _ThirdMoments(quadratic=True),
    "slide": _ThirdMoments(quadratic=False),
    "ekf": _NoMoments(),
}


def _measurement_update(
    s: _State,
    z: FloatArray,
    u: FloatArray,
    H: FloatArray,
    D: FloatArray,
    kq: int,
    variant: _ThirdMoments | _NoMoments,
) -> tuple[_State, _Update]:
    """Condition the augmented state on one measurement (R, dR at theta[k|k-1])."""
    p = H.shape[0]
    e = z - s.x @ H.T - u @ D.T
    S = H @ s.Px @ H.T + s.R
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    S_inv, logdet, sign = inverse_and_logdet(S)
    K = s.Px @ H.T @ S_inv
    A = np.eye(s.x.shape[1]) - K @ H
    Sie = np.einsum("mab,mb->ma", S_inv, e)
    loglik = -0.5 * (logdet + np.einsum("mp,mp->m", e, Sie) + p * np.log(2 * np.pi))
    if isinstance(variant, _NoMoments) or s.dR.shape[1] == 0:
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
    return new, _Update(dtheta, fisher, loglik, sign)


def _time_update(
    s: _State,
    u: FloatArray,
    F: FloatArray,
    G: FloatArray,
    B: FloatArray,
    param_Q: MatrixParametrisation,
    param_R: MatrixParametrisation,
    Q_theta: FloatArray,
    variant: _ThirdMoments | _NoMoments,
) -> tuple[_State, FloatArray]:
    """Predict one step ahead with ``Q(theta[k|k])``; returns the state and ``Q``."""
    kq = param_Q.n_parameters
    Q, dQ = param_Q.evaluate(s.theta[:, :kq])
    Px = F @ s.Px @ F.T + G @ Q @ G.T
    R, dR = param_R.evaluate(s.theta[:, kq:])
    new = _State(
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
    scaling ``P_xtheta`` when ``sigma_max(P_x^-1/2 P_xtheta P_theta^-1/2) > 0.99``."""
    Pt = project_psd(Pt)
    wx, vx = np.linalg.eigh(Px)
    wt, vt = np.linalg.eigh(Pt)
    inv_x = (vx / np.sqrt(np.maximum(wx, 1e-300))[:, None, :]) @ np.swapaxes(vx, 1, 2)
    inv_t = (vt / np.sqrt(np.maximum(wt, 1e-300))[:, None, :]) @ np.swapaxes(vt, 1, 2)
    rho = np.linalg.norm(inv_x @ Pxt @ inv_t, ord=2, axis=(1, 2))
    factor = np.where(rho > 0.99, 0.99 / np.maximum(rho, 1e-300), 1.0)
    return Pt, Pxt * factor[:, None, None]


def _indefinite(matrices: FloatArray) -> BoolArray:
    """Which matrices of a stack have an eigenvalue below -1e-9 of their largest diagonal."""
    scale = np.abs(np.einsum("mii->mi", matrices)).max(axis=1, initial=0.0)
    return np.asarray(min_eigenvalues(matrices) < -1e-9 * np.maximum(scale, 1e-300))


class _Checks(NamedTuple):
    """What the divergence test needs besides the state."""

    band: FloatArray  # (M,) PLAUSIBILITY_BAND x mean square of each run's data
    linear: bool  # linear parametrisation: Q and R may lose definiteness


def _diverged(
    s: _State, sign_S: FloatArray, Q: FloatArray, H: FloatArray, G: FloatArray, checks: _Checks
) -> BoolArray:
    """Runs whose step went wrong (see the module docstring); cheap when none did."""
    finite = np.asarray(np.isfinite(s.theta).all(axis=1) & np.isfinite(s.Pt).all(axis=(1, 2)))
    finite &= np.isfinite(s.Px).all(axis=(1, 2)) & np.isfinite(Q).all(axis=(1, 2))
    finite &= np.isfinite(s.R).all(axis=(1, 2))
    bad = np.asarray(~finite | (sign_S <= 0))

    def clean(stack: FloatArray) -> FloatArray:
        return np.asarray(np.where(finite[:, None, None], stack, 0.0))

    bad |= _indefinite(clean(s.Pt))
    if checks.linear:
        bad |= _indefinite(clean(Q)) | _indefinite(clean(s.R))
    bad |= _runaway(clean(Q), clean(s.R), H, G, checks.band)
    return np.asarray(bad)


def _runaway(
    Q: FloatArray, R: FloatArray, H: FloatArray, G: FloatArray, band: FloatArray
) -> BoolArray:
    """Noise far larger than the data it would have produced (see PLAUSIBILITY_BAND)."""
    h2 = float(np.linalg.norm(H, 2) ** 2) if H.size else 0.0
    process = h2 * np.einsum("mii->m", G @ Q @ G.T)
    return np.asarray((np.einsum("mii->m", R) > band) | (process > band))


def _reason(
    s: _State, sign_S: float, Q: FloatArray, H: FloatArray, G: FloatArray, band: float
) -> str:
    """Why one run (unbatched arrays) was flagged by :func:`_diverged`."""
    pieces = (s.theta, s.Pt, s.Px, Q, s.R)
    if not all(np.all(np.isfinite(a)) for a in pieces):
        return "NaN or infinite values"
    if sign_S <= 0:
        return "innovation covariance not positive definite"
    for name, matrix in (("P_theta", s.Pt), ("Q(theta)", Q), ("R(theta)", s.R)):
        if _indefinite(matrix[None])[0]:
            smallest = float(min_eigenvalues(matrix[None])[0])
            return f"{name} lost positive semidefiniteness (smallest eigenvalue {smallest:.3g})"
    h2 = float(np.linalg.norm(H, 2) ** 2) if H.size else 0.0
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


def _freeze(bad: BoolArray, new: _State, old: _State) -> _State:
    """Keep the previous values of the runs that just diverged (others move on)."""

    def pick(a: FloatArray, b: FloatArray) -> FloatArray:
        return np.where(bad.reshape(-1, *([1] * (a.ndim - 1))), b, a)

    return _State(*(pick(a, b) for a, b in zip(new, old, strict=True)))


class _RunOutput(NamedTuple):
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
class _Problem:
    """Validated inputs of one batched recursion."""

    model: LinearModel
    z: FloatArray  # (M, N, p)
    u: FloatArray  # (M, N, m)
    param_Q: MatrixParametrisation
    param_R: MatrixParametrisation
    Q_theta: FloatArray
    variant: _ThirdMoments | _NoMoments
    linear: bool


def _initial_state(
    problem: _Problem,
    theta0: FloatArray,
    P_theta0: FloatArray,
    x0: FloatArray,
    P0: FloatArray,
    P_xtheta0: FloatArray,
) -> _State:
    runs = problem.z.shape[0]
    n, k = problem.model.n_states, theta0.size
    kq = problem.param_Q.n_parameters
    theta = np.array(np.broadcast_to(theta0, (runs, k)))
    R, dR = problem.param_R.evaluate(theta[:, kq:])
    return _State(
        x=np.array(np.broadcast_to(x0, (runs, n)), dtype=np.float64),
        Px=np.array(np.broadcast_to(P0, (runs, n, n))),
        Pxt=np.array(np.broadcast_to(P_xtheta0, (runs, n, k))),
        Pt=np.array(np.broadcast_to(P_theta0, (runs, k, k))),
        moments=np.zeros((runs, k, n, n)),
        theta=theta,
        R=R,
        dR=np.asarray(dR),
    )


def _run(
    problem: _Problem,
    state: _State,
    *,
    freeze: bool = False,
    keep_trajectory: bool = False,
) -> _RunOutput:
    """The batched recursion over all samples (inputs validated).

    With ``freeze`` theta and P_theta stay at their start and ``score`` sums
    the increments (``P_theta0`` times the log-likelihood gradient).
    """
    model, z, u = problem.model, problem.z, problem.u
    runs, n_samples, _ = z.shape
    k = state.theta.shape[1]
    kq = problem.param_Q.n_parameters
    band = PLAUSIBILITY_BAND * np.maximum(np.einsum("mnp,mnp->m", z, z) / max(n_samples, 1), 1e-300)
    checks = _Checks(band, problem.linear)
    score, loglik = np.zeros((runs, k)), np.zeros(runs)
    diverged_at = np.full(runs, -1, dtype=np.int64)
    reasons = [""] * runs
    traj_theta = np.empty((runs, n_samples, k)) if keep_trajectory else None
    traj_P = np.empty((runs, n_samples, k, k)) if keep_trajectory else None
    S_last = np.full((runs, z.shape[2], z.shape[2]), np.nan)
    for step in range(n_samples):
        F, H, G, B, D = model.at(step)
        with np.errstate(all="ignore"):  # overflow becomes a divergence flag, not a warning
            updated, inc = _measurement_update(
                state, z[:, step], u[:, step], H, D, kq, problem.variant
            )
            if freeze:
                score += inc.dtheta
            else:
                Pt = updated.Pt - inc.fisher
                Pt = 0.5 * (Pt + np.swapaxes(Pt, 1, 2))
                Pxt = updated.Pxt
                if problem.linear:
                    Pt, Pxt = _safeguard(updated.Px, Pxt, Pt)
                updated = updated._replace(theta=updated.theta + inc.dtheta, Pt=Pt, Pxt=Pxt)
            alive = diverged_at < 0
            loglik += np.where(alive, inc.loglik, 0.0)
            if keep_trajectory:
                traj_theta[:, step] = np.where(alive[:, None], updated.theta, np.nan)  # type: ignore[index]
                traj_P[:, step] = np.where(alive[:, None, None], updated.Pt, np.nan)  # type: ignore[index]
            predicted, Q = _time_update(
                updated,
                u[:, step],
                F,
                G,
                B,
                problem.param_Q,
                problem.param_R,
                problem.Q_theta,
                problem.variant,
            )
            bad = _diverged(predicted, inc.sign, Q, H, G, checks) & alive
        if np.any(bad):
            for r in np.nonzero(bad)[0]:
                diverged_at[r] = step
                one = _State(*(a[r] for a in predicted))
                reasons[r] = _reason(one, float(inc.sign[r]), Q[r], H, G, float(band[r]))
            predicted = _freeze(diverged_at >= 0, predicted, state)
        if step == n_samples - 1:  # the innovation covariance of the last measurement
            S_last = np.where(
                (diverged_at < 0)[:, None, None], H @ state.Px @ H.T + state.R, S_last
            )
        state = predicted
    return _RunOutput(
        state.theta, state.Pt, score, loglik, diverged_at, reasons, traj_theta, traj_P, S_last
    )


def _parametrisations(
    model: LinearModel, structure: NoiseStructure | None, kind: Parametrisation
) -> tuple[MatrixParametrisation, MatrixParametrisation]:
    resolved = resolve_noise_structure(structure, model.n_noise, model.n_outputs)
    return (
        MatrixParametrisation(resolved.Q, kind, "Q"),
        MatrixParametrisation(resolved.R, kind, "R"),
    )


def frozen_score(
    model: LinearModel,
    measurements: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    *,
    x0: ArrayLike,
    P0: ArrayLike,
    structure: NoiseStructure | None = None,
    parametrisation: Parametrisation = "log",
) -> tuple[float, FloatArray]:
    """Exact Kalman log-likelihood and its gradient in ``theta`` (the testing hook of 3-OM).

    The 3-OM recursion with ``theta`` and ``P_theta = I`` frozen sums the score
    of the Kalman filter's prediction-error log-likelihood from ``(x0, P0)``;
    the tests compare it with finite differences.

    Returns
    -------
    (float, (k,) ndarray)
        Log-likelihood and its gradient with respect to ``theta`` (log or
        linear coordinates).

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel, simulate
    >>> from filterpy_noisecov.estimators.threeom import frozen_score
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> z = simulate(model, 0.5, 1.0, 200, rng=0)
    >>> loglik, grad = frozen_score(model, z, 0.5, 1.0, x0=[0.0], P0=[[1.0]])
    >>> grad.shape
    (2,)
    """
    z = as_time_series(measurements, "measurements", model.n_outputs, channel_name="n_outputs")
    param_Q, param_R = _parametrisations(model, structure, parametrisation)
    Q_arr = as_covariance(Q, "Q", model.n_noise)
    R_arr = as_covariance(R, "R", model.n_outputs, positive_definite=True)
    theta = np.concatenate([param_Q.initial(Q_arr), param_R.initial(R_arr)])
    k, n = theta.size, model.n_states
    problem = _Problem(
        model,
        z[None],
        np.zeros((1, z.shape[0], model.n_inputs)),
        param_Q,
        param_R,
        np.zeros((k, k)),
        VARIANTS["3-om"],
        parametrisation == "linear",
    )
    start = as_initial_state(model, x0, ())
    P0_arr = as_covariance(P0, "P0", n)
    out = _run(
        problem,
        _initial_state(problem, theta, np.eye(k), start, P0_arr, np.zeros((n, k))),
        freeze=True,
    )
    return float(out.loglik[0]), np.asarray(out.score[0])


def estimate_threeom(
    model: LinearModel,
    measurements: ArrayLike,
    *,
    Q0: ArrayLike,
    R0: ArrayLike,
    x0: ArrayLike | None = None,
    P0: ArrayLike | None = None,
    inputs: ArrayLike | None = None,
    structure: NoiseStructure | None = None,
    parametrisation: Parametrisation = "log",
    P_theta0: ArrayLike | None = None,
    P_xtheta0: ArrayLike | None = None,
    Q_theta: ArrayLike | None = None,
    variant: Variant = "3-om",
    return_trajectory: bool = False,
) -> ThreeOMEstimate:
    """Estimate Q and R recursively with the third-order-moment estimator (3-OM).

    Works for time-invariant and time-varying models (``F``, ``H``, ``G``,
    ``B``, ``D`` with a leading time axis) and needs no stable ``F``. The
    estimate after the last sample is returned; ``return_trajectory`` also
    keeps ``theta_hat`` and ``P_theta`` after every measurement.

    Parameters
    ----------
    model : LinearModel
    measurements : (N, p) or (n_runs, N, p) array_like
        A leading batch axis runs many logs at once, vectorised.
    Q0, R0 : array_like
        Initial guesses; they set ``theta_hat`` at time 0.
    x0 : (n,) or (n_runs, n) array_like, optional
        Prior mean of the state (zeros).
    P0 : (n, n) array_like, optional
        Prior covariance of the state (identity).
    inputs : (N, m) or (n_runs, N, m) array_like, optional
        Known inputs (required when the model has ``B``/``D``).
    structure : NoiseStructure, optional
        Free elements of ``Q`` and ``R`` (default: both full). Known entries
        stay fixed at the values given in the structure.
    parametrisation : {"log", "linear"}, default "log"
        ``"log"``: log-variances (log-Cholesky for full matrices): positive by
        construction and robust. ``"linear"``: the entries themselves, with
        the safeguard that keeps the joint covariance PSD.
    P_theta0 : (k, k) array_like, optional
        Prior covariance of ``theta`` in the chosen coordinates (identity).
    P_xtheta0 : (n, k) array_like, optional
        Prior cross covariance (zero); the joint prior must be PSD.
    Q_theta : (k, k) array_like, optional
        Random-walk covariance added to ``P_theta`` each step, to track slowly
        drifting covariances (zero: constant parameters).
    variant : {"3-om", "slide", "ekf"}, default "3-om"
        ``"3-om"``: the full recursion. ``"slide"``: the update printed in
        the SYSID 2009 slides, without the quadratic innovation term; it only
        learns the steady-state gain (the Q/R ratio), so its answer depends on
        the start. ``"ekf"``: the plain augmented EKF, which cannot learn Q or
        R (``theta`` stays put).
    return_trajectory : bool, default False
        Keep ``theta_hat`` and ``P_theta`` after every measurement.

    Returns
    -------
    ThreeOMEstimate
        ``entries`` and ``standard_errors`` are in the linear coordinates of
        the structure (the entries of ``Q`` and ``R``), mapped from ``theta``
        and ``P_theta`` through the parametrisation's Jacobian.

    Raises
    ------
    DivergenceError
        A single log whose recursion produced NaN/inf, lost positive
        definiteness or ran away (batched runs are flagged in ``diverged``
        instead, with a :class:`DivergenceWarning`).
    DataError
        Fewer scalar measurements than parameters.

    Warns
    -----
    ShortLogWarning
        A parameter whose standard error is above half its size, or about
        which the data taught nothing (its variance stayed at its prior).

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel, simulate, estimate_threeom
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> z = simulate(model, 0.5, 1.0, 401, x0=[20.0], P0=[[0.1]], n_runs=500, rng=3)
    >>> est = estimate_threeom(model, z, Q0=1.0, R0=0.5, x0=[20.0], P0=[[1.0]])
    >>> est.Q.shape, bool(abs(est.Q.mean() - 0.57) < 0.05), bool(abs(est.R.mean() - 1.0) < 0.05)
    ((500, 1, 1), True, True)
    """
    check_model(model)
    model.require_discrete("the 3-OM estimator")
    model.require_noise_inputs("the 3-OM estimator")
    if not isinstance(variant, str) or variant not in VARIANTS:
        raise ModelError(f"variant must be one of {tuple(VARIANTS)}, got {variant!r}.")
    z = as_time_series(measurements, "measurements", model.n_outputs, channel_name="n_outputs")
    check_informative(z, "measurements")
    data_scale(z)  # refuses data whose covariances leave float64
    if model.n_steps is not None and z.shape[-2] > model.n_steps:
        raise ModelError(
            f"measurements have {z.shape[-2]} samples but the time-varying model only "
            f"{model.n_steps} steps."
        )
    single = z.ndim == 2
    zb = z[None] if single else z
    u = as_inputs(model, inputs, zb if inputs is None or np.ndim(inputs) == 3 else z)
    ub = np.broadcast_to(u if u.ndim == 3 else u[None], (*zb.shape[:-1], model.n_inputs))
    param_Q, param_R = _parametrisations(model, structure, parametrisation)
    Q0_arr = as_covariance(Q0, "Q0", model.n_noise)
    R0_arr = as_covariance(R0, "R0", model.n_outputs, positive_definite=True)
    _require_identifiable(model, param_Q, param_R, Q0_arr, R0_arr)
    theta0 = np.concatenate([param_Q.initial(Q0_arr), param_R.initial(R0_arr)])
    k = theta0.size
    if k == 0:
        raise ModelError("the structure has no free parameters: every entry of Q and R is fixed.")
    if zb.shape[1] * model.n_outputs < k:
        raise DataError(
            f"3-OM needs at least as many scalar measurements as parameters: {zb.shape[1]} "
            f"sample(s) of {model.n_outputs} output(s) for {k} parameters; use a log of at least "
            f"{-(-k // max(model.n_outputs, 1))} samples."
        )
    n = model.n_states
    start = as_initial_state(model, x0, zb.shape[:1])
    P0_arr = np.eye(n) if P0 is None else as_covariance(P0, "P0", n)
    Pt0 = np.eye(k) if P_theta0 is None else as_covariance(P_theta0, "P_theta0", k)
    Pxt0 = (
        np.zeros((n, k))
        if P_xtheta0 is None
        else as_matrix(P_xtheta0, "P_xtheta0", (n, k), allow_scalar=True)
    )
    joint = np.block([[P0_arr, Pxt0], [Pxt0.T, Pt0]])
    if np.linalg.eigvalsh(joint)[0] < -1e-12 * np.abs(joint).max():
        raise CovarianceError(
            "the joint prior [[P0, P_xtheta0], [P_xtheta0^T, P_theta0]] is not positive "
            "semidefinite; shrink P_xtheta0."
        )
    Qt = np.zeros((k, k)) if Q_theta is None else as_covariance(Q_theta, "Q_theta", k)
    problem = _Problem(
        model,
        zb,
        np.asarray(ub),
        param_Q,
        param_R,
        Qt,
        VARIANTS[variant],
        parametrisation == "linear",
    )
    state = _initial_state(problem, theta0, Pt0, start, P0_arr, Pxt0)
    out = _run(problem, state, keep_trajectory=return_trajectory)
    diverged = out.diverged_at >= 0
    if single and diverged[0]:
        raise DivergenceError(
            f"the {VARIANT_NAMES[variant]} diverged at sample {int(out.diverged_at[0])}: "
            f"{out.reasons[0]}{_prior_advice(problem, start, P0_arr, R0_arr)}; try the log "
            "parametrisation, a smaller P_theta0 or better initial guesses."
        )
    if np.any(diverged):
        warn(
            f"the recursion diverged in {int(diverged.sum())} of {zb.shape[0]} run(s) (first "
            f"reason: {out.reasons[int(np.argmax(diverged))]}); their Q and R are NaN, see "
            "result.diverged and result.diverged_at.",
            DivergenceWarning,
        )
    options = {
        "variant": variant,
        "parametrisation": parametrisation,
        "structure_Q": param_Q.structure.kind,
        "structure_R": param_R.structure.kind,
        "Q0": Q0_arr,
        "R0": R0_arr,
        "P0": P0_arr,
        "P_theta0": Pt0,
        "random_walk": bool(np.any(Qt)),
        "x0_given": x0 is not None,
        "time_varying": model.is_time_varying,
    }
    return _result(problem, out, diverged, single, variant, options)


def _require_identifiable(
    model: LinearModel,
    param_Q: MatrixParametrisation,
    param_R: MatrixParametrisation,
    Q0: FloatArray,
    R0: FloatArray,
) -> None:
    """The rank test of the correlation method, for a time-invariant model.

    Whether the data can tell the parameters apart is a property of the
    model, not of the estimator: 3-OM on an unidentifiable structure would
    return its prior in the invisible directions (or diverge) instead of saying so.
    """
    from .cm import DEFAULT_RANK_RTOL, cm_design, default_n_lags, unidentifiable_error

    if model.is_time_varying:
        return
    structure = ResolvedStructure(param_Q.structure, param_R.structure)
    try:
        gain = usable_filter(model, Q0, R0, n_samples=10**9).gain.filter_gain
    except NoiseCovError:
        return  # no stabilising gain to test with (an undetectable unstable mode)
    lags = default_n_lags(model)
    report = cm_design(model, gain, lags, structure).identifiability
    if not report.identifiable:
        raise unidentifiable_error(model, gain, lags, structure, report, DEFAULT_RANK_RTOL)


def _prior_advice(problem: _Problem, x0: FloatArray, P0: FloatArray, R0: FloatArray) -> str:
    """A hint when the first measurement is far outside the prior (a common cause)."""
    _, H, _, _, D = problem.model.at(0)
    e = problem.z[0, 0] - np.atleast_2d(x0)[0] @ H.T - problem.u[0, 0] @ D.T
    S = H @ P0 @ H.T + R0
    nis = float(e @ np.linalg.solve(S, e))
    if nis <= 1e4:
        return ""
    return (
        f" (the first measurement is {np.sqrt(nis):.0f} standard deviations from the prior "
        "x0, P0: give x0 near the first measurement or a much larger P0)"
    )


def _entry_jacobian(
    param_Q: MatrixParametrisation, param_R: MatrixParametrisation, theta: FloatArray
) -> FloatArray:
    """``d entries / d theta`` for each run, ``(M, k, k)`` (block diagonal in Q and R)."""
    kq = param_Q.n_parameters
    runs, k = theta.shape
    jac = np.zeros((runs, k, k))
    for param, part in ((param_Q, slice(0, kq)), (param_R, slice(kq, k))):
        if param.n_parameters:
            _, dM = param.evaluate(theta[:, part])  # (M, k_part, m, m)
            jac[:, part, part] = np.swapaxes(param.structure.parameters(dM), 1, 2)
    return jac


def _result(
    problem: _Problem,
    out: _RunOutput,
    diverged: BoolArray,
    single: bool,
    variant: str,
    options: dict[str, Any],
) -> ThreeOMEstimate:
    """Assemble the estimate: Q, R, entries with their covariance, warnings."""
    param_Q, param_R = problem.param_Q, problem.param_R
    kq = param_Q.n_parameters
    Q = param_Q.evaluate(out.theta[:, :kq])[0]
    R = param_R.evaluate(out.theta[:, kq:])[0]
    Q = np.where(diverged[:, None, None], np.nan, Q)
    R = np.where(diverged[:, None, None], np.nan, R)
    structure = ResolvedStructure(param_Q.structure, param_R.structure)
    entries = np.concatenate(
        [param_Q.structure.parameters(Q), param_R.structure.parameters(R)], axis=1
    )
    jac = _entry_jacobian(param_Q, param_R, out.theta)
    covariance = jac @ out.P_theta @ np.swapaxes(jac, 1, 2)
    covariance = np.where(
        diverged[:, None, None], np.nan, 0.5 * (covariance + np.swapaxes(covariance, 1, 2))
    )
    se = np.sqrt(np.maximum(np.diagonal(covariance, axis1=1, axis2=2), 0.0))
    on_boundary = _on_boundary(structure, Q, R, se) & ~diverged
    ok = ~diverged
    if np.any(ok):
        stuck = _warn_nothing_learnt(
            structure.names, out.P_theta[ok], options["P_theta0"], int(ok.sum())
        )
        relative = relative_standard_errors(structure, entries[ok], se[ok])
        warn_short_log(
            structure.names, relative, np.broadcast_to(stuck, relative.shape), problem.z.shape[1]
        )
    trajectory = None
    if out.trajectory_theta is not None and out.trajectory_P is not None:
        trajectory = Trajectory(
            theta=out.trajectory_theta[0] if single else out.trajectory_theta,
            P_theta=out.trajectory_P[0] if single else out.trajectory_P,
        )

    def pick(array: np.ndarray[Any, np.dtype[Any]]) -> np.ndarray[Any, np.dtype[Any]]:
        return array[0] if single else array

    return ThreeOMEstimate(
        Q=pick(Q),
        R=pick(R),
        method="ekf" if variant == "ekf" else "threeom",
        variant=VARIANT_NAMES[variant],
        options=options,
        parameter_names=param_Q.names + param_R.names,
        theta=pick(out.theta),
        n_samples=problem.z.shape[1],
        entry_names=structure.names,
        entries=pick(entries),
        parameter_covariance=pick(covariance),
        on_boundary=pick(on_boundary),
        notes=(),
        theta_covariance=pick(out.P_theta),
        diverged=pick(diverged),
        diverged_at=pick(out.diverged_at),
        log_likelihood=pick(out.loglik),
        trajectory=trajectory,
        innovation_covariance=pick(out.innovation_covariance),
        structure=structure,
    )


def _on_boundary(
    structure: ResolvedStructure, Q: FloatArray, R: FloatArray, se: FloatArray
) -> BoolArray:
    """Runs whose Q or R has an eigenvalue at zero (possible in linear coordinates)."""
    k_q = structure.Q.n_parameters
    flags = np.zeros(Q.shape[0], dtype=bool)
    for matrix, part in ((Q, se[:, :k_q]), (R, se[:, k_q:])):
        scale = np.nanmax(part, axis=1, initial=0.0) if part.size else np.zeros(len(matrix))
        clean = np.nan_to_num(matrix)
        flags |= boundary_mask(clean, np.nan_to_num(scale)).any(axis=-1)
    return flags


def _warn_nothing_learnt(
    names: tuple[str, ...], P_theta: FloatArray, prior: FloatArray, runs: int
) -> BoolArray:
    """ShortLogWarning for parameters whose posterior variance stayed at the prior's.

    Returns which parameters those are (they get no second, short-log warning).
    """
    post = np.diagonal(P_theta, axis1=1, axis2=2)
    base = np.maximum(np.diag(prior), 1e-300)
    stuck = np.asarray(np.all(post >= NOTHING_LEARNT * base, axis=0))
    if np.any(stuck):
        listed = ", ".join(n for n, s in zip(names, stuck, strict=True) if s)
        where = " in every run" if runs > 1 else ""
        warn(
            f"the data taught nothing about {listed}: the posterior variance stayed at "
            f"{100 * NOTHING_LEARNT:.0f} % of the prior or more{where}, so the estimate is the "
            "initial guess; check that H and G let the measurements see it, or use a longer log.",
            ShortLogWarning,
        )
    return stuck
