"""Vectorised UKF and EKF passes: many ``(Q, R)`` at once, the user's functions called on batches.

The opt-in fast path of nonlinear tuning (``vectorized=True``). The filter runs
for ``m`` parameter sets side by side; at each step the user's functions are
called **once** with every state of the batch stacked, so they must accept an
``(M, n)`` array of states:

* UKF: ``fx(X, dt, **fx_args) -> (M, n)`` and ``hx(X, **hx_args) -> (M, p)``,
  ``M = m (2n + 1)`` (every sigma point of every parameter set);
* EKF: ``Hx(X) -> (M, p)``, ``HJacobian(X) -> (M, p, n)`` with ``M = m``, and the
  filter's own linear predict ``x = F x + B u``.

The arithmetic is filterpy's (``MerweScaledSigmaPoints`` sigma points from the
Cholesky factor of ``(lambda + n) P``, weights ``Wm``, ``Wc``, the unscented
transform, ``P - K S K^T`` for the UKF and the Joseph form for the EKF), so a pass
equals filterpy's own filter to round-off. There is no loop over sigma points or
parameter sets; the loop over time steps is inherent to a filter.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._linalg import FloatArray
from .._nonlinear_pass import Linearisation, ObservedSteps, PassOutput, log_likelihood
from ..exceptions import DimensionError

__all__ = ["BatchEKF", "BatchUKF"]

try:  # numpy's own gufuncs without np.linalg's per-call checks (a few us on tiny matrices)
    from numpy.linalg import _umath_linalg as _gufuncs

    _CHOLESKY: Any = _gufuncs.cholesky_lo
    _SOLVE: Any = _gufuncs.solve
except (ImportError, AttributeError):  # pragma: no cover - another numpy layout
    _CHOLESKY = _SOLVE = None


def _cholesky(A: FloatArray) -> FloatArray:
    """Lower Cholesky factors of a stack; LinAlgError if one is not positive definite."""
    if _CHOLESKY is None:  # pragma: no cover
        return np.asarray(np.linalg.cholesky(A))
    L = _CHOLESKY(A, signature="d->d")  # NaN where not positive definite
    if not np.isfinite(L[..., -1, -1]).all():
        raise np.linalg.LinAlgError("not positive definite")
    return np.asarray(L)


def _solve(S: FloatArray, B: FloatArray) -> FloatArray:
    """``S^-1 B`` for stacks ``(m, q, q)``, ``(m, q, c)`` (a division when ``q = 1``)."""
    if S.shape[-1] == 1:
        return np.asarray(B / S)
    if _SOLVE is None:  # pragma: no cover
        return np.asarray(np.linalg.solve(S, B))
    return np.asarray(_SOLVE(S, B, signature="dd->d"))


def _checked(value: Any, shape: tuple[int, ...], name: str, call: str) -> FloatArray:
    """A batch function's result as float, or a DimensionError naming the function."""
    if type(value) is np.ndarray and value.shape == shape and value.dtype == np.float64:
        return value  # the common case, without a copy or a conversion
    out = np.asarray(value, dtype=np.float64)
    if out.shape != shape:
        if out.ndim and out.shape[0] == shape[0] and out.size == int(np.prod(shape)):
            return out.reshape(shape)  # e.g. (M,) for (M, 1): the batch axis leads
        raise DimensionError(
            f"with vectorized=True, {name} is called on a batch ({call}) and must return shape "
            f"{shape}, but it returned shape {out.shape}; write it for a stack of states "
            "(index the last axis, e.g. X[..., 0]) or tune with vectorized=False."
        )
    return out


