"""Dense brute-force reference for masked innovation autocovariances of a fixed-gain filter.

For checking faster code, not for use: everything here is O(N^2) memory and meant for
N up to a few hundred samples. The conventions, for steps ``k = 0 .. N-1``::

    x[k+1] = F_k x[k] + G_k w[k],   w[k] ~ N(0, Q)
    z[k]   = H_k x[k] + v[k],       v[k] ~ N(0, R)
    e[k]   = z[k] - H_k xhat[k]                      (all p entries; only observed ones used)
    xhat[k+1] = F_k (xhat[k] + L_k M_k e[k]),        M_k = diag(mask[k])
    eps[k] = x[k] - xhat[k],   Cov(eps[0]) = P0,     eps[0], w, v independent

and, for lags ``j = 0 .. K-1`` and burn-in ``b`` (pairs whose earlier index ``k >= b``)::

    counts[j, a, c] = sum_{k=b}^{N-1-j} mask[k+j, a] mask[k, c]
    sums[j, a, c]   = sum_{k=b}^{N-1-j} mask[k+j, a] mask[k, c] E[e[k+j, a] e[k, c]]
    C[j]            = sums[j] / counts[j]        (entrywise; NaN where counts[j] = 0)

The recursion is unrolled literally into one matrix ``T`` with
``e = T (eps[0], w[0..N-1], v[0..N-1])``, so ``Cov(e) = T blkdiag(P0, Q.., R..) T^T``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from filterpy_noisecov import LinearModel, simulate

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

__all__ = [
    "innovation_covariance",
    "lag_counts",
    "masked_autocovariance",
    "masked_lag_design",
    "masked_lag_products",
    "masked_lag_sums",
    "run_masked_filter",
    "simulate_masked_innovations",
    "unrolled_innovation_map",
]


def _check_mask(mask: npt.ArrayLike, p: int | None = None) -> BoolArray:
    """A ``(N, p)`` boolean mask from booleans or 0/1 values."""
    arr = np.asarray(mask)
    if arr.ndim != 2 or (p is not None and arr.shape[1] != p) or arr.shape[0] == 0:
        raise ValueError(f"mask has shape {arr.shape}, expected (N, {p or 'p'}) with N >= 1")
    if not np.isin(arr, (0, 1)).all():
        raise ValueError("mask entries must be booleans or 0/1")
    return arr.astype(bool)


def _steps(
    model: LinearModel, filter_gain: npt.ArrayLike, n_samples: int
) -> list[tuple[FloatArray, FloatArray, FloatArray, FloatArray]]:
    """``(F_k, H_k, G_k, L_k)`` for ``k = 0 .. N-1`` (constant matrices repeated)."""
    n, p = model.n_states, model.n_outputs
    if model.n_steps is not None and model.n_steps < n_samples:
        raise ValueError(f"the model has {model.n_steps} steps but the mask has {n_samples}")
    L = np.asarray(filter_gain, dtype=float)
    if L.shape not in ((n, p), (n_samples, n, p)):
        raise ValueError(f"filter_gain has shape {L.shape}, expected ({n}, {p}) or (N, {n}, {p})")
    out = []
    for k in range(n_samples):
        F, H, G, _, _ = model.at(k)
        out.append((F, H, G, L[k] if L.ndim == 3 else L))
    return out


def unrolled_innovation_map(
    model: LinearModel, filter_gain: npt.ArrayLike, mask: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The linear map from ``(eps[0], w, v)`` to the stacked innovations, by unrolling.

    Parameters
    ----------
    model : LinearModel
        Constant or time-varying (at least ``N`` steps; only the first ``N`` are used).
    filter_gain : (n, p) or (N, n, p) array_like
        Filter-form gain ``L`` or ``L_k``.
    mask : (N, p) array_like of bool
        True where an entry is observed.

    Returns
    -------
    T0 : (N*p, n) ndarray
        Columns for ``eps[0]``.
    Tw : (N*p, N*g) ndarray
        Columns for ``w[0], ..., w[N-1]`` (those of ``w[N-1]`` are zero).
    Tv : (N*p, N*p) ndarray
        Columns for ``v[0], ..., v[N-1]``.

    Rows are ``(k, a)`` in C order: row ``k*p + a`` is ``e[k, a]``.
    """
    m = _check_mask(mask, model.n_outputs)
    N, p = m.shape
    n, g = model.n_states, model.n_noise
    steps = _steps(model, filter_gain, N)
    # Columns of the noise vector u = (eps0, w_0..w_{N-1}, v_0..v_{N-1}).
    w_at = [slice(n + k * g, n + (k + 1) * g) for k in range(N)]
    v_at = [slice(n + N * g + k * p, n + N * g + (k + 1) * p) for k in range(N)]
    T = np.zeros((N * p, n + N * g + N * p))
    Phi = np.zeros((n, T.shape[1]))  # eps_k = Phi u
    Phi[:, :n] = np.eye(n)
    for k, (F, H, G, L) in enumerate(steps):
        Mk = np.diag(m[k].astype(float))
        rows = slice(k * p, (k + 1) * p)
        T[rows] = H @ Phi  # e_k = H_k eps_k + v_k
        T[rows, v_at[k]] += np.eye(p)
        # eps_{k+1} = F_k (I - L_k M_k H_k) eps_k + G_k w_k - F_k L_k M_k v_k
        Phi = F @ (np.eye(n) - L @ Mk @ H) @ Phi
        Phi[:, w_at[k]] += G
        Phi[:, v_at[k]] -= F @ L @ Mk
    return T[:, :n], T[:, n : n + N * g], T[:, n + N * g :]


