"""The peers a user would otherwise reach for, wrapped for side-by-side runs.

* statsmodels: an ``MLEModel`` with F, H (and G) fixed and Q, R free
  (Cholesky factors as parameters), fitted by its default optimiser.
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
            Lq, Lr = np.zeros((n, n)), np.zeros((p, p))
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
