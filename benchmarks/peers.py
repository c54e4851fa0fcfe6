"""The peers a user would otherwise reach for, wrapped for side-by-side runs.

* statsmodels: an ``MLEModel`` with F, H (and G) fixed and Q, R free
  (Cholesky factors as parameters), fitted by its default optimiser.
* statsmodels, structured: Q and R full (Cholesky), diagonal (log-variances), scalar
  or fixed, with a noise input G, stationary or known initialisation; and its
  log-likelihood at given Q, R (the cross-check of ours).
* pykalman: ``KalmanFilter.em`` on the transition and observation covariances.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np


def statsmodels_mle(
    z: np.ndarray, F: np.ndarray, H: np.ndarray, x0: np.ndarray, P0: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """MLE of full Q (G = I) and R for one log; returns (Q, R, seconds)."""
    import statsmodels.api as sm

    n, p = F.shape[0], H.shape[0]
    iq, ir = np.tril_indices(n), np.tril_indices(p)

    class NoiseMLE(sm.tsa.statespace.MLEModel):  # type: ignore[misc]
        def __init__(self, endog: np.ndarray) -> None:
            super().__init__(
                endog,
                k_states=n,
                k_posdef=n,
                initialization="known",
                initial_state=x0,
                initial_state_cov=P0,
            )
            self["design"], self["transition"], self["selection"] = H, F, np.eye(n)

        @property
        def start_params(self) -> np.ndarray:
            return np.concatenate([np.eye(n)[iq], np.eye(p)[ir]])

        def update(self, params: np.ndarray, **kwargs: Any) -> None:
            params = super().update(params, **kwargs)
            # the dtype follows params: statsmodels' score is a complex-step derivative
            dtype = np.result_type(params, np.float64)
            Lq, Lr = np.zeros((n, n), dtype=dtype), np.zeros((p, p), dtype=dtype)
            Lq[iq], Lr[ir] = params[: len(iq[0])], params[len(iq[0]) :]
            self["state_cov"], self["obs_cov"] = Lq @ Lq.T, Lr @ Lr.T

    t0 = time.perf_counter()
    model = NoiseMLE(z)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = model.fit(disp=False)
    seconds = time.perf_counter() - t0
    model.update(res.params)
    return np.array(model["state_cov"]), np.array(model["obs_cov"]), seconds


def pykalman_em(
    z: np.ndarray,
    F: np.ndarray,
    H: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    n_iter: int = 10,
) -> tuple[np.ndarray, np.ndarray, float]:
    """pykalman EM of Q and R from Q0 = R0 = I; returns (Q, R, seconds)."""
    from pykalman import KalmanFilter

    kf = KalmanFilter(
        transition_matrices=F,
        observation_matrices=H,
        transition_covariance=np.eye(F.shape[0]),
        observation_covariance=np.eye(H.shape[0]),
        initial_state_mean=x0,
        initial_state_covariance=P0,
        em_vars=["transition_covariance", "observation_covariance"],
    )
    t0 = time.perf_counter()
    kf = kf.em(z, n_iter=n_iter)
    seconds = time.perf_counter() - t0
    return np.array(kf.transition_covariance), np.array(kf.observation_covariance), seconds


def _factor_parameters(structure: Any, size: int) -> int:
    """How many unconstrained parameters a ``full``/``diagonal``/``scalar`` matrix takes."""
    if isinstance(structure, str):
        return {"full": size * (size + 1) // 2, "diagonal": size, "scalar": 1}[structure]
    return 0  # a fixed matrix


def _factor_matrix(structure: Any, size: int, params: np.ndarray) -> np.ndarray:
    """Covariance from unconstrained parameters: Cholesky entries, log-variances, or fixed."""
    if isinstance(structure, str):
        if structure == "full":
            # the dtype follows params: statsmodels' score is a complex-step derivative
            L = np.zeros((size, size), dtype=np.result_type(params, np.float64))
            L[np.tril_indices(size)] = params
            return L @ L.T
        if structure == "diagonal":
            return np.diag(np.exp(params))
        if structure == "scalar":
            return float(np.exp(params[0])) * np.eye(size)
        raise ValueError(f"unknown structure {structure!r}: 'full', 'diagonal', 'scalar'")
    return np.atleast_2d(np.asarray(structure, dtype=np.float64))


def _factor_parameters_of(structure: Any, matrix: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_factor_matrix` (the structure's parameters of a covariance)."""
    matrix = np.atleast_2d(np.asarray(matrix, dtype=np.float64))
    size = matrix.shape[0]
    if isinstance(structure, str):
        if structure == "full":
            return np.linalg.cholesky(matrix)[np.tril_indices(size)]
        if structure == "diagonal":
            return np.log(np.diag(matrix))
        if structure == "scalar":
            return np.array([np.log(np.trace(matrix) / size)])
    return np.zeros(0)


