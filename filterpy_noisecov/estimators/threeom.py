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
rather than only their ratio. Without third moments (``M = 0``, ``N = 0``) and
the quadratic term the recursion is the plain augmented EKF, whose
``P_xtheta`` stays zero from a zero start: ``theta`` never moves.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from .._innovations import as_initial_state, as_inputs
from .._linalg import FloatArray, inverse_and_logdet, min_eigenvalues, project_psd
from .._model import LinearModel, NoiseStructure
from .._parametrisation import MatrixParametrisation, Parametrisation
from .._result import ThreeOMEstimate, Trajectory
from .._validation import as_covariance, as_matrix, as_time_series
from ..exceptions import CovarianceError, DivergenceError, DivergenceWarning, ModelError

Variant = Literal["3-om", "slide", "ekf"]

#: Human-readable names of the variants.
VARIANT_NAMES = {
    "3-om": "3-OM (third moments, quadratic term)",
    "slide": "slide-literal 3-OM (no quadratic innovation term)",
    "ekf": "plain augmented EKF",
}


@dataclass(frozen=True)
class _Flags:
    third_moments: bool
    r_moments: bool
    quadratic: bool


FLAGS = {
    "3-om": _Flags(True, True, True),
    "slide": _Flags(True, True, False),
    "ekf": _Flags(False, False, False),
}


class _RunOutput(NamedTuple):
    theta: FloatArray
    P_theta: FloatArray
    score: FloatArray
    loglik: FloatArray
    diverged_at: np.ndarray[Any, np.dtype[np.int64]]
    reasons: list[str]
    trajectory_theta: FloatArray | None
    trajectory_P: FloatArray | None