@dataclass(frozen=True, eq=False)
class BatchUKF:
    """filterpy's UKF with Merwe sigma points, run for a batch of ``(Q, R)``."""

    fx: Callable[..., Any]
    hx: Callable[..., Any]
    dt: float
    Wm: FloatArray
    Wc: FloatArray
    lambda_plus_n: float
    fx_args: dict[str, Any] = field(default_factory=dict)
    hx_args: dict[str, Any] = field(default_factory=dict)

    def _sigmas(self, x: FloatArray, P: FloatArray, out: FloatArray) -> FloatArray:
        """``(m, 2n + 1, n)`` sigma points ``x``, ``x + U_k``, ``x - U_k`` (``U^T U = c P``)
        written into ``out``."""
        n = x.shape[1]
        U = np.swapaxes(_cholesky(self.lambda_plus_n * P), 1, 2)
        out[:, 0] = x
        np.add(x[:, None, :], U, out=out[:, 1 : n + 1])
        np.subtract(x[:, None, :], U, out=out[:, n + 1 :])
        return out

    def _safe_sigmas(
        self, x: FloatArray, P: FloatArray, out: FloatArray, broken: np.ndarray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Sigma points where some ``P`` is not positive definite: those sets are marked
        broken (their likelihood is ``-inf``) and carried on with ``x = 0``, ``P = I``."""
        try:
            return self._sigmas(x, P, out), x, P
        except np.linalg.LinAlgError:
            pass
        bad = ~np.all(np.isfinite(P), axis=(1, 2)) | ~np.all(np.isfinite(x), axis=1)
        good = ~bad
        if np.any(good):
            bad[good] = np.linalg.eigvalsh(P[good])[:, 0] <= 0
        broken |= bad
        P = np.where(bad[:, None, None], np.eye(P.shape[1]), P)
        x = np.where(bad[:, None], 0.0, x)
        return self._sigmas(x, P, out), x, P

    def run(
        self,
        z: FloatArray,
        steps: ObservedSteps,
        x0: FloatArray,
        P0: FloatArray,
        Q: FloatArray,
        R: FloatArray,
        *,
        predict_first: bool = False,
        linearise: bool = False,
    ) -> PassOutput:
        """One pass for ``m`` parameter sets, each over its own log.

        ``z`` ``(m, N, p)`` (the same missing entries in every log), ``x0`` ``(m, n)``,
        ``P0`` ``(m, n, n)``, ``Q`` ``(m, n, n)``, ``R`` ``(m, p, p)``. ``x0``, ``P0`` are
        the prior of ``z[:, 0]``, or (``predict_first``) the state one predict before it.
        """
        m, N, p = z.shape
        n = x0.shape[1]
        record = _PassRecord.empty(m, N, n, p, linearise)
        x, P = np.array(x0, dtype=np.float64), np.array(P0, dtype=np.float64)
        X = np.empty((m, 2 * n + 1, n))
        with np.errstate(all="ignore"):
            for k in range(-1 if predict_first else 0, N):
                if k >= 0:
                    X, x, P = self._safe_sigmas(x, P, X, record.broken)
                    if steps.index[k].size:
                        x, P = self._update(z[:, k], steps.index[k], X, x, P, R, record, k)
                    record.states[:, k] = x
                    if k == N - 1:
                        break
                X, x, P = self._safe_sigmas(x, P, X, record.broken)
                x, P = self._predict(X, x, P, Q, record.lin if k >= 0 else None, k)
        return record.output(steps)

    def _update(
        self,
        zk: FloatArray,
        o: np.ndarray,
        X: FloatArray,
        x: FloatArray,
        P: FloatArray,
        R: FloatArray,
        record: _PassRecord,
        k: int,
    ) -> tuple[FloatArray, FloatArray]:
        """The unscented update with the observed outputs ``o`` of step ``k``."""
        m, n_sig, n = X.shape
        p = zk.shape[1]
        call = f"an ({m * n_sig}, {n}) array of sigma points"
        Z = _checked(self.hx(X.reshape(m * n_sig, n), **self.hx_args), (m * n_sig, p), "hx", call)
        Z = Z.reshape(m, n_sig, p)
        full = o.size == p
        if not full:
            Z = Z[:, :, o]
        zp = Z.swapaxes(1, 2) @ self.Wm
        dZ = Z - zp[:, None, :]
        dZw = dZ * self.Wc[None, :, None]
        S = dZw.swapaxes(1, 2) @ dZ + (R if full else R[:, o[:, None], o[None, :]])
        Pxz = (X - x[:, None, :]).swapaxes(1, 2) @ dZw
        Pzx = Pxz.swapaxes(1, 2)
        K = _solve(S, Pzx).swapaxes(1, 2)
        y = (zk if full else zk[:, o]) - zp
        if record.lin is not None:
            record.lin.update(k, o, Pxz, P, K)
        record.innovation(k, o, y, S)
        return x + (K @ y[:, :, None])[:, :, 0], P - K @ Pzx  # K S K^T, as K S = P_xz

    def _predict(
        self,
        X: FloatArray,
        x: FloatArray,
        P: FloatArray,
        Q: FloatArray,
        lin: _LinearisationLog | None,
        k: int,
    ) -> tuple[FloatArray, FloatArray]:
        """The unscented predict through ``fx`` from the sigma points ``X`` of ``x``, ``P``."""
        m, n_sig, n = X.shape
        call = f"an ({m * n_sig}, {n}) array of sigma points and dt"
        Xf = _checked(
            self.fx(X.reshape(m * n_sig, n), self.dt, **self.fx_args), (m * n_sig, n), "fx", call
        ).reshape(m, n_sig, n)
        x_new = Xf.swapaxes(1, 2) @ self.Wm
        dXf = Xf - x_new[:, None, :]
        dXw = (dXf * self.Wc[None, :, None]).swapaxes(1, 2)
        if lin is not None:
            lin.predict(k, dXw @ (X - x[:, None, :]), P)
        return x_new, dXw @ dXf + Q


@dataclass(frozen=True, eq=False)
class BatchEKF:
    """filterpy's EKF (linear predict with ``F``, ``B``; nonlinear update), batched."""

    F: FloatArray
    HJacobian: Callable[..., Any]
    Hx: Callable[..., Any]
    B: FloatArray | None = None

    def run(
        self,
        z: FloatArray,
        steps: ObservedSteps,
        x0: FloatArray,
        P0: FloatArray,
        Q: FloatArray,
        R: FloatArray,
        *,
        u: FloatArray | None = None,
        predict_first: bool = False,
        linearise: bool = False,
    ) -> PassOutput:
        """One pass, as :meth:`BatchUKF.run` (``u``: ``(N, dim_u)`` controls for ``B``)."""
        m, N, p = z.shape
        n = x0.shape[1]
        F = self.F
        x, P = np.array(x0, dtype=np.float64), np.array(P0, dtype=np.float64)
        record = _PassRecord.empty(m, N, n, p, linearise)
        drive = None if u is None or self.B is None else u @ self.B.T
        with np.errstate(all="ignore"):
            for k in range(-1 if predict_first else 0, N):
                if k >= 0:
                    if steps.index[k].size:
                        x, P = self._update(z[:, k], steps.index[k], x, P, R, record, k)
                    record.states[:, k] = x
                    if record.lin is not None:
                        record.lin.F[:, k] = F
                    if k == N - 1:
                        break
                x = x @ F.T if drive is None or k < 0 else x @ F.T + drive[k]
                P = F @ P @ F.T + Q
        return record.output(steps)

    def _update(
        self,
        zk: FloatArray,
        o: np.ndarray,
        x: FloatArray,
        P: FloatArray,
        R: FloatArray,
        record: _PassRecord,
        k: int,
    ) -> tuple[FloatArray, FloatArray]:
        """The EKF update (Joseph form) with the observed outputs ``o`` of step ``k``."""
        m, n = x.shape
        p = zk.shape[1]
        call = f"an ({m}, {n}) array of states"
        H = _checked(self.HJacobian(x), (m, p, n), "HJacobian", call)
        hz = _checked(self.Hx(x), (m, p), "Hx", call)
        full = o.size == p
        if not full:
            H, hz = H[:, o], hz[:, o]
        R_o = R if full else R[:, o[:, None], o[None, :]]
        PHt = P @ H.swapaxes(1, 2)
        S = H @ PHt + R_o
        K = _solve(S, PHt.swapaxes(1, 2)).swapaxes(1, 2)
        y = (zk if full else zk[:, o]) - hz
        if record.lin is not None:
            record.lin.H[:, k, o] = H
            record.lin.gains[:, k, :, o] = K.transpose(2, 0, 1)  # advanced indices lead
        record.innovation(k, o, y, S)
        IKH = np.eye(n) - K @ H
        P = IKH @ P @ IKH.swapaxes(1, 2) + K @ R_o @ K.swapaxes(1, 2)
        return x + (K @ y[:, :, None])[:, :, 0], P


@dataclass(eq=False)
class _PassRecord:
    """What a batched pass keeps: innovations, their covariances, the updated states, the
    sets that broke down (likelihood ``-inf``) and, on request, the linearisation."""

    e: FloatArray
    S: FloatArray
    states: FloatArray
    broken: np.ndarray
    lin: _LinearisationLog | None

    @classmethod
    def empty(cls, m: int, N: int, n: int, p: int, linearise: bool) -> _PassRecord:
        return cls(
            np.full((m, N, p), np.nan),
            np.full((m, N, p, p), np.nan),
            np.empty((m, N, n)),
            np.zeros(m, dtype=bool),
            _LinearisationLog(m, N, n, p) if linearise else None,
        )

    def innovation(self, k: int, o: np.ndarray, y: FloatArray, S: FloatArray) -> None:
        """Step ``k``'s innovation of the observed outputs ``o`` and its covariance."""
        if o.size == self.e.shape[2]:
            self.e[:, k] = y
            self.S[:, k] = S
        else:
            self.e[:, k, o] = y
            self.S[:, k, o[:, None], o[None, :]] = S

    def output(self, steps: ObservedSteps) -> PassOutput:
        loglik = log_likelihood(self.e, self.S, steps)
        loglik[self.broken] = -np.inf
        lin = None if self.lin is None else self.lin.result()
        return PassOutput(loglik, self.e, self.S, self.states, lin)


class _LinearisationLog:
    """Collects :class:`Linearisation` along the pass of every parameter set."""

    def __init__(self, m: int, N: int, n: int, p: int) -> None:
        self.F = np.zeros((m, N, n, n))
        self.H = np.zeros((m, N, p, n))
        self.gains = np.zeros((m, N, n, p))

    def update(self, k: int, o: np.ndarray, Pxz: FloatArray, P: FloatArray, K: FloatArray) -> None:
        """``H_k = P_xz^T P^-1`` (statistical linearisation of ``hx`` at the prior)."""
        H = np.linalg.solve(P, Pxz).swapaxes(1, 2)  # (m, p_o, n)
        if o.size == self.H.shape[2]:
            self.H[:, k] = H
            self.gains[:, k] = K
        else:
            self.H[:, k, o] = H
            self.gains[:, k, :, o] = K.transpose(2, 0, 1)  # advanced indices lead

    def predict(self, k: int, cross: FloatArray, P_post: FloatArray) -> None:
        """``F_k = P_{f x} P_post^-1`` (statistical linearisation of ``fx``)."""
        self.F[:, k] = np.linalg.solve(P_post, cross.swapaxes(1, 2)).swapaxes(1, 2)

    def result(self) -> Linearisation:
        """The collected record (the last step's ``F`` is that of the step before)."""
        if self.F.shape[1] > 1:
            self.F[:, -1] = self.F[:, -2]
        return Linearisation(self.F, self.H, self.gains)