def _block_covariance(T: FloatArray, block: FloatArray) -> FloatArray:
    """``T (I_N kron block) T^T`` for ``T`` of shape ``(rows, N * d)``, ``block`` (d, d)."""
    d = block.shape[0]
    Tb = (T.reshape(T.shape[0], -1, d) @ block).reshape(T.shape)
    return np.asarray(Tb @ T.T)


def innovation_covariance(
    model: LinearModel,
    Q: npt.ArrayLike,
    R: npt.ArrayLike,
    *,
    P0: npt.ArrayLike,
    filter_gain: npt.ArrayLike,
    mask: npt.ArrayLike,
) -> FloatArray:
    """Full covariance of all innovations (masked entries included), ``(N, p, N, p)``.

    ``out[k, a, l, c] = E[e[k, a] e[l, c]]``; arguments as in :func:`masked_lag_sums`.
    """
    T0, Tw, Tv = unrolled_innovation_map(model, filter_gain, mask)
    n, g, p = model.n_states, model.n_noise, model.n_outputs
    Q_arr = np.asarray(Q, dtype=float).reshape(g, g)
    R_arr = np.asarray(R, dtype=float).reshape(p, p)
    P0_arr = np.asarray(P0, dtype=float).reshape(n, n)
    cov = T0 @ P0_arr @ T0.T + _block_covariance(Tw, Q_arr) + _block_covariance(Tv, R_arr)
    N = T0.shape[0] // p
    return np.asarray(cov.reshape(N, p, N, p))


def _check_lags(n_lags: int, burn_in: int) -> None:
    if int(n_lags) != n_lags or n_lags < 1:
        raise ValueError(f"n_lags must be a positive integer, got {n_lags}")
    if int(burn_in) != burn_in or burn_in < 0:
        raise ValueError(f"burn_in must be a non-negative integer, got {burn_in}")


def lag_counts(mask: npt.ArrayLike, n_lags: int, burn_in: int = 0) -> IntArray:
    """Number of observed pairs ``counts[j, a, c]`` (see the module docstring), ``(K, p, p)``.

    Lags with no pairs (``j >= N - burn_in``) have count zero.
    """
    _check_lags(n_lags, burn_in)
    m = _check_mask(mask).astype(np.int64)
    N, p = m.shape
    counts = np.zeros((n_lags, p, p), dtype=np.int64)
    for j in range(n_lags):
        for k in range(burn_in, N - j):
            counts[j] += np.outer(m[k + j], m[k])
    return counts


def _read_lag_sums(cov: FloatArray, mask: BoolArray, n_lags: int, burn_in: int) -> FloatArray:
    """``sums[j, a, c]`` from a full ``(N, p, N, p)`` covariance (or a stack of them)."""
    N, p = mask.shape
    m = mask.astype(float)
    sums = np.zeros((*cov.shape[:-4], n_lags, p, p))
    for j in range(n_lags):
        for k in range(burn_in, N - j):
            sums[..., j, :, :] += np.outer(m[k + j], m[k]) * cov[..., k + j, :, k, :]
    return sums


