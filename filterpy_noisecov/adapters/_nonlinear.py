"""filterpy's nonlinear filters as seen by the tuner: recognise, copy, run passes, write back.

``UnscentedKalmanFilter`` (sizes in ``_dim_x``/``_dim_z``; ``fx(x, dt)`` and
``hx(x)`` per sigma point; ``points_fn`` with weights ``Wm``, ``Wc``) and
``ExtendedKalmanFilter`` (``F`` and ``predict()``; ``update(z, HJacobian, Hx)``
takes the measurement functions per call), and duck-typed objects with their
attributes. Every plain pass runs the filter's **own** ``predict``/``update`` on a
deep copy, so custom sigma points, residual or mean functions and subclasses that
override ``predict`` behave exactly as in the caller's loop; the caller's filter
is never touched. The vectorised passes live in
:mod:`filterpy_noisecov.adapters._nonlinear_batch`.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from .._linalg import FloatArray
from .._nonlinear_pass import Linearisation, ObservedSteps, PassOutput, log_likelihood
from .._validation import as_float_array
from ..exceptions import DimensionError, ModelError
from ._nonlinear_batch import BatchEKF, BatchUKF

__all__ = ["NonlinearFilter", "is_nonlinear_filter", "read_nonlinear_filter", "tuned_copy"]

Kind = Literal["ukf", "ekf"]


def is_nonlinear_filter(kf: Any, options: dict[str, Any]) -> bool:
    """A UKF (``fx``, ``hx``, ``points_fn``) or an EKF (``predict_x``, or tuned with
    ``HJacobian``/``Hx``): the filters :func:`tune` hands to the nonlinear tuner."""
    ukf = all(hasattr(kf, a) for a in ("fx", "hx", "points_fn"))
    return ukf or hasattr(kf, "predict_x") or "HJacobian" in options or "Hx" in options


def _kind(kf: Any) -> Kind:
    return "ukf" if all(hasattr(kf, a) for a in ("fx", "hx", "points_fn")) else "ekf"


def _size(kf: Any, name: str) -> int:
    value = getattr(kf, name, getattr(kf, f"_{name}", None))
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise DimensionError(
            f"the filter's {name} (or _{name}) is {value!r}; expected a positive integer (a "
            "filterpy UnscentedKalmanFilter or ExtendedKalmanFilter sets it on construction)."
        )
    return int(value)


def _square(kf: Any, name: str, size: int, *, symmetric: bool = True) -> FloatArray:
    value = getattr(kf, name, None)
    if value is None:
        raise DimensionError(
            f"the filter has no attribute {name}; expected a ({size}, {size}) array."
        )
    arr = as_float_array(value, f"kf.{name}")
    if arr.shape != (size, size):
        fix = (
            f"set kf.{name} = np.eye({size}) * {float(arr):g}"
            if arr.ndim == 0
            else f"give a ({size}, {size}) array"
        )
        raise DimensionError(
            f"kf.{name} has shape {arr.shape} but should be ({size}, {size}): {fix}."
        )
    if not np.all(np.isfinite(arr)):
        raise DimensionError(
            f"kf.{name} contains NaN or infinite values; all entries must be finite."
        )
    return np.asarray(0.5 * (arr + arr.T)) if symmetric else np.array(arr)


@dataclass(frozen=True, eq=False)
class NonlinearFilter:
    """What the tuner reads from a UKF or EKF, and how it runs passes with it.

    Attributes
    ----------
    kind : {"ukf", "ekf"}
    filter : object
        The caller's filter (only ever deep-copied).
    n, p : int
        ``dim_x``, ``dim_z``.
    Q, R : ndarray
        The filter's current noise covariances (the guess).
    HJacobian, Hx : callable or None
        The EKF's measurement Jacobian and function.
    batch : BatchUKF or BatchEKF or None
        The vectorised pass (``vectorized=True``).
    """

    kind: Kind
    filter: Any
    n: int
    p: int
    Q: FloatArray
    R: FloatArray
    HJacobian: Callable[..., Any] | None
    Hx: Callable[..., Any] | None
    batch: BatchUKF | BatchEKF | None

    @property
    def name(self) -> str:
        """``"UnscentedKalmanFilter"`` or ``"ExtendedKalmanFilter"`` (for messages)."""
        return "UnscentedKalmanFilter" if self.kind == "ukf" else "ExtendedKalmanFilter"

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
        """One pass for each of the ``m`` parameter sets ``Q[i]``, ``R[i]`` over its log
        ``z[i]`` from ``x0[i]``, ``P0[i]`` (see :meth:`BatchUKF.run`): vectorised when set
        up so, else one plain pass of a deep copy of the filter per set."""
        if isinstance(self.batch, BatchEKF):
            return self.batch.run(
                z, steps, x0, P0, Q, R, u=u, predict_first=predict_first, linearise=linearise
            )
        if isinstance(self.batch, BatchUKF):
            return self.batch.run(
                z, steps, x0, P0, Q, R, predict_first=predict_first, linearise=linearise
            )
        outs = [
            self._plain(z[i], steps, x0[i], P0[i], Q[i], R[i], u, predict_first, linearise)
            for i in range(Q.shape[0])
        ]
        e = np.concatenate([o.innovations for o in outs])
        S = np.concatenate([o.covariances for o in outs])
        states = np.concatenate([o.states for o in outs])
        lin = None
        if linearise:
            parts = [o.linearisation for o in outs if o.linearisation is not None]
            lin = Linearisation(
                np.stack([a.F for a in parts]),
                np.stack([a.H for a in parts]),
                np.stack([a.gains for a in parts]),
            )
        return PassOutput(log_likelihood(e, S, steps), e, S, states, lin)

    def _fresh(self, x0: FloatArray, P0: FloatArray, Q: FloatArray, R: FloatArray) -> Any:
        f = copy.deepcopy(self.filter)
        f.x = x0.reshape(np.shape(self.filter.x)).astype(np.float64, copy=True)
        f.P = np.array(P0, dtype=np.float64)
        f.Q = np.array(Q, dtype=np.float64)
        f.R = np.array(R, dtype=np.float64)
        return f

    def _predict(self, f: Any, u: FloatArray | None, k: int) -> None:
        if self.kind == "ekf" and u is not None and k >= 0:
            f.predict(u=u[k].reshape(-1, 1) if np.ndim(f.x) == 2 else u[k])
        else:
            f.predict()

    def _plain(
        self,
        z: FloatArray,
        steps: ObservedSteps,
        x0: FloatArray,
        P0: FloatArray,
        Q: FloatArray,
        R: FloatArray,
        u: FloatArray | None,
        predict_first: bool,
        linearise: bool,
    ) -> PassOutput:
        f = self._fresh(x0, P0, Q, R)
        if predict_first:
            self._predict(f, u, -1)
        elif self.kind == "ukf":  # update() uses the prior's sigma points, which predict() makes
            f.sigmas_f = np.asarray(f.points_fn.sigma_points(f.x, f.P), dtype=np.float64)
        N, p, n = z.shape[0], self.p, self.n
        e = np.full((N, p), np.nan)
        S_all = np.full((N, p, p), np.nan)
        states = np.empty((N, n))
        lin = Linearisation(np.zeros((N, n, n)), np.zeros((N, p, n)), np.zeros((N, n, p)))
        update = self._ukf_update if self.kind == "ukf" else self._ekf_update
        for k in range(N):
            o = steps.index[k]
            P_prior = np.array(f.P, dtype=np.float64)
            if o.size:
                y, S, K, H = update(f, z[k], o, R)
                e[k, o] = y
                S_all[k, o[:, None], o[None, :]] = S
                if linearise:
                    lin.gains[k][:, o] = K
                    lin.H[k, o] = H if H is not None else np.linalg.solve(P_prior, K @ S).T
            elif self.kind == "ukf":
                f.update(None)
            else:
                f.update(None, None, None)
            states[k] = np.asarray(f.x, dtype=np.float64).reshape(-1)
            if k == N - 1:
                break
            if linearise:
                lin.F[k] = self._transition(f)
            self._predict(f, u, k)
        if linearise and N > 1:
            lin.F[-1] = lin.F[-2]
        loglik = log_likelihood(e[None], S_all[None], steps)
        return PassOutput(loglik, e[None], S_all[None], states[None], lin if linearise else None)

    def _ukf_update(
        self, f: Any, zk: FloatArray, o: np.ndarray, R: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, None]:
        if o.size == self.p:
            f.update(zk.copy())
        else:
            hx = f.hx
            f.update(zk[o], R=R[np.ix_(o, o)], hx=lambda s: np.asarray(hx(s)).reshape(-1)[o])
        y = np.asarray(f.y, dtype=np.float64).reshape(-1)
        return y, np.asarray(f.S, dtype=np.float64), np.asarray(f.K, dtype=np.float64), None

    def _ekf_update(
        self, f: Any, zk: FloatArray, o: np.ndarray, R: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        HJ, Hx = self.HJacobian, self.Hx
        if HJ is None or Hx is None:  # read_nonlinear_filter asks for them
            raise ModelError("an ExtendedKalmanFilter pass needs HJacobian and Hx.")
        n, p = self.n, self.p
        shape = (-1, 1) if np.ndim(f.x) == 2 else (-1,)  # z shaped like the filter's x

        def jacobian(x: Any) -> FloatArray:
            return np.asarray(np.asarray(HJ(x), dtype=np.float64).reshape(p, n)[o])

        def measure(x: Any) -> FloatArray:
            return np.asarray(np.asarray(Hx(x), dtype=np.float64).reshape(-1)[o].reshape(shape))

        H = jacobian(f.x)
        if o.size == p:
            f.update(zk.reshape(shape), jacobian, measure)
        else:
            f.update(zk[o].reshape(shape), jacobian, measure, R=R[np.ix_(o, o)])
        y = np.asarray(f.y, dtype=np.float64).reshape(-1)
        return y, np.asarray(f.S, dtype=np.float64), np.asarray(f.K, dtype=np.float64), H

    def _transition(self, f: Any) -> FloatArray:
        """``F_k`` around the filtered state (UKF: statistical linearisation over its sigma
        points; EKF: the filter's ``F``)."""
        if self.kind == "ekf":
            return np.asarray(f.F, dtype=np.float64).reshape(self.n, self.n)
        x = np.asarray(f.x, dtype=np.float64).reshape(-1)
        P = np.asarray(f.P, dtype=np.float64)
        sigmas = np.asarray(f.points_fn.sigma_points(x, P), dtype=np.float64)
        moved = np.array([np.asarray(f.fx(s, f._dt), dtype=np.float64) for s in sigmas])
        Wm, Wc = np.asarray(f.Wm), np.asarray(f.Wc)
        cross = np.einsum("s,si,sj->ij", Wc, moved - Wm @ moved, sigmas - x)
        return np.asarray(np.linalg.solve(P, cross.T).T)


def _stock(kf: Any, name: str) -> bool:
    """True when ``kf``'s method ``name`` is filterpy's own (not overridden by a subclass)."""
    return getattr(type(kf), name, None) is getattr(ExtendedKalmanFilter, name)


def _batch(kf: Any, kind: Kind, n: int, HJacobian: Any, Hx: Any) -> BatchUKF | BatchEKF:
    """The vectorised pass of a filter whose functions accept batches, or a ModelError."""
    if kind == "ukf":
        points = kf.points_fn
        missing = [a for a in ("alpha", "kappa", "Wm", "Wc") if not hasattr(points, a)]
        if missing or type(points).__name__ != "MerweScaledSigmaPoints":
            raise ModelError(
                f"vectorized=True needs MerweScaledSigmaPoints, but the filter's points_fn is "
                f"{type(points).__name__}; tune with vectorized=False (the filter's own passes)."
            )
        custom = [
            name
            for name, value, default in (
                ("x_mean_fn", kf.x_mean, None),
                ("z_mean_fn", kf.z_mean, None),
                ("residual_x", kf.residual_x, np.subtract),
                ("residual_z", kf.residual_z, np.subtract),
                ("state_add", kf.state_add, np.add),
            )
            if value is not default
        ]
        if custom:
            raise ModelError(
                f"vectorized=True uses filterpy's plain means and residuals, but the filter sets "
                f"{', '.join(custom)}; tune with vectorized=False (the filter's own passes)."
            )
        return BatchUKF(
            kf.fx,
            kf.hx,
            float(kf._dt),
            np.asarray(kf.Wm, dtype=np.float64),
            np.asarray(kf.Wc, dtype=np.float64),
            float(points.alpha) ** 2 * (n + float(points.kappa)),
        )
    overridden = [name for name in ("predict", "predict_x") if not _stock(kf, name)]
    if overridden:
        raise ModelError(
            f"vectorized=True runs the EKF's linear predict x = F x + B u, but the filter's "
            f"class {type(kf).__name__} overrides {', '.join(overridden)}; tune with "
            "vectorized=False (the filter's own passes)."
        )
    F = _square(kf, "F", n, symmetric=False)
    B = getattr(kf, "B", None)
    B_arr = None if B is None or np.ndim(B) == 0 else np.asarray(B, dtype=np.float64)
    return BatchEKF(F, HJacobian, Hx, B_arr)


def read_nonlinear_filter(
    kf: Any,
    *,
    HJacobian: Callable[..., Any] | None,
    Hx: Callable[..., Any] | None,
    vectorized: bool,
) -> NonlinearFilter:
    """Check a UKF or EKF and say how to run it (see :class:`NonlinearFilter`)."""
    kind = _kind(kf)
    n, p = _size(kf, "dim_x"), _size(kf, "dim_z")
    if not isinstance(vectorized, bool):
        raise ModelError(f"vectorized must be True or False, got {vectorized!r}.")
    if kind == "ukf":
        if HJacobian is not None or Hx is not None:
            raise ModelError(
                "HJacobian and Hx are for an ExtendedKalmanFilter; an UnscentedKalmanFilter "
                "uses its own hx (and fx): drop them."
            )
        if not callable(kf.fx) or not callable(kf.hx):
            raise ModelError("the UnscentedKalmanFilter's fx and hx must be callables.")
    else:
        for name, fn in (("HJacobian", HJacobian), ("Hx", Hx)):
            if not callable(fn):
                raise ModelError(
                    f"tuning an ExtendedKalmanFilter needs {name}=<callable>, the function you "
                    f"pass to ekf.update(z, HJacobian, Hx); got {fn!r}."
                )
        for name in ("F", "predict", "update"):
            if not hasattr(kf, name):
                raise ModelError(
                    f"the filter has no {name}; expected a filterpy ExtendedKalmanFilter (or an "
                    "object with its F, x, P, Q, R, predict and update)."
                )
        alpha = getattr(kf, "alpha", 1.0)
        if np.ndim(alpha) == 0 and float(alpha) != 1.0:
            raise ModelError(f"kf.alpha = {alpha} (fading memory) changes the model; set it to 1.")
    Q, R = _square(kf, "Q", n), _square(kf, "R", p)
    batch = _batch(kf, kind, n, HJacobian, Hx) if vectorized else None
    return NonlinearFilter(kind, kf, n, p, Q, R, HJacobian, Hx, batch)


def tuned_copy(nl: NonlinearFilter, Q: FloatArray, R: FloatArray) -> Any:
    """A deep copy of the caller's filter with the tuned ``Q`` and ``R`` (2-D float,
    symmetric); its state ``x``, ``P`` are left as they were."""
    out = copy.deepcopy(nl.filter)
    out.Q = np.array(0.5 * (Q + Q.T), dtype=np.float64)
    out.R = np.array(0.5 * (R + R.T), dtype=np.float64)
    return out
