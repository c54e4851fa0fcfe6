"""Exact Gaussian log-likelihood of a linear state-space model and its score in (Q, R).

The prediction-error decomposition of the Kalman filter from ``x[0|-1] = x0``,
``P[0|-1] = P0``: ``log L = -1/2 sum_k (log det S_k + e_k^T S_k^-1 e_k + p_k log 2 pi)``,
with the derivative of every quantity carried forward for each parameter
(``dP``, ``dx``; forward-mode sensitivities), so the score is exact.

Missing entries (NaN) of a measurement vector are dropped exactly: their rows of
``H`` and ``R`` are replaced by zero and a unit variance with a zero innovation,
which leaves the gain and the likelihood those of the observed entries only.

Speed from structure: for a time-invariant model the Riccati recursion
converges geometrically. Once ``P`` and every ``dP`` change by less than
:data:`RICCATI_TOLERANCE` of their size between two steps (and no measurement
is missing afterwards), the gain is constant and the rest of the log is the
fixed-gain filter CM uses. A long log then costs one pass of the innovation
filter kernel (:mod:`filterpy_noisecov._filters`) and one FFT of its
innovations per run: with ``Fbar = F - F K H`` and
``C_j = sum_t e[t+j] e[t]^T``, the score's cross term is
``sum_t dx_t^T H^T S^-1 e_t = dx_0^T y + <F dK, W>``,
``y = sum_t Fbar^(t T) H^T S^-1 e_t`` and
``W = sum_(j>=1) Fbar^((j-1) T) H^T S^-1 C_j``, both truncated where
``||Fbar^j||`` falls below :data:`DECAY_TOLERANCE`. Many short logs instead run
the constant-gain steps vectorised over the runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.fft
import scipy.linalg

from ._innovations import filtered_innovations
from ._linalg import FloatArray, SchurForm, inverse_and_logdet
from ._model import LinearModel
from ._result import BoolArray
from .exceptions import ModelError

__all__ = [
    "DECAY_TOLERANCE",
    "RICCATI_TOLERANCE",
    "LikelihoodPass",
    "NoiseDerivatives",
    "Start",
    "diffuse_start",
    "known_start",
    "likelihood_pass",
    "stationary_start",
]

#: Relative change of ``P`` and ``dP`` between two steps below which the filter is steady.
RICCATI_TOLERANCE = 1e-12
#: Diffuse columns below this size (the start's columns are orthonormal) no longer count.
DIFFUSE_DECAY = 1e-10
#: Powers of the closed-loop matrix below this (Frobenius) norm are dropped from the score.
DECAY_TOLERANCE = 1e-15
LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class NoiseDerivatives:
    """``Q``, ``R`` of each run and their derivatives with respect to ``k`` parameters.

    Attributes
    ----------
    Q : (runs, g, g) ndarray
    R : (runs, p, p) ndarray
    dQ : (runs, k, g, g) ndarray
    dR : (runs, k, p, p) ndarray
    """

    Q: FloatArray
    R: FloatArray
    dQ: FloatArray
    dR: FloatArray

    @property
    def n_parameters(self) -> int:
        """Number of parameters ``k``."""
        return int(self.dQ.shape[1])


@dataclass(frozen=True)
class Start:
    """Prior of the first state, ``x[0|-1] = x0 + A0 delta + N(0, P0)``, ``dP0`` per
    parameter, with ``delta`` diffuse (a flat prior; ``A0`` orthonormal, often empty)."""

    x0: FloatArray  # (runs, n)
    P0: FloatArray  # (runs, n, n)
    dP0: FloatArray  # (runs, k, n, n)
    A0: FloatArray | None = None  # (n, d)


class LikelihoodPass(NamedTuple):
    """What one pass of the filter gives.

    Attributes
    ----------
    log_likelihood : (runs,) ndarray
    score : (runs, k) ndarray
        Gradient of the log-likelihood (zeros when not asked for).
    n_observed : (runs,) ndarray
        Scalar measurements that entered the likelihood.
    steady_from : int
        Sample from which the constant gain was used (``N``: never).
    information : (runs, k, k) ndarray or None
        Expected (Fisher) information of the whole log in the steady state,
        ``N [1/2 tr(S^-1 dS_i S^-1 dS_j) + tr(H^T S^-1 H X_ij)]`` with
        ``X_ij = Fbar X_ij Fbar^T + F dK_i S dK_j^T F^T`` (the covariance of the
        state derivatives); None where the filter never became steady or ``n`` is
        too large for the Kronecker-form Stein solve.
    """

    log_likelihood: FloatArray
    score: FloatArray
    n_observed: FloatArray
    steady_from: int
    information: FloatArray | None = None


def known_start(x0: FloatArray, P0: FloatArray, runs: int, k: int) -> Start:
    """A prior that does not depend on the parameters."""
    n = P0.shape[-1]
    return Start(
        np.broadcast_to(x0, (runs, n)).copy(),
        np.broadcast_to(P0, (runs, n, n)).copy(),
        np.zeros((runs, k, n, n)),
    )


def stationary_start(model: LinearModel, x0: FloatArray, noise: NoiseDerivatives) -> Start:
    """The stationary state covariance ``P = F P F^T + G Q G^T`` (stable ``F``), and its
    derivatives, from Stein solves on one real Schur form of ``F`` shared by all runs."""
    runs, k = noise.dQ.shape[:2]
    n = model.n_states
    G = model.G
    drive = np.concatenate([noise.Q[:, None], noise.dQ], axis=1)  # (runs, 1 + k, g, g)
    rhs = (G @ drive @ G.T).reshape(-1, n, n)
    solved = SchurForm(model.F).solve_stein(rhs).reshape(runs, 1 + k, n, n)
    return Start(np.broadcast_to(x0, (runs, n)).copy(), solved[:, 0], solved[:, 1:])


def diffuse_start(
    model: LinearModel,
    x0: FloatArray,
    noise: NoiseDerivatives,
    first_error: FloatArray | None = None,
) -> Start:
    """Exact diffuse start of the modes with ``|lambda| >= 1``, stationary start of the rest.

    With the real Schur form ``F = U T U^T`` ordered so that the ``d`` unstable
    eigenvalues come first, ``U1 = U[:, :d]`` spans the unstable invariant subspace
    (diffuse: a flat prior) and the coordinates ``y2 = U2^T x`` follow the stable
    ``T22``: ``P0 = U2 S U2^T`` with ``S = T22 S T22^T + U2^T G Q G^T U2``. The
    likelihood is the limit ``log p + (d / 2) log kappa`` of the prior
    ``kappa U1 U1^T`` (Durbin & Koopman's diffuse log-likelihood), computed with
    the augmented filter of de Jong. It does not depend on ``x0`` along ``U1``, so
    with ``first_error`` (``z[0] - H x0 - D u[0]`` per run, NaN where a run's first
    sample is incomplete) ``x0`` moves along ``U1`` to fit it: data at a large level
    (map coordinates) then do not lose digits in ``b^T M^-1 b``.
    """
    runs, k = noise.dQ.shape[:2]
    n = model.n_states
    T, U, d = scipy.linalg.schur(
        model.F, output="real", sort=lambda re, im: re * re + im * im >= 1.0 - UNIT_ROOT_SLACK
    )
    U1, U2 = U[:, :d], U[:, d:]
    drive = np.concatenate([noise.Q[:, None], noise.dQ], axis=1)
    inner = U2.T @ model.G
    if n - d:
        rhs = (inner @ drive @ inner.T).reshape(-1, n - d, n - d)
        solved = SchurForm(T[d:, d:]).solve_stein(rhs).reshape(runs, 1 + k, n - d, n - d)
    else:
        solved = np.zeros((runs, 1 + k, 0, 0))
    P = U2 @ solved @ U2.T
    start = np.broadcast_to(x0, (runs, n)).copy()
    if d and first_error is not None:
        usable = np.all(np.isfinite(first_error), axis=1)
        shift = np.where(usable[:, None], first_error, 0.0) @ np.linalg.pinv(model.H @ U1).T
        start += shift @ U1.T
    return Start(start, P[:, 0], P[:, 1:], U1 if d else None)


#: Eigenvalues this close to the unit circle (in squared modulus) count as unit roots.
UNIT_ROOT_SLACK = 1e-9


def _t(a: FloatArray) -> FloatArray:
    return np.swapaxes(a, -1, -2)


@dataclass
class _Filter:
    """The filter's state between steps: prediction, covariance and their derivatives."""

    x: FloatArray  # (runs, n)
    P: FloatArray  # (runs, n, n)
    dx: FloatArray  # (runs, k, n)
    dP: FloatArray  # (runs, k, n, n)
    diffuse: _Diffuse | None = None


@dataclass
class _Diffuse:
    """The diffuse columns ``A`` of the state (``x = a + A delta``) and the sums that
    integrate ``delta`` out: ``M = sum E^T S^-1 E``, ``b = sum E^T S^-1 e``, ``E = H A``."""

    A: FloatArray  # (runs, n, d)
    dA: FloatArray  # (runs, k, n, d)
    M: FloatArray  # (runs, d, d)
    b: FloatArray  # (runs, d)
    dM: FloatArray  # (runs, k, d, d)
    db: FloatArray  # (runs, k, d)

    @classmethod
    def start(cls, A0: FloatArray, runs: int, k: int) -> _Diffuse:
        n, d = A0.shape
        return cls(
            np.broadcast_to(A0, (runs, n, d)).copy(),
            np.zeros((runs, k, n, d)),
            np.zeros((runs, d, d)),
            np.zeros((runs, d)),
            np.zeros((runs, k, d, d)),
            np.zeros((runs, k, d)),
        )

    def spent(self) -> bool:
        """The columns have decayed to nothing: the rest of the log adds nothing to M, b."""
        return bool(
            np.abs(self.A).max(initial=0.0) <= DIFFUSE_DECAY
            and np.abs(self.dA).max(initial=0.0) <= DIFFUSE_DECAY
        )

    def close(self, loglik: FloatArray, score: FloatArray) -> None:
        """Add ``-1/2 log|M| + 1/2 b^T M^-1 b`` and its derivative, in place (NaN for runs
        whose filter broke down)."""
        finite = np.all(np.isfinite(self.M), axis=(1, 2))
        M = np.where(finite[:, None, None], self.M, np.eye(self.M.shape[1]))
        eig = np.linalg.eigvalsh(M)
        if np.any(eig[:, 0] <= 1e-12 * np.maximum(eig[:, -1], 1e-300)):
            raise ModelError(
                "the diffuse start needs every unstable mode of F to show in the measurements "
                "(the information about the diffuse states is singular); give P0=... (and "
                "x0=...) instead, or remove the unobserved unstable mode."
            )
        Minv = np.linalg.inv(M)
        c = np.einsum("rij,rj->ri", Minv, self.b)
        loglik += np.where(
            finite, -0.5 * np.log(eig).sum(axis=1) + 0.5 * np.einsum("ri,ri->r", self.b, c), np.nan
        )
        if score.shape[1]:
            score += (
                -0.5 * np.einsum("rij,rkji->rk", Minv, self.dM)
                + np.einsum("ri,rki->rk", c, self.db)
                - 0.5 * np.einsum("ri,rkij,rj->rk", c, self.dM, c)
            )


def likelihood_pass(
    model: LinearModel,
    z: FloatArray,
    u: FloatArray,
    start: Start,
    noise: NoiseDerivatives,
    *,
    with_score: bool = True,
    tolerance: float = RICCATI_TOLERANCE,
) -> LikelihoodPass:
    """Log-likelihood (and score) of each run of ``z`` (``(runs, N, p)``, NaN = missing).

    Parameters
    ----------
    model : LinearModel
        Time-invariant or time-varying (leading time axis).
    z : (runs, N, p) ndarray
    u : (runs, N, m) ndarray
    start : Start
    noise : NoiseDerivatives
    with_score : bool
        Carry the derivatives (otherwise only the log-likelihood).
    tolerance : float
        :data:`RICCATI_TOLERANCE`, or 0 to never switch to the constant gain.
    """
    runs, N, _ = z.shape
    k = noise.n_parameters if with_score else 0
    dR = noise.dR[:, :k]
    observed = ~np.isnan(z)
    n_observed = observed.sum(axis=(1, 2)).astype(np.float64)
    state = _Filter(
        start.x0.copy(),
        start.P0.copy(),
        np.zeros((runs, k, model.n_states)),
        start.dP0[:, :k].copy(),
        None if start.A0 is None else _Diffuse.start(start.A0, runs, k),
    )
    loglik = np.zeros(runs)
    score = np.zeros((runs, k))
    steady_from = _transient(model, z, u, observed, state, noise, loglik, score, tolerance)
    if state.diffuse is not None:
        state.diffuse.close(loglik, score)
    information = None
    if steady_from < N:
        gain = _steady(
            model, z[:, steady_from:], u[:, steady_from:], state, noise.R, dR, loglik, score
        )
        if k and model.n_states <= MAX_KRONECKER_STATES:
            information = N * steady_information(model, gain)
    loglik -= 0.5 * LOG_2PI * n_observed
    return LikelihoodPass(loglik, score, n_observed, steady_from, information)


def _transient(
    model: LinearModel,
    z: FloatArray,
    u: FloatArray,
    observed: BoolArray,
    state: _Filter,
    noise: NoiseDerivatives,
    loglik: FloatArray,
    score: FloatArray,
    tolerance: float,
) -> int:
    """Step the filter and its derivatives until the gain settles (a time-invariant model,
    no measurement missing after it) or the log ends, in place; where it stopped."""
    N = z.shape[1]
    k = score.shape[1]
    dQ, dR = noise.dQ[:, :k], noise.dR[:, :k]
    missing_steps = np.flatnonzero(~observed.all(axis=(0, 2)))
    last_gap = int(missing_steps[-1]) if missing_steps.size else -1
    time_invariant = not model.is_time_varying
    GQG, dGQG = _process_noise(model.G if time_invariant else model.G[0], noise.Q, dQ)
    for step in range(N):
        F, H, G, B, D = model.at(step)
        if not time_invariant:
            GQG, dGQG = _process_noise(G, noise.Q, dQ)
        previous = (state.P, state.dP)
        _measurement_update(
            state, z[:, step], u[:, step], observed[:, step], H, D, noise.R, dR, loglik, score
        )
        state.x = state.x @ F.T + u[:, step] @ B.T
        state.P = _symmetric(F @ state.P @ F.T + GQG)
        state.dx = state.dx @ F.T
        state.dP = _symmetric(F @ state.dP @ F.T + dGQG)
        if state.diffuse is not None:
            state.diffuse.A = F @ state.diffuse.A
            state.diffuse.dA = F @ state.diffuse.dA
        settles = time_invariant and tolerance > 0 and last_gap < step < N - 1
        if settles and _settled(previous, (state.P, state.dP), tolerance):
            if state.diffuse is None or state.diffuse.spent():
                return int(step + 1)
    return int(N)


def _process_noise(G: FloatArray, Q: FloatArray, dQ: FloatArray) -> tuple[FloatArray, FloatArray]:
    return G @ Q @ G.T, G @ dQ @ G.T


def _symmetric(a: FloatArray) -> FloatArray:
    return 0.5 * (a + _t(a))


def _settled(
    before: tuple[FloatArray, FloatArray], after: tuple[FloatArray, FloatArray], tol: float
) -> bool:
    """Every run's ``P`` and ``dP`` stopped moving (relative to their largest entry)."""
    for old, new in zip(before, after, strict=True):
        if new.size == 0:
            continue
        size = np.abs(new).max()
        if not np.abs(new - old).max() <= tol * size:
            return False
    return True


def _measurement_update(
    state: _Filter,
    z: FloatArray,
    u: FloatArray,
    observed: BoolArray,
    H: FloatArray,
    D: FloatArray,
    R: FloatArray,
    dR: FloatArray,
    loglik: FloatArray,
    score: FloatArray,
) -> None:
    """One update of the filter, its derivatives, the log-likelihood and the score, in place."""
    runs, p = z.shape
    Hk: FloatArray = np.broadcast_to(H, (runs, *H.shape))
    Rk, dRk = R, dR
    e = z - state.x @ H.T - u @ D.T
    if not observed.all():  # a missing entry: no row of H, unit variance, zero innovation
        mask = observed.astype(np.float64)
        Hk = mask[:, :, None] * H
        pair = mask[:, :, None] * mask[:, None, :]
        Rk = pair * R + (1.0 - mask)[:, :, None] * np.eye(p)
        dRk = pair[:, None] * dR
        e = np.where(observed, e, 0.0)
    PHt = state.P @ _t(Hk)
    S = Hk @ PHt + Rk
    Sinv, logdet, _ = inverse_and_logdet(S)
    K = PHt @ Sinv
    a = np.einsum("rpq,rq->rp", Sinv, e)
    loglik -= 0.5 * (logdet + np.einsum("rp,rp->r", e, a))
    if score.shape[1]:
        dPHt = state.dP @ _t(Hk)[:, None]
        dS = Hk[:, None] @ dPHt + dRk
        de = -np.einsum("rpn,rkn->rkp", Hk, state.dx)
        score += (
            -0.5 * np.einsum("rpq,rkqp->rk", Sinv, dS)
            + 0.5 * np.einsum("rp,rkpq,rq->rk", a, dS, a)
            - np.einsum("rkp,rp->rk", de, a)
        )
        dK = (dPHt - K[:, None] @ dS) @ Sinv[:, None]
        KHdP = K[:, None] @ _t(dPHt)
        state.dP = state.dP - _t(KHdP) - KHdP + K[:, None] @ dS @ _t(K)[:, None]
        state.dx = state.dx + np.einsum("rknp,rp->rkn", dK, e) + np.einsum("rnp,rkp->rkn", K, de)
    if state.diffuse is not None:
        _diffuse_update(
            state.diffuse,
            Hk,
            Sinv,
            a,
            K,
            dS if score.shape[1] else None,
            dK if score.shape[1] else None,
            de if score.shape[1] else None,
        )
    state.x = state.x + np.einsum("rnp,rp->rn", K, e)
    state.P = state.P - K @ _t(PHt)


def _diffuse_update(
    diffuse: _Diffuse,
    Hk: FloatArray,
    Sinv: FloatArray,
    a: FloatArray,
    K: FloatArray,
    dS: FloatArray | None,
    dK: FloatArray | None,
    de: FloatArray | None,
) -> None:
    """One measurement of the diffuse columns: ``E = H A`` into ``M``, ``b`` (and their
    derivatives), then ``A <- A - K E``, in place (``a = S^-1 e``)."""
    E = Hk @ diffuse.A  # (runs, p, d)
    SinvE = Sinv @ E
    diffuse.M += _t(E) @ SinvE
    diffuse.b += np.einsum("rpd,rp->rd", E, a)
    if dS is not None and dK is not None and de is not None:
        dE = Hk[:, None] @ diffuse.dA  # (runs, k, p, d)
        cross = _t(dE) @ SinvE[:, None]
        diffuse.dM += cross + _t(cross) - _t(SinvE)[:, None] @ dS @ SinvE[:, None]
        diffuse.db += (
            np.einsum("rkpd,rp->rkd", dE, a)
            + np.einsum("rpd,rkp->rkd", SinvE, de)
            - np.einsum("rpd,rkpq,rq->rkd", SinvE, dS, a)
        )
        diffuse.dA = diffuse.dA - dK @ E[:, None] - K[:, None] @ dE
    diffuse.A = diffuse.A - K @ E


class _Steady(NamedTuple):
    """The constant-gain filter of each run."""

    logdet: FloatArray  # (runs,)
    Sinv: FloatArray  # (runs, p, p)
    dS: FloatArray  # (runs, k, p, p)
    K: FloatArray  # (runs, n, p) filter-form gain
    FdK: FloatArray  # (runs, k, n, p)
    Fbar: FloatArray  # (runs, n, n)


def _steady_gain(model: LinearModel, state: _Filter, R: FloatArray, dR: FloatArray) -> _Steady:
    F, H = model.F, model.H
    PHt = state.P @ H.T
    S = H @ PHt + R
    Sinv, logdet, _ = inverse_and_logdet(S)
    K = PHt @ Sinv
    dPHt = state.dP @ H.T
    dS = H @ dPHt + dR
    dK = (dPHt - K[:, None] @ dS) @ Sinv[:, None]
    Fbar = F - F @ K @ H
    return _Steady(logdet, Sinv, dS, K, F @ dK, Fbar)


def _steady(
    model: LinearModel,
    z: FloatArray,
    u: FloatArray,
    state: _Filter,
    R: FloatArray,
    dR: FloatArray,
    loglik: FloatArray,
    score: FloatArray,
) -> _Steady:
    """The rest of the log with the constant gain, in place: vectorised over runs for many
    short logs, one filter pass and one FFT per run for long ones. Returns the gain."""
    runs, N, _ = z.shape
    gain = _steady_gain(model, state, R, dR)
    if N < 3 * runs:
        E0, cross = _steady_steps(model, z, u, state, gain)
    else:
        E0, cross = _steady_filtered(model, z, u, state, gain)
    loglik -= 0.5 * (N * gain.logdet + np.einsum("rpq,rqp->r", gain.Sinv, E0))
    if score.shape[1]:
        SdS = gain.Sinv[:, None] @ gain.dS
        score += (
            -0.5 * N * np.einsum("rkpp->rk", SdS)
            + 0.5 * np.einsum("rkpq,rqp->rk", SdS @ gain.Sinv[:, None], E0)
            + cross
        )
    return gain


#: Largest state dimension whose steady information is solved in Kronecker form (n^2 unknowns).
MAX_KRONECKER_STATES = 12


def steady_information(model: LinearModel, gain: _Steady) -> FloatArray:
    """Fisher information per sample of the steady-state innovations model (see
    :class:`LikelihoodPass`), all runs at once."""
    runs, k = gain.dS.shape[:2]
    n = model.n_states
    SinvdS = gain.Sinv[:, None] @ gain.dS
    spread = 0.5 * np.einsum("ripq,rjqp->rij", SinvdS, SinvdS)
    S = np.linalg.inv(gain.Sinv)
    W = gain.FdK[:, :, None] @ S[:, None, None] @ _t(gain.FdK)[:, None]  # (runs, k, k, n, n)
    kron = np.einsum("rac,rbd->rabcd", gain.Fbar, gain.Fbar).reshape(runs, n * n, n * n)
    system = np.eye(n * n) - kron
    X = np.linalg.solve(system, W.reshape(runs, k * k, n * n).transpose(0, 2, 1))
    X = X.transpose(0, 2, 1).reshape(runs, k, k, n, n)
    weight = model.H.T @ gain.Sinv @ model.H  # (runs, n, n)
    drift = np.einsum("rnm,rijmn->rij", weight, X)
    info = spread + drift
    return np.asarray(0.5 * (info + _t(info)))


def _steady_steps(
    model: LinearModel, z: FloatArray, u: FloatArray, state: _Filter, gain: _Steady
) -> tuple[FloatArray, FloatArray]:
    """``sum e e^T`` and ``sum dx^T H^T S^-1 e``, stepping all runs together."""
    if model.n_states == 1 and model.n_outputs == 1:
        return _steady_steps_scalar(model, z, u, state, gain)
    H, D = model.H, model.D
    Kp = model.F @ gain.K
    drive_u = _t(model.B - Kp @ D)  # (runs, m, n)
    SinvH = gain.Sinv @ H  # (runs, p, n)
    FbarT, FdKe = _t(gain.Fbar), gain.FdK
    x, dx = state.x[:, None, :], state.dx  # rows: (runs, 1, n), (runs, k, n)
    runs, _, p = z.shape
    E0 = np.zeros((runs, p, p))
    cross = np.zeros(dx.shape[:2])
    has_score = dx.shape[1] > 0
    KpT = _t(Kp)
    for t in range(z.shape[1]):
        zt, ut = z[:, t, None, :], u[:, t, None, :]  # (runs, 1, p), (runs, 1, m)
        e = zt - x @ H.T - ut @ D.T
        E0 += _t(e) @ e
        if has_score:
            cross += (dx @ _t(e @ SinvH))[..., 0]
            dx = dx @ FbarT + (FdKe @ _t(e)[:, None])[..., 0]
        x = x @ FbarT + zt @ KpT + ut @ drive_u
    return E0, cross


def _steady_steps_scalar(
    model: LinearModel, z: FloatArray, u: FloatArray, state: _Filter, gain: _Steady
) -> tuple[FloatArray, FloatArray]:
    """:func:`_steady_steps` for one state and one output: every product is elementwise."""
    h, d = float(model.H[0, 0]), model.D[0]
    kp = float(model.F[0, 0]) * gain.K[:, 0, 0]
    drive_u = model.B[0][None, :] - kp[:, None] * d[None, :]  # (runs, m)
    fbar = gain.Fbar[:, 0, 0]
    sinv_h = gain.Sinv[:, 0, 0] * h
    fdk = gain.FdK[:, :, 0, 0]  # (runs, k)
    x, dx = state.x[:, 0].copy(), state.dx[:, :, 0].copy()
    total = np.zeros(z.shape[0])
    cross = np.zeros(dx.shape)
    has_score = dx.shape[1] > 0
    zs = z[:, :, 0]
    known = (u @ d) if d.size else None  # (runs, N): D u
    pushed = np.einsum("rtm,rm->rt", u, drive_u) if d.size else None
    for t in range(zs.shape[1]):
        e = zs[:, t] - h * x
        if known is not None:
            e = e - known[:, t]
        total += e * e
        if has_score:
            cross += dx * (e * sinv_h)[:, None]
            dx = dx * fbar[:, None] + fdk * e[:, None]
        x = fbar * x + kp * zs[:, t]
        if pushed is not None:
            x = x + pushed[:, t]
    return total[:, None, None], cross


def _steady_filtered(
    model: LinearModel, z: FloatArray, u: FloatArray, state: _Filter, gain: _Steady
) -> tuple[FloatArray, FloatArray]:
    """The same sums from one pass of the fixed-gain innovation filter and one FFT per run."""
    runs, N, p = z.shape
    k = state.dx.shape[1]
    E0 = np.empty((runs, p, p))
    cross = np.zeros((runs, k))
    for r in range(runs):
        e = filtered_innovations(model, z[r : r + 1], gain.K[r], u[r : r + 1], state.x[r])[0]
        if k == 0:
            E0[r] = e.T @ e
            continue
        powers = decaying_powers(gain.Fbar[r], N)
        C = lagged_products(e, powers.shape[0])
        E0[r] = C[0]
        HtSinv = model.H.T @ gain.Sinv[r]
        a = e[: powers.shape[0]] @ HtSinv.T  # (J, n): H^T S^-1 e_t
        y = np.einsum("tmn,tm->n", powers, a)
        M = np.einsum("nq,jqp->jnp", HtSinv, C[1:])  # H^T S^-1 C_j, j = 1..J
        W = np.einsum("tmn,tmp->np", powers[: M.shape[0]], M)
        cross[r] = state.dx[r] @ y + np.einsum("knp,np->k", gain.FdK[r], W)
    return E0, cross


def decaying_powers(matrix: FloatArray, limit: int) -> FloatArray:
    """``matrix^0 .. matrix^(J-1)``, ``J`` the first power whose Frobenius norm falls below
    :data:`DECAY_TOLERANCE` (at most ``limit``), built by doubling."""
    n = matrix.shape[0]
    powers = np.eye(n)[None]
    top = matrix
    while powers.shape[0] < limit:
        block = powers @ top  # the next powers.shape[0] powers
        powers = np.concatenate([powers, block])
        norms = np.sqrt(np.einsum("tij,tij->t", block, block))
        below = np.flatnonzero(norms < DECAY_TOLERANCE)
        if below.size:
            return powers[: min(limit, powers.shape[0] - block.shape[0] + int(below[0]))]
        top = top @ top
    return powers[:limit]


def lagged_products(e: FloatArray, count: int) -> FloatArray:
    """``C_j = sum_t e[t + j] e[t]^T`` for ``j = 0 .. count`` (at most ``N - 1``), by FFT."""
    N = e.shape[0]
    lags = min(count, N - 1)
    size = scipy.fft.next_fast_len(N + lags + 1, real=True)
    spectrum = scipy.fft.rfft(e, size, axis=0)
    cross = scipy.fft.irfft(spectrum[:, :, None] * np.conj(spectrum[:, None, :]), size, axis=0)
    out = np.zeros((count + 1, e.shape[1], e.shape[1]))
    out[: lags + 1] = cross[: lags + 1]
    return out