def masked_lag_sums(
    model: LinearModel,
    Q: npt.ArrayLike,
    R: npt.ArrayLike,
    *,
    P0: npt.ArrayLike,
    filter_gain: npt.ArrayLike,
    mask: npt.ArrayLike,
    n_lags: int,
    burn_in: int = 0,
) -> tuple[FloatArray, IntArray]:
    """Expected masked lag sums and the pair counts.

    Parameters
    ----------
    model : LinearModel
        Constant or time-varying (at least ``N`` steps; only the first ``N`` are used).
    Q : (g, g) array_like
    R : (p, p) array_like
    P0 : (n, n) array_like
        Covariance of the initial estimation error ``eps[0] = x[0] - xhat[0]``.
    filter_gain : (n, p) or (N, n, p) array_like
        Filter-form gain ``L`` or ``L_k``.
    mask : (N, p) array_like of bool
        True where an entry is observed; ``N`` is its length.
    n_lags : int
        Lags ``0 .. n_lags - 1``.
    burn_in : int, default 0
        Pairs count only if their earlier index ``k >= burn_in``.

    Returns
    -------
    sums : (n_lags, p, p) ndarray
        ``sums[j, a, c] = sum_k mask[k+j, a] mask[k, c] E[e[k+j, a] e[k, c]]``.
    counts : (n_lags, p, p) ndarray of int
    """
    _check_lags(n_lags, burn_in)
    m = _check_mask(mask, model.n_outputs)
    cov = innovation_covariance(model, Q, R, P0=P0, filter_gain=filter_gain, mask=m)
    return _read_lag_sums(cov, m, n_lags, burn_in), lag_counts(m, n_lags, burn_in)


def _divide(sums: FloatArray, counts: IntArray) -> FloatArray:
    """``sums / counts`` entrywise over the trailing ``(K, p, p)`` axes, NaN where zero."""
    out = np.full(np.broadcast_shapes(sums.shape, counts.shape), np.nan)
    seen = np.broadcast_to(counts > 0, out.shape)
    out[seen] = (sums / np.where(counts > 0, counts, 1))[seen]
    return out


def masked_autocovariance(
    model: LinearModel,
    Q: npt.ArrayLike,
    R: npt.ArrayLike,
    *,
    P0: npt.ArrayLike,
    filter_gain: npt.ArrayLike,
    mask: npt.ArrayLike,
    n_lags: int,
    burn_in: int = 0,
) -> FloatArray:
    """Expected masked sample autocovariance ``C[j] = sums[j] / counts[j]``, ``(K, p, p)``.

    NaN where ``counts[j, a, c] = 0``. Arguments as in :func:`masked_lag_sums`. The counts
    are fixed by the mask, so this is exactly the expectation of the masked sample
    autocovariance.
    """
    sums, counts = masked_lag_sums(
        model, Q, R, P0=P0, filter_gain=filter_gain, mask=mask, n_lags=n_lags, burn_in=burn_in
    )
    return _divide(sums, counts)


def masked_lag_design(
    model: LinearModel,
    Q_basis: npt.ArrayLike,
    R_basis: npt.ArrayLike,
    *,
    P0: npt.ArrayLike,
    filter_gain: npt.ArrayLike,
    mask: npt.ArrayLike,
    n_lags: int,
    burn_in: int = 0,
    normalise: bool = False,
) -> tuple[FloatArray, FloatArray]:
    """The sums (or ``C``) as a linear function of the coefficients of ``Q`` and ``R``.

    With ``Q = sum_i theta_i Q_basis[i]`` and ``R = sum_i theta_{kQ+i} R_basis[i]``,
    ``vec(sums) = design @ theta + p0_part``, where ``vec`` flattens ``(K, p, p)`` in C order
    (row ``j*p*p + a*p + c``).

    Parameters
    ----------
    model, P0, filter_gain, mask, n_lags, burn_in
        As in :func:`masked_lag_sums`.
    Q_basis : (kQ, g, g) array_like
        Basis matrices of ``Q`` (``kQ`` may be 0).
    R_basis : (kR, p, p) array_like
        Basis matrices of ``R`` (``kR`` may be 0).
    normalise : bool, default False
        Divide every row by its count, giving ``vec(C)``; rows with no pairs are NaN.

    Returns
    -------
    design : (K*p*p, kQ + kR) ndarray
        Column ``i``: the sums for that basis matrix alone (the other noise and ``P0`` zero).
    p0_part : (K*p*p,) ndarray
        The sums for ``P0`` alone (``Q = R = 0``).
    """
    _check_lags(n_lags, burn_in)
    m = _check_mask(mask, model.n_outputs)
    n, g, p = model.n_states, model.n_noise, model.n_outputs
    Qb = np.asarray(Q_basis, dtype=float).reshape(-1, g, g)
    Rb = np.asarray(R_basis, dtype=float).reshape(-1, p, p)
    T0, Tw, Tv = unrolled_innovation_map(model, filter_gain, m)
    N = m.shape[0]
    covs = [_block_covariance(Tw, B) for B in Qb] + [_block_covariance(Tv, B) for B in Rb]
    covs.append(T0 @ np.asarray(P0, dtype=float).reshape(n, n) @ T0.T)
    stacked = np.stack(covs).reshape(len(covs), N, p, N, p)
    sums = _read_lag_sums(stacked, m, n_lags, burn_in)
    if normalise:
        sums = _divide(sums, lag_counts(m, n_lags, burn_in))
    flat = sums.reshape(len(covs), -1)
    return np.ascontiguousarray(flat[:-1].T), flat[-1].copy()


