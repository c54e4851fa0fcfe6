"""Hypothesis strategies for random, well-posed noise-covariance problems.

Hypothesis draws only sizes, kinds and a seed; numpy builds the floats from
the seed, so shrinking moves to smaller systems and simpler kinds rather than
to degenerate numbers. Every matrix is well conditioned by construction:

* stable matrices come from a real Schur form ``F = U T U^T`` with ``U``
  random orthogonal, eigenvalue moduli bounded by ``max_spectral_radius`` and
  bounded coupling, not from a raw random similarity transform;
* observable pairs keep the smallest singular value of the (column-scaled)
  observability matrix above a margin;
* covariances have a bounded condition number.

Examples
--------
Paste into a downstream test module:

>>> from hypothesis import given, settings
>>> from filterpy_noisecov.testing import strategies as nst
>>> @settings(max_examples=5, deadline=None)
... @given(nst.problems(max_states=3))
... def test_gain_is_stabilising(problem):
...     import numpy as np
...     Fbar = problem.model.F @ (np.eye(problem.model.n_states)
...                               - problem.filter_gain @ problem.model.H)
...     assert max(abs(np.linalg.eigvals(Fbar))) < 1
>>> test_gain_is_stabilising()
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from hypothesis import strategies as st

from .._gain import steady_state_gain
from .._linalg import FloatArray
from .._model import LinearModel, NoiseStructure

__all__ = [
    "NoiseProblem",
    "covariances",
    "kalman_filters",
    "noise_input_matrices",
    "observable_pairs",
    "problems",
    "stable_matrices",
    "statespace_systems",
]

SEEDS = st.integers(min_value=0, max_value=2**32 - 1)


def _orthogonal(rng: np.random.Generator, n: int) -> FloatArray:
    q, r = np.linalg.qr(rng.standard_normal((n, n)))
    return np.asarray(q * np.sign(np.diag(r)))


def build_stable_matrix(
    rng: np.random.Generator, n: int, max_spectral_radius: float = 0.95, coupling: float = 0.5
) -> FloatArray:
    """Random real ``n x n`` matrix with spectral radius <= ``max_spectral_radius``."""
    T = np.zeros((n, n))
    i = 0
    while i < n:
        modulus = rng.uniform(0.0, max_spectral_radius)
        if i + 1 < n and rng.random() < 0.4:
            angle = rng.uniform(0.1, np.pi - 0.1)
            c, s = modulus * np.cos(angle), modulus * np.sin(angle)
            T[i : i + 2, i : i + 2] = [[c, -s], [s, c]]
            i += 2
        else:
            T[i, i] = modulus * rng.choice([-1.0, 1.0])
            i += 1
    upper = np.triu(rng.standard_normal((n, n)) * coupling, k=1)
    for j in range(n - 1):  # keep 2x2 blocks intact
        if T[j + 1, j] != 0:
            upper[j, j + 1] = 0.0
    U = _orthogonal(rng, n)
    return np.asarray(U @ (T + upper) @ U.T)


def build_covariance(rng: np.random.Generator, m: int, max_condition: float = 100.0) -> FloatArray:
    """Random SPD ``m x m`` matrix with condition number <= ``max_condition`` and unit-ish scale."""
    eig = np.exp(rng.uniform(-np.log(max_condition), 0.0, size=m))
    eig = eig / eig.max()
    U = _orthogonal(rng, m)
    C = (U * eig) @ U.T
    return np.asarray(0.5 * (C + C.T))


def observability_margin(F: FloatArray, H: FloatArray) -> float:
    """Smallest singular value of the row-normalised observability matrix."""
    n = F.shape[0]
    blocks = [H]
    for _ in range(n - 1):
        blocks.append(blocks[-1] @ F)
    obs = np.vstack(blocks)
    obs = obs / np.maximum(np.linalg.norm(obs, axis=1, keepdims=True), 1e-300)
    return float(np.linalg.svd(obs, compute_uv=False)[-1]) if n else 1.0


@st.composite
def stable_matrices(
    draw: st.DrawFn,
    n_states: int | None = None,
    *,
    max_states: int = 4,
    max_spectral_radius: float = 0.95,
) -> FloatArray:
    """Real square matrices with spectral radius at most ``max_spectral_radius``."""
    n = draw(st.integers(1, max_states)) if n_states is None else n_states
    return build_stable_matrix(np.random.default_rng(draw(SEEDS)), n, max_spectral_radius)


@st.composite
def covariances(draw: st.DrawFn, size: int, *, max_condition: float = 100.0) -> FloatArray:
    """Symmetric positive definite matrices with a bounded condition number."""
    return build_covariance(np.random.default_rng(draw(SEEDS)), size, max_condition)


@st.composite
def observable_pairs(
    draw: st.DrawFn,
    *,
    max_states: int = 4,
    max_outputs: int = 3,
    max_spectral_radius: float = 0.95,
    margin: float = 1e-2,
) -> tuple[FloatArray, FloatArray]:
    """Stable ``(F, H)`` pairs whose observability matrix has a conditioning margin."""
    n = draw(st.integers(1, max_states))
    p = draw(st.integers(1, max_outputs))
    rng = np.random.default_rng(draw(SEEDS))
    for _ in range(100):
        F = build_stable_matrix(rng, n, max_spectral_radius)
        H = rng.standard_normal((p, n))
        if observability_margin(F, H) >= margin:
            return F, H
    raise AssertionError("could not draw an observable pair; lower the margin")  # pragma: no cover


@dataclass(frozen=True, eq=False)
class NoiseProblem:
    """A model, its true covariances, a stabilising filter gain and a structure."""

    model: LinearModel
    Q: FloatArray
    R: FloatArray
    filter_gain: FloatArray
    structure: NoiseStructure
    gain_kind: str


@st.composite
def problems(
    draw: st.DrawFn,
    *,
    max_states: int = 4,
    max_outputs: int = 3,
    structures: tuple[str, ...] = ("full", "diagonal"),
    gains: tuple[str, ...] = ("steady-state", "zero", "perturbed"),
) -> NoiseProblem:
    """Whole estimation problems: observable stable model, Q, R, gain and structure.

    ``gains``: ``"steady-state"`` (of random guesses Q0, R0), ``"zero"`` (the
    K = 0 predictor) or ``"perturbed"`` (a steady-state gain scaled by a random
    factor, kept only if it stabilises the filter).
    """
    F, H = draw(observable_pairs(max_states=max_states, max_outputs=max_outputs))
    n, p = H.shape[1], H.shape[0]
    rng = np.random.default_rng(draw(SEEDS))
    thin = draw(st.booleans()) and n > 1
    g = int(rng.integers(1, n)) if thin else n
    G = rng.standard_normal((n, g)) if thin else None
    model = LinearModel(F, H, G=G)
    Q = build_covariance(rng, g)
    R = build_covariance(rng, p)
    structure = NoiseStructure(
        Q=draw(st.sampled_from(structures)), R=draw(st.sampled_from(structures))
    )
    if structure.Q == "diagonal":
        Q = np.diag(np.diag(Q))
    if structure.R == "diagonal":
        R = np.diag(np.diag(R))
    kind = draw(st.sampled_from(gains))
    if kind == "zero":
        L = np.zeros((n, p))
    else:
        L = steady_state_gain(model, build_covariance(rng, g), build_covariance(rng, p)).filter_gain
        if kind == "perturbed":
            scaled = L * rng.uniform(0.3, 1.5)
            Fbar = F @ (np.eye(n) - scaled @ H)
            if np.max(np.abs(np.linalg.eigvals(Fbar))) < 0.98:
                L = scaled
    return NoiseProblem(model, Q, R, L, structure, kind)


@st.composite
def noise_input_matrices(
    draw: st.DrawFn, n_states: int, *, max_noise: int | None = None
) -> FloatArray:
    """Full-column-rank noise input matrices ``G`` of shape ``(n, g)``, ``g <= n``."""
    g = draw(st.integers(1, n_states if max_noise is None else min(max_noise, n_states)))
    rng = np.random.default_rng(draw(SEEDS))
    q, _ = np.linalg.qr(rng.standard_normal((n_states, g)))
    return np.asarray(q * rng.uniform(0.5, 2.0, size=g))


@st.composite
def kalman_filters(draw: st.DrawFn, *, max_states: int = 4, max_outputs: int = 3) -> Any:
    """filterpy ``KalmanFilter`` objects with a stable, observable ``(F, H)`` and SPD ``Q``, ``R``.

    The filter's ``Q`` and ``R`` are random guesses (not the truth of any data).
    """
    from filterpy.kalman import KalmanFilter

    F, H = draw(observable_pairs(max_states=max_states, max_outputs=max_outputs))
    rng = np.random.default_rng(draw(SEEDS))
    kf = KalmanFilter(dim_x=F.shape[0], dim_z=H.shape[0])
    kf.F, kf.H = F, H
    kf.Q = build_covariance(rng, F.shape[0])
    kf.R = build_covariance(rng, H.shape[0])
    return kf


@st.composite
def statespace_systems(draw: st.DrawFn, *, max_states: int = 4, max_outputs: int = 3) -> Any:
    """Discrete ``control.StateSpace`` systems: stable, observable, inputs ``"u"`` and ``"w"``.

    Input ``"u"`` is a known control, ``"w"`` a (scalar) disturbance.
    """
    import control

    F, H = draw(observable_pairs(max_states=max_states, max_outputs=max_outputs))
    rng = np.random.default_rng(draw(SEEDS))
    B = rng.standard_normal((F.shape[0], 2))
    return control.ss(F, B, H, 0, dt=1, inputs=["u", "w"])
