"""Simulation of the linear model with Gaussian noise (tests, docs, benchmarks)."""

from __future__ import annotations

from typing import Literal, overload

import numpy as np
from numpy.typing import ArrayLike

from ._arguments import as_initial_state, as_inputs
from ._linalg import FloatArray, SchurForm, psd_factor, right_multiply, spectral_radius
from ._model import LinearModel
from ._threads import blas_limited
from ._validation import as_covariance, check_count
from .exceptions import DimensionError, ModelError

__all__ = ["simulate"]


@overload
def simulate(
    model: LinearModel,
    Q: ArrayLike,
    R: ArrayLike,
    n_samples: int,
    *,
    inputs: ArrayLike | None = ...,
    x0: ArrayLike | None = ...,
    P0: ArrayLike | None = ...,
    n_runs: int | None = ...,
    rng: int | np.random.Generator | None = ...,
    return_states: Literal[False] = ...,
) -> FloatArray: ...


@overload
def simulate(
    model: LinearModel,
    Q: ArrayLike,
    R: ArrayLike,
    n_samples: int,
    *,
    inputs: ArrayLike | None = ...,
    x0: ArrayLike | None = ...,
    P0: ArrayLike | None = ...,
    n_runs: int | None = ...,
    rng: int | np.random.Generator | None = ...,
    return_states: Literal[True],
) -> tuple[FloatArray, FloatArray]: ...


@blas_limited  # tall, skinny products over the whole log
def simulate(
    model: LinearModel,
    Q: ArrayLike,
    R: ArrayLike,
    n_samples: int,
    *,
    inputs: ArrayLike | None = None,
    x0: ArrayLike | None = None,
    P0: ArrayLike | None = None,
    n_runs: int | None = None,
    rng: int | np.random.Generator | None = None,
    return_states: bool = False,
) -> FloatArray | tuple[FloatArray, FloatArray]:
    """Simulate measurements ``z[0..N-1]`` of ``model`` driven by Gaussian noise.

    ``x[0] ~ N(x0, P0)``, ``w[k] ~ N(0, Q)``, ``v[k] ~ N(0, R)``, independent.
    The state recursion runs as one linear filter over the whole log (no
    Python loop over samples) and is vectorised over runs.

    Parameters
    ----------
    model : LinearModel
    Q : (g, g) array_like
        Process-noise covariance (PSD, may be singular).
    R : (p, p) array_like
        Measurement-noise covariance (PSD).
    n_samples : int
        Number of samples ``N`` per run.
    inputs : (N, m) or (n_runs, N, m) array_like, optional
        Known inputs; zero when omitted.
    x0 : (n,) or (n_runs, n) array_like, optional
        Mean of the initial state (zeros by default).
    P0 : (n, n) array_like, optional
        Covariance of the initial state (zero by default: ``x[0] = x0``).
    n_runs : int, optional
        Number of independent runs; adds a leading axis to the output.
    rng : int or numpy.random.Generator, optional
        Seed or generator; the only source of randomness.
    return_states : bool, default False
        Also return the states ``x[0..N-1]``.

    Returns
    -------
    z : (N, p) or (n_runs, N, p) ndarray
    x : (N, n) or (n_runs, N, n) ndarray
        Only when ``return_states`` is true.

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, simulate
    >>> z = simulate(LinearModel([[0.9]], [[1.0]]), 0.5, 1.0, 401, x0=[20.0], n_runs=3, rng=1)
    >>> z.shape
    (3, 401, 1)
    """
    model.require_discrete("simulate")
    n_samples = check_count(n_samples, "n_samples")
    if model.n_steps is not None and n_samples > model.n_steps:
        raise DimensionError(
            f"n_samples = {n_samples} but the time-varying model has only {model.n_steps} steps."
        )
    if n_runs is not None:
        n_runs = check_count(n_runs, "n_runs", hint=" or None")
    Q_arr = as_covariance(Q, "Q", model.n_noise)
    R_arr = as_covariance(R, "R", model.n_outputs)
    generator = np.random.default_rng(rng)
    lead: tuple[int, ...] = () if n_runs is None else (int(n_runs),)
    n, p = model.n_states, model.n_outputs
    shape_z = np.zeros((*lead, int(n_samples), p))
    if inputs is None:
        u = np.zeros((*lead, int(n_samples), model.n_inputs))
    else:
        u = as_inputs(model, inputs, shape_z)
    mean0 = as_initial_state(model, x0, lead)
    start = np.broadcast_to(mean0, (*lead, n)).copy()
    if P0 is not None:
        P0_arr = as_covariance(P0, "P0", n)
        start = start + generator.standard_normal((*lead, n)) @ psd_factor(P0_arr).T
    w = right_multiply(
        generator.standard_normal((*lead, n_samples, model.n_noise)), psd_factor(Q_arr).T
    )
    v = right_multiply(generator.standard_normal((*lead, n_samples, p)), psd_factor(R_arr).T)
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is checked just below
        if model.is_time_varying:
            states, z = _simulate_time_varying(model, w, v, u, start)
        else:
            drive = right_multiply(w, model.G.T)
            if model.n_inputs:
                drive = drive + right_multiply(u, model.B.T)
            states = SchurForm(model.F).recursion(drive, start)
            z = right_multiply(states, model.H.T) + v
            if model.n_inputs:
                z = z + right_multiply(u, model.D.T)
    _check_finite_run(model, z, states)
    if return_states:
        return z, states
    return z


def _check_finite_run(model: LinearModel, z: FloatArray, states: FloatArray) -> None:
    """Refuse a simulation that grew past float64 (an unstable F run for too long)."""
    bad = ~(np.isfinite(z).all(axis=-1) & np.isfinite(states).all(axis=-1))
    if np.any(bad):
        first = int(np.argwhere(bad.reshape(-1, bad.shape[-1]))[:, 1].min())
        rho = spectral_radius(model.F) if not model.is_time_varying else float("nan")
        raise ModelError(
            f"the simulation overflowed float64 at sample {first} (spectral radius of F "
            f"{rho:.4g}): an unstable model grows without bound; simulate fewer samples "
            f"(at most {max(first - 1, 1)}) or a stable model."
        )


def _simulate_time_varying(
    model: LinearModel, w: FloatArray, v: FloatArray, u: FloatArray, start: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Step-by-step simulation of a time-varying model, vectorised over runs."""
    n_samples = w.shape[-2]
    states = np.empty((*w.shape[:-1], model.n_states))
    z = np.empty_like(v)
    x = start
    for k in range(n_samples):
        F, H, G, B, D = model.at(k)
        states[..., k, :] = x
        z[..., k, :] = x @ H.T + u[..., k, :] @ D.T + v[..., k, :]
        x = x @ F.T + w[..., k, :] @ G.T + u[..., k, :] @ B.T
    return states, z