def run_masked_filter(
    model: LinearModel, z: npt.ArrayLike, *, filter_gain: npt.ArrayLike, mask: npt.ArrayLike
) -> FloatArray:
    """Innovations ``e`` of the gapped fixed-gain predictor started at ``xhat[0] = 0``.

    Parameters
    ----------
    model : LinearModel
    z : (..., N, p) array_like
        Measurements (values at masked entries are read but have no effect on ``xhat``).
    filter_gain : (n, p) or (N, n, p) array_like
    mask : (N, p) array_like of bool

    Returns
    -------
    (..., N, p) ndarray
        All innovations, masked entries included.
    """
    m = _check_mask(mask, model.n_outputs)
    z_arr = np.asarray(z, dtype=float)
    N = m.shape[0]
    if z_arr.shape[-2:] != m.shape:
        raise ValueError(f"z has shape {z_arr.shape}, expected (..., {N}, {model.n_outputs})")
    e = np.empty_like(z_arr)
    xhat = np.zeros((*z_arr.shape[:-2], model.n_states))
    for k, (F, H, _, L) in enumerate(_steps(model, filter_gain, N)):
        e[..., k, :] = z_arr[..., k, :] - xhat @ H.T
        xhat = (xhat + (e[..., k, :] * m[k]) @ L.T) @ F.T
    return e


def simulate_masked_innovations(
    model: LinearModel,
    Q: npt.ArrayLike,
    R: npt.ArrayLike,
    *,
    P0: npt.ArrayLike,
    filter_gain: npt.ArrayLike,
    mask: npt.ArrayLike,
    n_runs: int,
    rng: int | np.random.Generator,
) -> FloatArray:
    """Monte Carlo innovations, ``(n_runs, N, p)``: ``x[0] ~ N(0, P0)`` through
    :func:`filterpy_noisecov.simulate`, then :func:`run_masked_filter` from ``xhat[0] = 0``."""
    m = _check_mask(mask, model.n_outputs)
    z = simulate(model, Q, R, m.shape[0], P0=P0, n_runs=n_runs, rng=rng)
    return run_masked_filter(model, z, filter_gain=filter_gain, mask=m)


def masked_lag_products(
    e: npt.ArrayLike, mask: npt.ArrayLike, n_lags: int, burn_in: int = 0
) -> FloatArray:
    """Realised masked lag sums ``sum_k mask[k+j, a] mask[k, c] e[k+j, a] e[k, c]``.

    Parameters
    ----------
    e : (..., N, p) array_like
    mask : (N, p) array_like of bool
    n_lags : int
    burn_in : int, default 0

    Returns
    -------
    (..., n_lags, p, p) ndarray
        Its mean over runs estimates ``sums`` of :func:`masked_lag_sums`.
    """
    _check_lags(n_lags, burn_in)
    m = _check_mask(mask)
    em = np.asarray(e, dtype=float) * m  # zero the unobserved entries
    N, p = m.shape
    out = np.zeros((*em.shape[:-2], n_lags, p, p))
    for j in range(min(n_lags, N - burn_in)):
        later, earlier = em[..., burn_in + j :, :], em[..., burn_in : N - j, :]
        out[..., j, :, :] = np.einsum("...ka,...kc->...ac", later, earlier)
    return out
