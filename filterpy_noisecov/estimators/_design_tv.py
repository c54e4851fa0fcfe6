"""The time-varying CM design: expected lag sums of a fixed-gain filter through gaps.

Through a missing entry the filter does not correct (gain ``L_k M_k``), so the
prediction error ``eps[k] = x[k] - x[k|k-1]`` follows

    eps[k+1] = A_k eps[k] + G_k w[k] - F_k L_k M_k v[k],   A_k = F_k (I - L_k M_k H_k),

its covariance ``P_k`` a time-varying Lyapunov recursion, and the innovations
``e[k] = H_k eps[k] + v[k]`` have

    E[e[k] e[k]^T] = H_k P_k H_k^T + R,    E[e[k] e[k-j]^T] = H_k Y_k^(j),
    Y_{k+1}^(1) = (A_k P_k H_k^T - F_k L_k M_k R) M_k,   Y_{k+1}^(j+1) = A_k Y_k^(j),

with the earlier sample's mask folded into ``Y`` when the pair is formed. All of it is
linear in ``(Q, R)``, so the expected *sums over the observed pairs* of the sample lag
products are ``A theta + offset`` with columns from one recursion per basis matrix
(vectorised over the basis and the runs): the least-squares design of the gapped log
(LTV-ALS in Rawlings' group). The recursion starts from a zero covariance (the burn-in
drops the start's transient), and jumps over gap-free stretches once it is at their
steady state. Cost ``O(N k n^3)``
for ``k`` parameters, memory ``O(k n^2 n_lags)`` per run; no ``n^4`` arrays.

The recursion is resumable (:func:`continued_lag_sums`): its whole state after a stretch
of a log is ``(P, Y)`` and the number of steps done, so a log streamed in chunks adds up
the sums of its stretches (to round-off) without holding its gap pattern.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .._innovations import BoolArray, step_matrix
from .._linalg import FloatArray
from .._model import LinearModel

__all__ = ["STEADY_RTOL", "RecursionState", "continued_lag_sums", "expected_lag_sums"]

#: A state within this relative distance of the gap-free steady state counts as on it.
STEADY_RTOL = 1e-14
#: Gap-free stretches shorter than this many steps are stepped through, not jumped.
MIN_JUMP = 16
#: Inside a gap-free stretch, the steady state is checked every this many steps.
CHECK_EVERY = 8


def _stationary(A: FloatArray, sources: FloatArray) -> FloatArray:
    """``P = A P A^T + S`` for each source ``S`` of a ``(c, n, n)`` stack (stable ``A``)."""
    return np.stack([scipy.linalg.solve_discrete_lyapunov(A, S) for S in sources])


def expected_lag_sums(
    model: LinearModel,
    gains: FloatArray,
    observed: BoolArray,
    Q_basis: FloatArray,
    R_basis: FloatArray,
    n_lags: int,
    burn_in: int,
) -> FloatArray:
    """Expected ``sum_k m[k+j] m[k]^T * e[k+j] e[k]^T`` over the pairs with ``k >= burn_in``.

    Parameters
    ----------
    model : LinearModel
        Possibly time-varying (leading time axis of length ``N`` on any matrix).
    gains : (n, p) or (N, n, p) ndarray
        Filter-form gain of the innovation filter (before masking).
    observed : (N, p) or (n_runs, N, p) bool ndarray
    Q_basis : (c1, g, g) ndarray
    R_basis : (c2, p, p) ndarray
    n_lags : int
    burn_in : int

    Returns
    -------
    ((n_runs,) c1 + c2, n_lags, p, p) ndarray
        The expected sums of each basis matrix (the Q ones with ``R = 0`` and vice
        versa), lag 0 first.
    """
    single = observed.ndim == 2
    obs = observed[None] if single else observed
    Q_cols, R_cols = _columns(model, Q_basis, R_basis, obs.shape[-1])
    # The recursion starts from a zero prediction-error covariance: the start of a real
    # log is unknown, the burn-in drops its transient, and a start that carried (Q, R)
    # (say the gap-free steady state) would hand the design information the gap pattern
    # hides, such as R[0,1] of sensors never observed together.
    start = RecursionState.zero(model, obs.shape[0], Q_cols.shape[0], n_lags)
    out, _ = _advance(model, gains, obs, Q_cols, R_cols, n_lags, burn_in, start)
    return out[0] if single else out


@dataclass(frozen=True, eq=False)
class RecursionState:
    """Where the recursion of :func:`expected_lag_sums` stands after ``steps`` samples of
    a log: the prediction-error covariance ``P`` of every column, ``(runs, cols, n, n)``,
    and the pending lags ``Y^(1..n_lags-1)``, ``(runs, cols, n_lags - 1, n, p)``."""

    steps: int
    P: FloatArray
    Y: FloatArray

    @classmethod
    def zero(cls, model: LinearModel, runs: int, cols: int, n_lags: int) -> RecursionState:
        """The start of a log: zero covariance (see :func:`expected_lag_sums`)."""
        n, p = model.n_states, model.n_outputs
        return cls(
            0, np.zeros((runs, cols, n, n)), np.zeros((runs, cols, max(n_lags - 1, 0), n, p))
        )


def continued_lag_sums(
    model: LinearModel,
    gains: FloatArray,
    observed: BoolArray,
    Q_basis: FloatArray,
    R_basis: FloatArray,
    n_lags: int,
    burn_in: int,
    state: RecursionState | None = None,
) -> tuple[FloatArray, RecursionState]:
    """:func:`expected_lag_sums` of the next stretch of a log, continued from ``state``.

    ``observed`` (``(N, p)`` or ``(n_runs, N, p)``) is the stretch of the pattern that
    follows the ``state.steps`` samples already done (``None``: the log's start), and
    ``burn_in`` counts from the log's start. Returns the expected sums over the pairs
    whose later sample lies in the stretch, and the state after it: the sums of
    consecutive stretches add up to those of the whole log (equal to round-off; the
    one-pass result may group the steps differently).
    """
    single = observed.ndim == 2
    obs = observed[None] if single else observed
    Q_cols, R_cols = _columns(model, Q_basis, R_basis, obs.shape[-1])
    if state is None:
        state = RecursionState.zero(model, obs.shape[0], Q_cols.shape[0], n_lags)
    out, after = _advance(model, gains, obs, Q_cols, R_cols, n_lags, burn_in, state)
    return (out[0] if single else out), after


def _columns(
    model: LinearModel, Q_basis: FloatArray, R_basis: FloatArray, p: int
) -> tuple[FloatArray, FloatArray]:
    """Per column: the process source ``Q_c`` (zero for R columns) and ``R_c`` (zero for
    Q ones)."""
    g = model.n_noise
    c1, c2 = Q_basis.shape[0], R_basis.shape[0]
    R_cols = np.concatenate([np.zeros((c1, p, p)), R_basis])
    Q_cols = np.concatenate([Q_basis, np.zeros((c2, g, g))])
    return Q_cols, R_cols


def _advance(
    model: LinearModel,
    gains: FloatArray,
    obs: BoolArray,
    Q_cols: FloatArray,
    R_cols: FloatArray,
    n_lags: int,
    burn_in: int,
    state: RecursionState,
) -> tuple[FloatArray, RecursionState]:
    """The recursion over ``obs`` from ``state``: blocked for small time-invariant models,
    stepped otherwise."""
    varying = model.is_time_varying or gains.ndim == 3
    if not varying and model.n_states <= KRONECKER_MAX_STATES:
        return _blocked_lag_sums(model, gains, obs, Q_cols, R_cols, n_lags, burn_in, state)
    return _stepped_lag_sums(model, gains, obs, Q_cols, R_cols, n_lags, burn_in, state)


class _Steady:
    """The gap-free steady state of a time-invariant model, which a long gap-free stretch
    jumps to once it is there: its state and the lag sums each of its steps adds."""

    def __init__(
        self, model: LinearModel, L: FloatArray, Q_cols: FloatArray, R_cols: FloatArray, lags: int
    ) -> None:
        F, H, G = model.F, model.H, model.G
        A, K = F - F @ L @ H, F @ L
        self.P = _stationary(A, G @ Q_cols @ G.T + K @ R_cols @ K.T)
        self.Y = _steady_lags(A, K, H, self.P, R_cols, lags)
        self.lag0 = H @ self.P @ H.T + R_cols
        self.lags = np.einsum("ab,cjbd->cjad", H, self.Y)


def _stepped_lag_sums(
    model: LinearModel,
    gains: FloatArray,
    obs: BoolArray,
    Q_cols: FloatArray,
    R_cols: FloatArray,
    n_lags: int,
    burn_in: int,
    state: RecursionState,
) -> tuple[FloatArray, RecursionState]:
    """:func:`expected_lag_sums` one step at a time, vectorised over runs and columns (any
    model: time-varying, or too many states for the blocked form), from ``state``."""
    runs, n_samples, p = obs.shape
    cols = Q_cols.shape[0]
    varying = model.is_time_varying or gains.ndim == 3
    steady = None if varying else _Steady(model, gains, Q_cols, R_cols, n_lags)
    done = state.steps  # steps of the log before obs[:, 0]
    P = np.broadcast_to(state.P, (runs, *state.P.shape[1:])).copy()
    Y = np.broadcast_to(state.Y, (runs, *state.Y.shape[1:])).copy()
    sums = np.zeros((runs, cols, n_lags, p, p))
    weights = obs.astype(np.float64)
    stretch = _run_lengths(np.asarray(obs.all(axis=(0, 2))))  # gap-free steps from k on
    k, checked = 0, -CHECK_EVERY
    while k < n_samples:
        at = done + k  # the step of the log
        if (
            steady is not None
            and at >= burn_in + n_lags
            and stretch[k] >= MIN_JUMP
            and k - checked >= CHECK_EVERY
        ):
            checked = k
            if _at_steady(P, Y, steady.P, steady.Y):
                # No gap ahead for `stretch[k]` steps: each adds the steady lags, and the
                # state stays put.
                sums[:, :, 0] += float(stretch[k]) * steady.lag0
                sums[:, :, 1:] += float(stretch[k]) * steady.lags
                k += int(stretch[k])
                continue
        Fk, Hk, Gk, Lk = (step_matrix(m, at) for m in (model.F, model.H, model.G, gains))
        m = weights[:, k, :]  # (runs, p)
        if at >= burn_in:
            lag0 = Hk @ P @ Hk.T + R_cols
            sums[:, :, 0] += lag0 * (m[:, None, :, None] * m[:, None, None, :])
            # Y^(j) holds pairs whose earlier sample is at k - j >= burn_in (zero otherwise).
            sums[:, :, 1:] += (Hk @ Y) * m[:, None, None, :, None]
        KM = (Fk @ Lk) * m[:, None, :]  # (runs, n, p): F_k L_k M_k
        A = Fk - KM @ Hk  # (runs, n, n)
        AP = A[:, None] @ P
        if n_lags > 2:
            Y[:, :, 1:] = A[:, None, None] @ Y[:, :, :-1]
        if n_lags > 1:
            new = AP @ Hk.T - KM[:, None] @ R_cols
            Y[:, :, 0] = new * m[:, None, None, :] if at >= burn_in else 0.0
        KMR = KM[:, None] @ R_cols  # (runs, cols, n, p)
        P = AP @ np.swapaxes(A, -1, -2)[:, None] + Gk @ Q_cols @ Gk.T
        P += KMR @ np.swapaxes(KM, -1, -2)[:, None]
        k += 1
    return sums, RecursionState(done + n_samples, P, Y)


#: The Kronecker-form fast path (maps of size (n^2 + ...)^2) is used up to this many states.
KRONECKER_MAX_STATES = 8
#: Block lengths tried by the blocked recursion (plus multiples of a detected period).
BLOCK_LENGTHS = (1, 2, 4, 8, 16)
#: Rough cost of one Python-level block of the loop, and the rate of batched small
#: matrix products, for choosing the block length (seconds, flop/s on a laptop core).
BLOCK_SECONDS = 6e-6
FLOP_RATE = 5e9
#: Steps of the pattern sequence searched for a period.
PERIOD_SAMPLE = 20_000
#: Consecutive equal blocks whose states agree to this relative size repeat exactly.
REPEAT_RTOL = 1e-14


def _blocked_lag_sums(
    model: LinearModel,
    gain: FloatArray,
    obs: BoolArray,
    Q_cols: FloatArray,
    R_cols: FloatArray,
    n_lags: int,
    burn_in: int,
    state: RecursionState,
) -> tuple[FloatArray, RecursionState]:
    """:func:`expected_lag_sums` of a time-invariant model as affine maps on a flat state,
    from ``state``.

    The state of every column, ``[vec P, vec Y^(1..n_lags-1), e_col]``, moves by one of
    a few affine maps (one per observed pattern), so the recursion is a product of
    matrices: steps are grouped in blocks of ``L`` (one composed map per distinct block
    of patterns, computed once, with the pattern-wise sums the block adds), and a run of
    equal blocks whose state repeats (a gap-free stretch at its steady state, or a
    periodic multi-rate pattern on its periodic orbit) is added up in one step.
    """
    runs, n_samples, p = obs.shape
    n = model.n_states
    cols = Q_cols.shape[0]
    bits = (obs.astype(np.int64) << np.arange(p, dtype=np.int64)).sum(axis=-1) if p < 63 else None
    if bits is None:  # more outputs than bits: number the patterns by their rows
        _, codes = np.unique(obs.reshape(-1, p), axis=0, return_inverse=True)
        patterns = np.unique(obs.reshape(-1, p), axis=0)
    else:
        values, codes = np.unique(bits, return_inverse=True)
        patterns = ((values[:, None] >> np.arange(p)) & 1).astype(bool)
    codes = codes.reshape(runs, n_samples)
    masks = patterns.astype(np.float64)
    n_codes = masks.shape[0]
    maps, burn_maps = _pattern_maps(model, gain, masks, Q_cols, R_cols, n_lags)
    width = maps.shape[-1]
    d = width - cols
    X = np.zeros((runs, width, cols))
    X[:, : n * n] = np.swapaxes(state.P.reshape(-1, cols, n * n), 1, 2)
    X[:, n * n : d] = np.swapaxes(state.Y.reshape(-1, cols, d - n * n), 1, 2)
    X[:, d:] = np.eye(cols)
    burning = min(max(burn_in - state.steps, 0), n_samples)
    for k in range(burning):  # pairs before the burn-in are not formed
        X = burn_maps[codes[:, k]] @ X
    acc = np.zeros((runs, n_codes, d, cols))
    steps_of = np.zeros((runs, n_codes))
    rest = codes[:, burning:]
    if rest.shape[1]:
        L = _block_length(rest, n_codes, width)
        whole = rest.shape[1] // L * L
        for part in (rest[:, :whole], rest[:, whole:]):
            if part.shape[1]:
                length = L if part.shape[1] % L == 0 else part.shape[1]
                X = _run_blocks(maps, part, length, n_codes, d, X, acc)
        np.add.at(steps_of, (np.repeat(np.arange(runs), rest.shape[1]), rest.ravel()), 1.0)
    after = RecursionState(
        state.steps + n_samples,
        np.swapaxes(X[:, : n * n], 1, 2).reshape(runs, cols, n, n),
        np.swapaxes(X[:, n * n : d], 1, 2).reshape(runs, *state.Y.shape[1:]),
    )
    return _lag_sums_from(model, masks, acc, steps_of, R_cols, n_lags), after


def _pattern_maps(
    model: LinearModel,
    L: FloatArray,
    masks: FloatArray,
    Q_cols: FloatArray,
    R_cols: FloatArray,
    n_lags: int,
) -> tuple[FloatArray, FloatArray]:
    """The affine step map of each observed pattern, ``(n_codes, width, width)``, and the
    same maps with no pair formed (burn-in steps)."""
    F, H, G = model.F, model.H, model.G
    n, p = model.n_states, model.n_outputs
    cols, lags = Q_cols.shape[0], max(n_lags - 1, 0)
    d = n * n + lags * n * p
    width = d + cols
    n_codes = masks.shape[0]
    maps = np.zeros((n_codes, width, width))
    K = (F @ L)[None] * masks[:, None, :]  # F L M per pattern
    A = F[None] - K @ H[None]
    MH = masks[:, :, None] * H[None]  # M H
    # P -> A P A^T (row-major vec: kron(A, A)); the first lag from P -> A P H^T M.
    maps[:, : n * n, : n * n] = np.einsum("cij,ckl->cikjl", A, A).reshape(n_codes, n * n, n * n)
    source = G @ Q_cols @ G.T  # (cols, n, n)
    KRK = K[:, None] @ R_cols[None] @ np.swapaxes(K, -1, -2)[:, None]  # (codes, cols, n, n)
    maps[:, : n * n, d:] = np.swapaxes((source[None] + KRK).reshape(n_codes, cols, n * n), 1, 2)
    burn = maps.copy()
    if lags:
        first = slice(n * n, n * n + n * p)
        AMH = np.einsum("cij,ckl->cikjl", A, MH).reshape(n_codes, n * p, n * n)
        maps[:, first, : n * n] = AMH
        new = -(K[:, None] @ R_cols[None]) * masks[:, None, None, :]  # -F L M R M
        maps[:, first, d:] = np.swapaxes(new.reshape(n_codes, cols, n * p), 1, 2)
        eye_p = np.eye(p)
        shift = np.einsum("cij,kl->cikjl", A, eye_p).reshape(n_codes, n * p, n * p)
        for j in range(1, lags):  # Y^(j+1) <- A Y^(j)
            rows = slice(n * n + j * n * p, n * n + (j + 1) * n * p)
            src = slice(n * n + (j - 1) * n * p, n * n + j * n * p)
            maps[:, rows, src] = shift
            burn[:, rows, src] = shift
    maps[:, d:, d:] = np.eye(cols)
    burn[:, d:, d:] = np.eye(cols)
    return maps, burn


def _block_length(codes: np.ndarray, n_codes: int, width: int) -> int:
    """The block length with the least estimated work (composition plus loop steps)."""
    runs, steps = codes.shape
    best, best_cost = 1, np.inf
    candidates = set(BLOCK_LENGTHS)
    period = _period(codes)
    if period > 1:
        candidates |= {period * m for m in (1, 2, 4) if period * m <= 64}
    for L in sorted(candidates):
        if L > steps:
            continue
        blocks = codes[:, : steps // L * L].reshape(-1, L)
        distinct = _distinct_blocks(blocks, n_codes)[0].shape[0] if L > 1 else n_codes
        compose = distinct * L * 2.0 * width**3 / FLOP_RATE
        loop = (steps // L) * BLOCK_SECONDS * (2 if runs > 1 else 1)
        bonus = 0.25 if period > 1 and L % period == 0 else 1.0  # repeats get jumped over
        cost = compose + loop * bonus
        if cost < best_cost:
            best, best_cost = L, cost
    return best


def _distinct_blocks(blocks: np.ndarray, n_codes: int) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows of ``blocks`` and the index of each row among them."""
    L = blocks.shape[1]
    if L * np.log2(max(n_codes, 2)) < 62:  # each block as one integer: a fast 1-D unique
        keys = blocks @ (n_codes ** np.arange(L, dtype=np.int64))
        _, first, which = np.unique(keys, return_index=True, return_inverse=True)
        return blocks[first], which.reshape(-1)
    tuples, which = np.unique(blocks, axis=0, return_inverse=True)
    return tuples, which.reshape(-1)


def _period(codes: np.ndarray) -> int:
    """A period of the pattern sequence that holds for at least 95 % of its steps (or 1)."""
    seq = codes[0, :PERIOD_SAMPLE]
    for t in range(2, min(65, seq.shape[0] // 4)):
        if np.mean(seq[t:] == seq[:-t]) >= 0.95 and np.mean(seq[1:] == seq[:-1]) < 0.95:
            return t
    return 1


def _run_blocks(
    maps: FloatArray,
    codes: np.ndarray,
    L: int,
    n_codes: int,
    d: int,
    X: FloatArray,
    acc: FloatArray,
) -> FloatArray:
    """Advance ``X`` over ``codes`` in blocks of ``L``, adding each pattern's states to ``acc``."""
    runs, steps = codes.shape
    n_blocks = steps // L
    tuples, which = _distinct_blocks(codes.reshape(-1, L), n_codes)
    which = which.reshape(runs, n_blocks)
    n_tuples = tuples.shape[0]
    width, cols = X.shape[-2], X.shape[-1]
    # Compose each distinct block: its end map and, per pattern, the sum of the states the
    # block visits with that pattern, both as maps of the state at the block's start.
    ends = np.broadcast_to(np.eye(width), (n_tuples, width, width)).copy()
    visits = np.zeros((n_tuples, n_codes, d, width))
    for t in range(L):
        c = tuples[:, t]
        visits[np.arange(n_tuples), c] += ends[:, :d]
        ends = maps[c] @ ends
    # The loop only moves the state and sums it per (run, block kind); the visits are
    # applied to those sums once at the end.
    starts = np.zeros((runs, n_tuples, width, cols))
    repeats = _repeat_lengths(which).tolist()
    if runs == 1:
        X = _walk_one(ends, which[0].tolist(), repeats, X[0], starts[0])[None]
    else:
        X = _walk_batch(ends, which, repeats, X, starts)
    acc += np.einsum("tcdw,rtwx->rcdx", visits, starts)
    return X


def _repeats_here(out: FloatArray, state: FloatArray) -> bool:
    """The block left the state as it found it (to :data:`REPEAT_RTOL` of its size)."""
    scale = float(np.abs(out).max(initial=0.0))
    return float(np.abs(out - state).max(initial=0.0)) <= REPEAT_RTOL * scale


def _walk_one(
    ends: FloatArray, kinds: list[int], repeats: list[int], state: FloatArray, starts: FloatArray
) -> FloatArray:
    """The block loop of one log: ``starts[kind]`` sums the states each kind of block starts
    from (a run of equal blocks whose state repeats is counted at once)."""
    n_blocks = len(kinds)
    out = np.empty_like(state)
    b = 0
    while b < n_blocks:
        w = kinds[b]
        np.matmul(ends[w], state, out=out)
        if repeats[b] >= 4 and b and kinds[b - 1] == w and _repeats_here(out, state):
            starts[w] += repeats[b] * state
            b += repeats[b]
            continue
        starts[w] += state
        state, out = out, state
        b += 1
    return state


def _walk_batch(
    ends: FloatArray,
    which: np.ndarray,
    repeats: list[int],
    state: FloatArray,
    starts: FloatArray,
) -> FloatArray:
    """:func:`_walk_one` for a batch of logs with their own patterns."""
    runs, n_blocks = which.shape
    every = np.arange(runs)
    b = 0
    while b < n_blocks:
        kinds = which[:, b]
        out = ends[kinds] @ state
        if repeats[b] >= 4 and b and np.all(kinds == which[:, b - 1]) and _repeats_here(out, state):
            np.add.at(starts, (every, kinds), repeats[b] * state)
            b += repeats[b]
            continue
        np.add.at(starts, (every, kinds), state)
        state = out
        b += 1
    return state


def _repeat_lengths(which: np.ndarray) -> np.ndarray:
    """For each block, how many blocks from it on equal it in every run."""
    same = np.all(which[:, 1:] == which[:, :-1], axis=0)
    n = which.shape[1]
    index = np.arange(n)
    breaks = np.where(np.append(same, False), n, index)
    next_break = np.minimum.accumulate(breaks[::-1])[::-1]
    return np.asarray(next_break - index + 1)


def _lag_sums_from(
    model: LinearModel,
    masks: FloatArray,
    acc: FloatArray,
    steps_of: FloatArray,
    R_cols: FloatArray,
    n_lags: int,
) -> FloatArray:
    """The lag sums from the per-pattern sums of the flat states."""
    n, p = model.n_states, model.n_outputs
    runs, n_codes, _, cols = acc.shape
    H = model.H
    P_sum = np.moveaxis(acc[:, :, : n * n], -1, 2).reshape(runs, n_codes, cols, n, n)
    pair = masks[:, :, None] * masks[:, None, :]  # (codes, p, p)
    lag0 = H @ P_sum @ H.T + steps_of[:, :, None, None, None] * R_cols[None, None]
    out = np.zeros((runs, cols, n_lags, p, p))
    out[:, :, 0] = np.einsum("rcxab,cab->rxab", lag0, pair)
    if n_lags > 1:
        Y_sum = np.moveaxis(acc[:, :, n * n :], -1, 2).reshape(
            runs, n_codes, cols, n_lags - 1, n, p
        )
        HY = np.einsum("ai,rcxjib->rcxjab", H, Y_sum)
        out[:, :, 1:] = np.einsum("rcxjab,ca->rxjab", HY, masks)
    return out


def _steady_lags(
    A: FloatArray, K: FloatArray, H: FloatArray, P: FloatArray, R: FloatArray, n_lags: int
) -> FloatArray:
    """``Y^(j)`` of the gap-free steady state, ``(c, n_lags - 1, n, p)``."""
    out = np.zeros((P.shape[0], max(n_lags - 1, 0), *K.shape))
    if n_lags > 1:
        out[:, 0] = A @ P @ H.T - K @ R
        for j in range(1, n_lags - 1):
            out[:, j] = A @ out[:, j - 1]
    return out


def _at_steady(P: FloatArray, Y: FloatArray, P_steady: FloatArray, Y_steady: FloatArray) -> bool:
    """Every run's state equals the steady one to :data:`STEADY_RTOL` of its size."""
    size = float(np.abs(P_steady).max(initial=0.0)) + float(np.abs(Y_steady).max(initial=0.0))
    gap = float(np.abs(P - P_steady).max(initial=0.0)) + float(
        np.abs(Y - Y_steady).max(initial=0.0)
    )
    return gap <= STEADY_RTOL * size


def _run_lengths(flags: BoolArray) -> np.ndarray[tuple[int], np.dtype[np.intp]]:
    """For each index, how many consecutive True values start there."""
    index = np.arange(flags.shape[0])
    next_gap = np.minimum.accumulate(np.where(flags, flags.shape[0], index)[::-1])[::-1]
    return np.asarray(next_gap - index)