def statsmodels_noise_model(
    z: np.ndarray,
    F: np.ndarray,
    G: np.ndarray,
    H: np.ndarray,
    *,
    q_structure: Any = "full",
    r_structure: Any = "full",
    initialization: str = "stationary",
    x0: np.ndarray | None = None,
    P0: np.ndarray | None = None,
    start: tuple[np.ndarray, np.ndarray] | None = None,
) -> Any:
    """A statsmodels ``MLEModel`` with F, G (selection), H fixed and Q, R parametrised.

    ``q_structure``/``r_structure``: ``"full"`` (Cholesky entries), ``"diagonal"``
    (log-variances), ``"scalar"`` (one log-variance times the identity) or a fixed
    matrix. ``initialization``: ``"stationary"`` (statsmodels' own, zero mean) or
    ``"known"`` with ``x0``/``P0``. ``start``: ``(Q0, R0)``, default half the sample
    variance of ``z`` for both.
    """
    import statsmodels.api as sm

    F, G, H = (np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in (F, G, H))
    z = np.asarray(z, dtype=np.float64).reshape(len(z), -1)
    n, g, p = F.shape[0], G.shape[1], H.shape[0]
    kq, kr = _factor_parameters(q_structure, g), _factor_parameters(r_structure, p)
    if start is None:
        level = 0.5 * float(np.mean(np.var(z, axis=0)))
        start = (level * np.eye(g), 0.5 * np.diag(np.var(z, axis=0)))
    start_params = np.concatenate(
        [_factor_parameters_of(q_structure, start[0]), _factor_parameters_of(r_structure, start[1])]
    )
    if initialization == "known":
        init: dict[str, Any] = {
            "initialization": "known",
            "initial_state": np.zeros(n) if x0 is None else np.asarray(x0, dtype=np.float64),
            "initial_state_cov": np.asarray(P0, dtype=np.float64),
        }
    elif initialization == "stationary":
        init = {"initialization": "stationary"}
    else:
        raise ValueError(f"initialization {initialization!r}: 'stationary' or 'known'")

    class StructuredNoise(sm.tsa.statespace.MLEModel):  # type: ignore[misc]
        def __init__(self, endog: np.ndarray) -> None:
            super().__init__(endog, k_states=n, k_posdef=g, **init)
            self["design"], self["transition"], self["selection"] = H, F, G
            self.k_q = kq

        @property
        def param_names(self) -> list[str]:
            return [f"q{i}" for i in range(kq)] + [f"r{i}" for i in range(kr)]

        @property
        def start_params(self) -> np.ndarray:
            return start_params

        def update(self, params: np.ndarray, **kwargs: Any) -> None:
            params = super().update(params, **kwargs)
            self["state_cov"] = _factor_matrix(q_structure, g, params[:kq])
            self["obs_cov"] = _factor_matrix(r_structure, p, params[kq:])

    model = StructuredNoise(z)
    model.q_structure, model.r_structure = q_structure, r_structure
    return model