def run_recursion(
    model: LinearModel,
    z: FloatArray,
    u: FloatArray,
    param_Q: MatrixParametrisation,
    param_R: MatrixParametrisation,
    theta0: FloatArray,
    P_theta0: FloatArray,
    x0: FloatArray,
    P0: FloatArray,
    P_xtheta0: FloatArray,
    Q_theta: FloatArray,
    flags: _Flags,
    *,
    freeze: bool = False,
    safeguard: bool = False,
    keep_trajectory: bool = False,
) -> _RunOutput:
    """The batched recursion over ``z`` of shape ``(M, N, p)`` (validated inputs).

    With ``freeze`` the filter keeps ``theta0`` and ``P_theta0`` and returns
    the summed increments in ``score`` (``P_theta0`` times the log-likelihood
    gradient) and the log-likelihood in ``loglik``.
    """
    runs, n_samples, p = z.shape
    n = model.n_states
    kq, kr = param_Q.n_parameters, param_R.n_parameters
    k = kq + kr
    theta = np.array(np.broadcast_to(theta0, (runs, k)))
    Pt = np.array(np.broadcast_to(P_theta0, (runs, k, k)))
    x = np.array(np.broadcast_to(x0, (runs, n)))
    Px = np.array(np.broadcast_to(P0, (runs, n, n)))
    Pxt = np.array(np.broadcast_to(P_xtheta0, (runs, n, k)))
    Mom = np.zeros((runs, k, n, n))
    score = np.zeros((runs, k))
    loglik = np.zeros(runs)
    alive = np.ones(runs, dtype=bool)
    diverged_at = np.full(runs, -1, dtype=np.int64)
    reasons = [""] * runs
    traj_theta = np.empty((runs, n_samples, k)) if keep_trajectory else None
    traj_P = np.empty((runs, n_samples, k, k)) if keep_trajectory else None
    eye_n = np.eye(n)
    R, dR = param_R.evaluate(theta[:, kq:])
    for step in range(n_samples):
        F, H, G, B, D = model.at(step)
        # ---- measurement update (R, dR evaluated at theta[k|k-1]) -------------------------
        e = z[:, step] - x @ H.T - u[:, step] @ D.T
        S = H @ Px @ H.T + R
        S = 0.5 * (S + np.swapaxes(S, 1, 2))
        S_inv, logdet, sign = inverse_and_logdet(S)
        K = Px @ H.T @ S_inv
        A = eye_n - K @ H
        Sie = np.einsum("mab,mb->ma", S_inv, e)
        loglik -= 0.5 * (logdet + np.einsum("mp,mp->m", e, Sie) + p * np.log(2 * np.pi))
        N = np.zeros((runs, k, p, p))
        if flags.r_moments and kr:
            N = np.einsum("mij,mjab->miab", Pt[:, :, kq:], dR)
        Gi = H @ Mom @ H.T + N if flags.third_moments else N
        C = np.einsum("mnk,pn->mkp", Pxt, H)  # (M, k, p)
        dtheta = np.einsum("mkp,mp->mk", C, Sie)
        fisher = C @ S_inv @ np.swapaxes(C, 1, 2)
        if flags.quadratic:
            T = S_inv[:, None] @ Gi  # S^-1 G(i)
            trace_T = np.einsum("mkaa->mk", T)
            dtheta = dtheta + 0.5 * (np.einsum("ma,mkab,mb->mk", Sie, Gi, Sie) - trace_T)
            fisher = fisher + 0.5 * np.einsum("miab,mjba->mij", T, T)
        HtSie = Sie @ H  # H^T S^-1 e (M, n)
        drive = np.zeros((runs, n, k))
        if flags.third_moments:
            drive = np.einsum("mkab,mb->mak", Mom, HtSie)
        Pxt_new = A @ (Pxt + drive)
        if flags.r_moments and kr:
            Pxt_new = Pxt_new - K @ np.einsum("mkab,mb->mak", N, Sie)
        if flags.third_moments:
            Mom_new = A[:, None] @ Mom @ np.swapaxes(A, 1, 2)[:, None]
            if flags.r_moments and kr:
                Mom_new = Mom_new + K[:, None] @ N @ np.swapaxes(K, 1, 2)[:, None]
        else:
            Mom_new = Mom
        x_new = x + np.einsum("mnp,mp->mn", K, e)
        Px_new = A @ Px @ np.swapaxes(A, 1, 2) + K @ R @ np.swapaxes(K, 1, 2)
        if freeze:
            score += dtheta
            theta_new, Pt_new = theta, Pt
        else:
            theta_new = theta + dtheta
            Pt_new = Pt - fisher
            Pt_new = 0.5 * (Pt_new + np.swapaxes(Pt_new, 1, 2))
            if safeguard:
                Pt_new, Pxt_new = _safeguard(Px_new, Pxt_new, Pt_new)
        if keep_trajectory:
            traj_theta[:, step] = np.where(alive[:, None], theta_new, np.nan)  # type: ignore[index]
            traj_P[:, step] = np.where(alive[:, None, None], Pt_new, np.nan)  # type: ignore[index]
        # ---- time update ---------------------------------------------------------------
        Q, dQ = param_Q.evaluate(theta_new[:, :kq])
        GQGt = G @ Q @ G.T
        x_next = x_new @ F.T + u[:, step] @ B.T
        Px_next = F @ Px_new @ F.T + GQGt
        Px_next = 0.5 * (Px_next + np.swapaxes(Px_next, 1, 2))
        Pxt_next = F @ Pxt_new
        if flags.third_moments and kq:
            source = np.einsum("mij,mjab->miab", Pt_new[:, :, :kq], dQ)
            Mom_next = F @ Mom_new @ F.T + G @ source @ G.T
        else:
            Mom_next = F @ Mom_new @ F.T if flags.third_moments else Mom_new
        Pt_next = Pt_new + Q_theta
        R_next, dR_next = param_R.evaluate(theta_new[:, kq:])
        # ---- divergence: stop (freeze) a run at its first bad step ------------------------
        bad = _diverged(theta_new, Pt_next, Px_next, sign, Q, R_next)
        for r in np.nonzero(alive & bad)[0]:
            diverged_at[r] = step
            reasons[r] = _reason(theta_new[r], Pt_next[r], Px_next[r], sign[r], Q[r], R_next[r])
        alive &= ~bad
        keep = alive
        theta = np.where(keep[:, None], theta_new, theta)
        Pt = np.where(keep[:, None, None], Pt_next, Pt)
        x = np.where(keep[:, None], x_next, x)
        Px = np.where(keep[:, None, None], Px_next, Px)
        Pxt = np.where(keep[:, None, None], Pxt_next, Pxt)
        Mom = np.where(keep[:, None, None, None], Mom_next, Mom)
        R = np.where(keep[:, None, None], R_next, R)
        dR = np.where(keep[:, None, None, None], dR_next, dR)
    return _RunOutput(theta, Pt, score, loglik, diverged_at, reasons, traj_theta, traj_P)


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


def _indefinite(matrices: FloatArray) -> np.ndarray[Any, np.dtype[np.bool_]]:
    """Which matrices of a stack have an eigenvalue below -1e-9 of their largest diagonal."""
    scale = np.abs(np.einsum("mii->mi", matrices)).max(axis=1, initial=0.0)
    return np.asarray(min_eigenvalues(matrices) < -1e-9 * np.maximum(scale, 1e-300))


def _diverged(
    theta: FloatArray,
    Pt: FloatArray,
    Px: FloatArray,
    sign_S: FloatArray,
    Q: FloatArray,
    R: FloatArray,
) -> np.ndarray[Any, np.dtype[np.bool_]]:
    """Runs with NaN/inf, an indefinite ``P_theta``, ``Q(theta)`` or ``R(theta)``, or ``S``."""
    finite = np.all(np.isfinite(theta), axis=1) & np.all(np.isfinite(Pt), axis=(1, 2))
    finite &= np.all(np.isfinite(Px), axis=(1, 2))
    bad = ~finite | (sign_S <= 0)
    for stack in (Pt, Q, R):
        bad |= _indefinite(np.where(finite[:, None, None], stack, 0.0))
    return np.asarray(bad)