def statsmodels_structured_mle(
    z: np.ndarray,
    F: np.ndarray,
    G: np.ndarray,
    H: np.ndarray,
    *,
    q_structure: Any = "full",
    r_structure: Any = "full",
    initialization: str = "stationary",
    x0: np.ndarray | None = None,
    P0: np.ndarray | None = None,
    start: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, Any]:
    """statsmodels' MLE of structured Q, R for one log, by its default ``fit(disp=False)``.

    Returns ``Q``, ``R``, ``log_likelihood`` (``res.llf``), ``seconds`` (model
    construction and fit), ``converged`` (``res.mle_retvals['converged']``) and
    ``n_iterations``.
    """
    t0 = time.perf_counter()
    model = statsmodels_noise_model(
        z,
        F,
        G,
        H,
        q_structure=q_structure,
        r_structure=r_structure,
        initialization=initialization,
        x0=x0,
        P0=P0,
        start=start,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = model.fit(disp=False)
    seconds = time.perf_counter() - t0
    kq = model.k_q
    g, p = model.ssm.k_posdef, model.k_endog
    retvals = getattr(res, "mle_retvals", None) or {}
    return {
        "Q": _factor_matrix(q_structure, g, np.asarray(res.params)[:kq]),
        "R": _factor_matrix(r_structure, p, np.asarray(res.params)[kq:]),
        "log_likelihood": float(res.llf),
        "seconds": seconds,
        "converged": bool(retvals.get("converged", False)),
        "n_iterations": retvals.get("iterations"),
    }


def statsmodels_loglike(
    z: np.ndarray,
    F: np.ndarray,
    G: np.ndarray,
    H: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    *,
    initialization: str = "stationary",
    x0: np.ndarray | None = None,
    P0: np.ndarray | None = None,
) -> float:
    """statsmodels' exact Gaussian log-likelihood (``model.loglike``) of ``z`` at Q, R."""
    model = statsmodels_noise_model(
        z,
        F,
        G,
        H,
        q_structure=np.atleast_2d(Q),
        r_structure=np.atleast_2d(R),
        initialization=initialization,
        x0=x0,
        P0=P0,
        start=(np.atleast_2d(Q), np.atleast_2d(R)),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(model.loglike(np.zeros(0)))


def statsmodels_polished_mle(
    z: np.ndarray,
    F: np.ndarray,
    G: np.ndarray,
    H: np.ndarray,
    *,
    start: tuple[np.ndarray, np.ndarray],
    q_structure: Any = "full",
    r_structure: Any = "full",
    initialization: str = "stationary",
    x0: np.ndarray | None = None,
    P0: np.ndarray | None = None,
    max_evaluations: int = 20_000,
) -> dict[str, Any]:
    """statsmodels' log-likelihood maximised tightly by Nelder-Mead from ``start``.

    A derivative-free reference optimum (``xatol=1e-9``, ``fatol=1e-12``, adaptive
    simplex): started at statsmodels' own ``fit`` result it removes the stopping
    error of its default optimiser, without using anything of this package.
    Returns the keys of :func:`statsmodels_structured_mle` (``n_iterations``:
    log-likelihood evaluations).
    """
    import scipy.optimize

    model = statsmodels_noise_model(
        z,
        F,
        G,
        H,
        q_structure=q_structure,
        r_structure=r_structure,
        initialization=initialization,
        x0=x0,
        P0=P0,
        start=start,
    )
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = scipy.optimize.minimize(
            lambda x: -model.loglike(x),
            model.start_params,
            method="Nelder-Mead",
            options={
                "xatol": 1e-9,
                "fatol": 1e-12,
                "maxiter": max_evaluations,
                "maxfev": max_evaluations,
                "adaptive": True,
            },
        )
    seconds = time.perf_counter() - t0
    kq, g, p = model.k_q, model.ssm.k_posdef, model.k_endog
    return {
        "Q": _factor_matrix(q_structure, g, res.x[:kq]),
        "R": _factor_matrix(r_structure, p, res.x[kq:]),
        "log_likelihood": float(-res.fun),
        "seconds": seconds,
        "converged": bool(res.success),
        "n_iterations": int(res.nfev),
    }