def _reason(
    theta: FloatArray, Pt: FloatArray, Px: FloatArray, sign_S: float, Q: FloatArray, R: FloatArray
) -> str:
    """Why one run was flagged by :func:`_diverged`."""
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(Pt)) and np.all(np.isfinite(Px))):
        return "NaN or infinite values"
    if sign_S <= 0:
        return "innovation covariance not positive definite"
    for name, matrix in (("P_theta", Pt), ("Q(theta)", Q), ("R(theta)", R)):
        smallest = float(min_eigenvalues(matrix[None])[0])
        if _indefinite(matrix[None])[0]:
            return f"{name} lost positive semidefiniteness (smallest eigenvalue {smallest:.3g})"
    return "unknown"


def _parametrisations(
    model: LinearModel, structure: NoiseStructure | None, kind: Parametrisation
) -> tuple[MatrixParametrisation, MatrixParametrisation]:
    resolved = (NoiseStructure() if structure is None else structure).resolve(
        model.n_noise, model.n_outputs
    )
    return (
        MatrixParametrisation(resolved.Q, kind, "Q"),
        MatrixParametrisation(resolved.R, kind, "R"),
    )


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
        the SYSID 2009 slides, without the quadratic innovation term and the
        R-part moments; it only learns the steady-state gain (the Q/R ratio),
        so its answer depends on the start. ``"ekf"``: the plain augmented
        EKF, which cannot learn Q or R (``theta`` stays put).
    return_trajectory : bool, default False
        Keep ``theta_hat`` and ``P_theta`` after every measurement.

    Returns
    -------
    ThreeOMEstimate

    Raises
    ------
    DivergenceError
        A single log whose recursion produced NaN/inf or an indefinite
        ``P_theta`` (batched runs are flagged in ``diverged`` instead, with a
        :class:`DivergenceWarning`).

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
    model.require_discrete("the 3-OM estimator")
    if variant not in FLAGS:
        raise ModelError(f"variant must be one of {tuple(FLAGS)}, got {variant!r}.")
    z = as_time_series(measurements, "measurements", model.n_outputs, channel_name="n_outputs")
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
    theta0 = np.concatenate([param_Q.initial(Q0_arr), param_R.initial(R0_arr)])
    k = theta0.size
    if k == 0:
        raise ModelError("the structure has no free parameters: every entry of Q and R is fixed.")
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
    out = run_recursion(
        model,
        zb,
        ub,
        param_Q,
        param_R,
        theta0,
        Pt0,
        start,
        P0_arr,
        Pxt0,
        Qt,
        FLAGS[variant],
        safeguard=parametrisation == "linear",
        keep_trajectory=return_trajectory,
    )
    diverged = out.diverged_at >= 0
    if single and diverged[0]:
        raise DivergenceError(
            f"the {VARIANT_NAMES[variant]} diverged at sample {int(out.diverged_at[0])}: "
            f"{out.reasons[0]}; try the log parametrisation, a smaller P_theta0 or better "
            "initial guesses."
        )
    if np.any(diverged):
        warnings.warn(
            f"the recursion diverged in {int(diverged.sum())} of {zb.shape[0]} run(s) (first "
            f"reason: {out.reasons[int(np.argmax(diverged))]}); their Q and R are NaN, see "
            "result.diverged and result.diverged_at.",
            DivergenceWarning,
            stacklevel=2,
        )
    kq = param_Q.n_parameters
    Q = param_Q.evaluate(out.theta[:, :kq])[0]
    R = param_R.evaluate(out.theta[:, kq:])[0]
    Q = np.where(diverged[:, None, None], np.nan, Q)
    R = np.where(diverged[:, None, None], np.nan, R)
    trajectory = None
    if return_trajectory:
        assert out.trajectory_theta is not None and out.trajectory_P is not None
        trajectory = Trajectory(
            theta=out.trajectory_theta[0] if single else out.trajectory_theta,
            P_theta=out.trajectory_P[0] if single else out.trajectory_P,
        )

    def pick(array: np.ndarray[Any, np.dtype[Any]]) -> np.ndarray[Any, np.dtype[Any]]:
        return array[0] if single else array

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
    return ThreeOMEstimate(
        Q=pick(Q),
        R=pick(R),
        method="ekf" if variant == "ekf" else "threeom",
        variant=VARIANT_NAMES[variant],
        options=options,
        parameter_names=param_Q.names + param_R.names,
        theta=pick(out.theta),
        n_samples=z.shape[-2],
        theta_covariance=pick(out.P_theta),
        diverged=pick(diverged),
        diverged_at=pick(out.diverged_at),
        log_likelihood=pick(out.loglik),
        trajectory=trajectory,
    )
