"""The 3-OM recursion of a scalar model (``n = p = g = 1``, one parameter each in Q and R).

The general kernels (:mod:`._threeom_kernels`) multiply stacks of 1 x 1 and 2 x 2
matrices, where numpy's per-call overhead is all the cost. Here the same arithmetic (equal
products formed once) runs on plain numbers: on ``(M,)`` arrays for a batch (one numpy
call per scalar operation for all runs) and on Python floats for a few runs (no numpy
call at all). The results agree with the general path to rounding (about 1e-15).

Divergence keeps the general path's semantics exactly: a cheap conservative test per
step; the runs it does not clear are stepped again by the general kernels, which decide
and say why. A run the kernels flag keeps its numbers from before that step for the rest
of the log, as there. A missing sample (NaN) is skipped as in the kernels: zero gain, no
increment, only the time update.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any, NamedTuple

import numpy as np

from .._linalg import FloatArray
from ._threeom_kernels import (
    Facts,
    NoMoments,
    Problem,
    RunOutput,
    SlideMoments,
    State,
    Step,
    advance,
    reasons_of,
)

__all__ = ["FEW_RUNS", "Constants", "applies", "run_scalar"]

#: Up to this many runs the recursion loops over Python floats; above, over run arrays.
FEW_RUNS = 16

LOG_2PI = float(np.log(2 * np.pi))

# The carried numbers: x, Px, Pxt (2), Pt (00, 01, 11), moments (2), theta (2), R, dR.
Numbers = tuple[Any, ...]


class Ops(NamedTuple):
    """The elementary functions of one number type (Python floats or numpy arrays)."""

    exp: Callable[[Any], Any]
    log: Callable[[Any], Any]
    isfinite: Callable[[Any], Any]
    where: Callable[[Any, Any, Any], Any]


def _pick(condition: bool, yes: float, no: float) -> float:
    """``np.where`` of one number."""
    return yes if condition else no


FLOATS = Ops(math.exp, math.log, math.isfinite, _pick)
ARRAYS = Ops(np.exp, np.log, np.isfinite, np.where)

#: The smallest S whose inverse is finite (the kernels flag smaller ones through their sign).
TINY = float(np.finfo(np.float64).tiny)


class Constants(NamedTuple):
    """The model, parametrisation and variant as numbers (unpacked once per step)."""

    F: float
    H: float
    G: float
    hGG: float  # ||H||^2 G^2 with a margin below 1 (the runaway test stays conservative)
    chol_Q: bool  # log-Cholesky Q (else offset + exp(theta) basis)
    chol_R: bool
    offset_Q: float
    basis_Q: float
    offset_R: float
    basis_R: float
    Qt: tuple[float, float, float] | None  # random walk of P_theta: 00, 01, 11 (None: zero)
    third: bool  # carries third moments (3-OM and the slide variant)
    quadratic: bool  # the quadratic innovation term (3-OM)
    inputs: bool  # known inputs (B u, D u)


def applies(problem: Problem, freeze: bool) -> bool:
    """Whether this path computes ``problem`` (else the general kernels do)."""
    model = problem.model
    shapes = (model.F.shape, model.H.shape, model.G.shape)
    return bool(
        not freeze
        and not problem.linear
        and not model.is_time_varying
        and all(shape == (1, 1) for shape in shapes)
        and problem.param_Q.n_parameters == 1
        and problem.param_R.n_parameters == 1
    )


def _constants(problem: Problem, facts: Facts) -> Constants:
    model, (sQ, sR) = problem.model, (facts.Q.param.structure, facts.R.param.structure)
    Qt = problem.Q_theta
    return Constants(
        F=float(model.F[0, 0]),
        H=float(model.H[0, 0]),
        G=float(model.G[0, 0]),
        hGG=float(facts.h2 or 0.0) * float(model.G[0, 0]) ** 2 * (1.0 + 1e-12),
        chol_Q=sQ.kind == "full",
        chol_R=sR.kind == "full",
        offset_Q=float(sQ.offset[0, 0]),
        basis_Q=float(sQ.basis[0, 0, 0]),
        offset_R=float(sR.offset[0, 0]),
        basis_R=float(sR.basis[0, 0, 0]),
        Qt=(float(Qt[0, 0]), float(Qt[0, 1]), float(Qt[1, 1])) if np.any(Qt) else None,
        third=not isinstance(problem.variant, NoMoments),
        quadratic=not isinstance(problem.variant, (NoMoments, SlideMoments)),
        inputs=model.n_inputs > 0,
    )


def _lean(
    s: Numbers, z: Any, bu: Any, du: Any, band: Any, c: Constants, ops: Ops, seen: Any = None
) -> tuple[Any, ...]:
    """One step of the kernels' arithmetic on numbers (Python floats or ``(M,)`` arrays),
    equal products formed once: the predicted numbers, ``S``, the log-likelihood term, the
    trajectory entries and a conservative "surely fine" test. On floats, an overflow or a
    zero raises ArithmeticError or ValueError where the kernels would produce inf or NaN.

    ``seen`` (a bool, or ``(M,)`` bools; None for a gap-free log) marks a measured
    sample; a missing one gets ``S^-1 = 0`` and a zero innovation, as in the kernels:
    zero gain, no increment, only the time update."""
    x, Px, X0, X1, P00, P01, P11, M0, M1, t0, t1, R, dR = s
    F, h, G, hGG, chol_Q, chol_R, oQ, bQ, oR, bR, Qt, third, quad, inputs = c
    exp, log, isfinite, where = ops
    e = z - x * h - du if inputs else z - x * h
    S = h * Px * h + R
    Si = 1.0 / S
    if seen is not None:
        e, Si = where(seen, e, 0.0), where(seen, Si, 0.0)
    K, Sie = Px * h * Si, Si * e
    A, KS = 1.0 - K * h, K * Sie
    loglik = -0.5 * (log(S) + e * Sie + LOG_2PI)  # S > 0 whenever the step is kept
    if seen is not None:
        loglik = where(seen, loglik, 0.0)
    C0, C1 = X0 * h, X1 * h
    d0, d1, C0S = C0 * Sie, C1 * Sie, C0 * Si
    f00, f01, f11 = C0S * C0, C0S * C1, C1 * Si * C1
    if third:
        N0, N1 = P01 * dR, P11 * dR
        G0, G1 = h * M0 * h + N0, h * M1 * h + N1
        if quad:
            T0, T1 = Si * G0, Si * G1
            d0, d1 = d0 + 0.5 * (Sie * G0 * Sie - T0), d1 + 0.5 * (Sie * G1 * Sie - T1)
            f00, f01, f11 = f00 + 0.5 * (T0 * T0), f01 + 0.5 * (T0 * T1), f11 + 0.5 * (T1 * T1)
        drive = Sie * h
        X0, X1 = A * (X0 + M0 * drive) - KS * N0, A * (X1 + M1 * drive) - KS * N1
        M0, M1 = A * M0 * A + K * N0 * K, A * M1 * A + K * N1 * K
    else:
        X0, X1 = A * X0, A * X1
    x, Px = x + K * e, A * Px * A + K * R * K
    P00, P01, P11, t0, t1 = P00 - f00, P01 - f01, P11 - f11, t0 + d0, t1 + d1
    upd = (t0, t1, P00, P01, P11)
    # log-Cholesky of 1 x 1: L L = exp(theta) = LE + LE; else offset + exp(theta) basis
    Q = dQ = exp(t0) if chol_Q else exp(t0) * bQ
    R = dR = exp(t1) if chol_R else exp(t1) * bR
    if not chol_Q:
        Q = oQ + dQ
    if not chol_R:
        R = oR + dR
    if third:
        GdQG = G * dQ * G
        M0, M1 = F * M0 * F + P00 * GdQG, F * M1 * F + P01 * GdQG
    if Qt is not None:
        P00, P01, P11 = P00 + Qt[0], P01 + Qt[1], P11 + Qt[2]
    Pp, x = F * Px * F + G * Q * G, x * F + bu if inputs else x * F
    new = (x, Pp, F * X0, F * X1, P00, P01, P11, M0, M1, t0, t1, R, dR)
    # finite, S invertible, P_theta positive definite, no runaway: NaN fails every test,
    # an infinite P01, Q or R one of the comparisons
    fine = isfinite(t0 + t1 + P00 + P11 + Pp + S) & (S >= TINY) & (P00 > 0.0)
    fine = fine & (P00 * P11 > P01 * P01) & (R <= band) & (hGG * Q <= band)
    return new, S, loglik, upd, fine


def _numbers(state: State) -> Numbers:
    """The general state as ``(M,)`` arrays."""
    return (
        state.x[:, 0],
        state.Px[:, 0, 0],
        state.Pxt[:, 0, 0],
        state.Pxt[:, 0, 1],
        state.Pt[:, 0, 0],
        state.Pt[:, 0, 1],
        state.Pt[:, 1, 1],
        state.moments[:, 0, 0, 0],
        state.moments[:, 1, 0, 0],
        state.theta[:, 0],
        state.theta[:, 1],
        state.R[:, 0, 0],
        state.dR[:, 0, 0, 0],
    )


def _state(s: Numbers) -> State:
    """``(M,)`` arrays (or floats, one run) as the general state."""
    x, Px, X0, X1, P00, P01, P11, M0, M1, t0, t1, R, dR = (np.atleast_1d(a) for a in s)
    return State(
        x=x[:, None],
        Px=Px[:, None, None],
        Pxt=np.stack([X0, X1], axis=-1)[:, None, :],
        Pt=np.stack([np.stack([P00, P01], -1), np.stack([P01, P11], -1)], -2),
        moments=np.stack([M0, M1], axis=-1)[:, :, None, None],
        theta=np.stack([t0, t1], axis=-1),
        R=R[:, None, None],
        dR=dR[:, None, None, None],
    )


class Exact(NamedTuple):
    """The general kernels' verdict on some runs at one step."""

    done: Step  # the step of those runs, by the general kernels
    bad: np.ndarray[Any, np.dtype[np.bool_]]
    reasons: list[str]


def _exact(problem: Problem, facts: Facts, rows: Any, before: State, step: int) -> Exact:
    """Step ``rows`` (their state ``before``) with the general kernels and test them."""
    observed = None if problem.observed is None else problem.observed[rows]
    sub = replace(problem, z=problem.z[rows], u=problem.u[rows], observed=observed)
    sub_facts = facts.at(rows)
    done = advance(sub, sub_facts, before, step, False)
    bad = np.asarray(done.bad, dtype=bool)
    return Exact(done, bad, reasons_of(done, np.nonzero(bad)[0], sub_facts))


class Log(NamedTuple):
    """What the drivers accumulate over the steps."""

    loglik: FloatArray
    diverged_at: np.ndarray[Any, np.dtype[np.int64]]
    reasons: list[str]
    trajectory: list[Any] | None  # per step: theta0, theta1, P00, P01, P11 and who was alive


def _log(runs: int, keep_trajectory: bool) -> Log:
    empty: list[Any] | None = [] if keep_trajectory else None
    return Log(np.zeros(runs), np.full(runs, -1, dtype=np.int64), [""] * runs, empty)


def _seen(problem: Problem) -> Any:
    """Which samples were measured, ``(N, M)`` bools (None for gap-free logs)."""
    return None if problem.observed is None else np.ascontiguousarray(problem.observed[:, :, 0].T)


def _inputs(problem: Problem) -> tuple[Any, Any]:
    """``B u`` and ``D u`` of every step as ``(N, M)`` arrays (zero without inputs)."""
    model, u = problem.model, problem.u
    if model.n_inputs == 0:
        return np.zeros(problem.z.shape[1::-1]), np.zeros(problem.z.shape[1::-1])
    return (u @ model.B.T)[:, :, 0].T, (u @ model.D.T)[:, :, 0].T


def _take_exact(
    step_out: tuple[Any, ...], rows: Any, verdict: Exact
) -> tuple[Numbers, Any, tuple[Any, ...]]:
    """The kernels' numbers for ``rows`` in one step's arrays (new, log-likelihood, trajectory)."""
    new, loglik, upd = (tuple(np.array(a) for a in part) for part in step_out)
    done = verdict.done
    for target, value in zip(new, _numbers(done.predicted), strict=True):
        target[rows] = value
    loglik[0][rows] = done.inc.loglik
    theta, Pt = done.updated.theta, done.updated.Pt
    for target, value in zip(
        upd, (theta[:, 0], theta[:, 1], Pt[:, 0, 0], Pt[:, 0, 1], Pt[:, 1, 1]), strict=True
    ):
        target[rows] = value
    return new, loglik[0], upd


def _run_arrays(problem: Problem, state: State, facts: Facts, log: Log) -> tuple[Numbers, Any]:
    """The recursion on ``(M,)`` arrays, one numpy call per operation for all runs; the
    runs the cheap test does not clear take the kernels' numbers for that step."""
    c = _constants(problem, facts)
    s = tuple(np.array(a) for a in _numbers(state))
    zt = np.ascontiguousarray(problem.z[:, :, 0].T)
    seen = _seen(problem)
    bu, du = _inputs(problem)
    n_samples = zt.shape[0]
    alive = np.ones(zt.shape[1], dtype=bool)
    some_dead, S_last = False, None
    for step in range(n_samples):
        with np.errstate(all="ignore"):
            data = (zt[step], bu[step], du[step], facts.band)
            measured = None if seen is None else seen[step]
            new, _, loglik, upd, ok = _lean(s, *data, c, ARRAYS, measured)
        verdict = None
        if not (ok | ~alive if some_dead else ok).all():  # one reduction on the usual step
            rows = np.nonzero(~ok & alive)[0]
            verdict = _exact(problem, facts, rows, _state(tuple(a[rows] for a in s)), step)
            new, loglik, upd = _take_exact((new, (loglik,), upd), rows, verdict)
        log.loglik[:] += np.where(alive, loglik, 0.0) if some_dead else loglik
        if log.trajectory is not None:
            log.trajectory.append((upd, alive.copy() if some_dead else None))
        if verdict is not None and verdict.bad.any():
            bad_rows = rows[verdict.bad]
            log.diverged_at[bad_rows] = step
            for r, text in zip(bad_rows, verdict.reasons, strict=True):
                log.reasons[r] = text
            alive[bad_rows], some_dead = False, True
        if some_dead:  # a diverged run stays at its last good numbers (as in the kernels)
            new = tuple(np.where(alive, a, b) for a, b in zip(new, s, strict=True))
        if step == n_samples - 1:
            S_last = np.where(alive, c.H * s[1] * c.H + s[11], np.nan)
        s = new
    return s, S_last


def _float_step(
    problem: Problem, facts: Facts, c: Constants, s: Numbers, data: tuple[Any, ...], at: Any
) -> tuple[Numbers, float, tuple[float, ...], str | None]:
    """One step of one live run (``at`` = run, step) on floats: the predicted numbers, the
    log-likelihood term, the trajectory entries and, if it just diverged, why (``data``:
    the sample, ``B u``, ``D u``, the band and whether it was measured, None: gap-free)."""
    r, step = at
    try:
        z, bu, du, band, seen = data
        new, _, loglik, upd, ok = _lean(s, z, bu, du, band, c, FLOATS, seen)
    except (ArithmeticError, ValueError):  # overflow or a zero: the kernels give inf/NaN
        new, ok = None, False
    if new is not None and ok:
        return new, loglik, upd, None
    verdict = _exact(problem, facts, np.array([r]), _state(s), step)
    done = verdict.done
    new = tuple(float(a[0]) for a in _numbers(done.predicted))
    theta, Pt = done.updated.theta[0], done.updated.Pt[0]
    upd = (theta[0], theta[1], Pt[0, 0], Pt[0, 1], Pt[1, 1])
    why = verdict.reasons[0] if verdict.bad[0] else None
    return new, float(done.inc.loglik[0]), upd, why


def _stretch(
    s: Numbers, data: Any, c: Constants, start: int, log: Log
) -> tuple[Numbers, int, float]:
    """One live run's steps from ``start`` while each is surely fine: the numbers, the step
    that was not (or the number of steps) and the innovation covariance of the last done."""
    z, bu, du, band, seen = data
    total, trajectory, S_end = 0.0, log.trajectory, math.nan
    step = start
    try:
        for step in range(start, len(z)):
            measured = None if seen is None else seen[step]
            new, S, loglik, upd, ok = _lean(
                s, z[step], bu[step], du[step], band, c, FLOATS, measured
            )
            if not ok:
                break
            total += loglik
            if trajectory is not None:
                trajectory.append((upd, None))
            s, S_end = new, S
        else:
            step = len(z)
    except (ArithmeticError, ValueError):
        pass
    log.loglik[0] += total
    return s, step, S_end


def _run_one(problem: Problem, state: State, facts: Facts, log: Log) -> tuple[Numbers, Any]:
    """One run on Python floats: stretches of surely fine steps, and the kernels' verdict
    on the others."""
    c = _constants(problem, facts)
    s = tuple(float(a[0]) for a in _numbers(state))
    bu, du = (a[:, 0].tolist() for a in _inputs(problem))
    z = problem.z[0, :, 0].tolist()
    seen = _seen(problem)
    seen = None if seen is None else seen[:, 0].tolist()
    data, n_samples, step = (z, bu, du, float(facts.band[0]), seen), len(z), 0
    alive, S_end = True, math.nan
    while step < n_samples:
        s, step, S_end = _stretch(s, data, c, step, log)
        if step == n_samples:
            break
        before, S_end = s, c.H * s[1] * c.H + s[11]
        one = (z[step], bu[step], du[step], data[3], None if seen is None else seen[step])
        s, loglik, upd, why = _float_step(problem, facts, c, s, one, (0, step))
        if log.trajectory is not None:
            log.trajectory.append((upd, None))
        log.loglik[0] += loglik
        if why is not None:  # the run keeps its numbers from before this step
            log.diverged_at[0], log.reasons[0], alive, s = step, why, False, before
            if log.trajectory is not None:
                log.trajectory.extend(((math.nan,) * 5, None) for _ in range(step + 1, n_samples))
            break
        step += 1
    return tuple(np.array([v], dtype=np.float64) for v in s), [S_end if alive else math.nan]


def _lockstep(
    problem: Problem, facts: Facts, c: Constants, states: list[Numbers], data: Any, at: Any
) -> tuple[list[Any], list[tuple[int, str]]]:
    """Step every live run once (``at`` = step, alive flags, log): each run's numbers and
    trajectory entries, and the runs that just diverged with why."""
    step, alive, log = at
    z, bu, du, band, seen = data
    fresh: list[tuple[int, str]] = []
    steps: list[tuple[Numbers, tuple[float, ...]]] = []
    for r, s in enumerate(states):
        if not alive[r]:  # a diverged run stays at its last good numbers
            steps.append((s, (math.nan,) * 5))
            continue
        one = (
            z[r][step],
            bu[r][step],
            du[r][step],
            band[r],
            None if seen is None else seen[r][step],
        )
        new, loglik, upd, why = _float_step(problem, facts, c, s, one, (r, step))
        log.loglik[r] += loglik
        if why is not None:
            fresh.append((r, why))
        steps.append((new, upd))
    if log.trajectory is not None:
        upd_all = np.array([u for _, u in steps], dtype=np.float64).T
        log.trajectory.append((tuple(upd_all), None if all(alive) else np.array(alive)))
    return steps, fresh


def _run_floats(problem: Problem, state: State, facts: Facts, log: Log) -> tuple[Numbers, Any]:
    """A few runs over Python floats, in lockstep (a diverged run keeps its numbers from
    before the step that diverged, as in the kernels)."""
    c = _constants(problem, facts)
    runs, n_samples, _ = problem.z.shape
    states = [tuple(float(a[r]) for a in _numbers(state)) for r in range(runs)]
    bu, du = (a.T.tolist() for a in _inputs(problem))
    seen = None if problem.observed is None else problem.observed[:, :, 0].tolist()
    data = (problem.z[:, :, 0].tolist(), bu, du, facts.band.tolist(), seen)
    alive, last = [True] * runs, states
    for step in range(n_samples):
        steps, fresh = _lockstep(problem, facts, c, states, data, (step, alive, log))
        for r, why in fresh:
            log.diverged_at[r], log.reasons[r], alive[r] = step, why, False
        last = states
        states = [steps[r][0] if alive[r] else states[r] for r in range(runs)]
    S_last = [c.H * s[1] * c.H + s[11] if alive[r] else math.nan for r, s in enumerate(last)]
    return tuple(np.array(col, dtype=np.float64) for col in zip(*states, strict=True)), S_last


def _output(s: Numbers, S_last: Any, log: Log, n_samples: int) -> RunOutput:
    """The drivers' numbers as the kernels' output."""
    t0, t1, P00, P01, P11 = (np.asarray(s[i], dtype=np.float64) for i in (9, 10, 4, 5, 6))
    runs = t0.shape[0]
    traj_theta = traj_P = None
    if log.trajectory is not None:
        cols = np.full((5, runs, n_samples), np.nan)
        for step, (upd, alive) in enumerate(log.trajectory):
            mask = slice(None) if alive is None else alive
            for i, value in enumerate(upd):
                cols[i, mask, step] = np.atleast_1d(value)[mask]
        traj_theta = np.stack([cols[0], cols[1]], axis=-1)
        traj_P = np.stack([np.stack([cols[2], cols[3]], -1), np.stack([cols[3], cols[4]], -1)], -2)
    return RunOutput(
        theta=np.stack([t0, t1], axis=-1),
        P_theta=np.stack([np.stack([P00, P01], -1), np.stack([P01, P11], -1)], -2),
        score=np.zeros((runs, 2)),
        loglik=log.loglik,
        diverged_at=log.diverged_at,
        reasons=log.reasons,
        trajectory_theta=traj_theta,
        trajectory_P=traj_P,
        innovation_covariance=np.asarray(S_last, dtype=np.float64).reshape(runs, 1, 1),
    )


def run_scalar(
    problem: Problem, state: State, *, freeze: bool = False, keep_trajectory: bool = False
) -> RunOutput | None:
    """The recursion of a scalar model, or None when :func:`applies` says no.

    Parameters
    ----------
    problem : Problem
        The validated problem (as for :func:`run_recursion`).
    state : State
        Its initial state.
    freeze : bool, default False
        Frozen theta (the score of :func:`frozen_score`): left to the general kernels.
    keep_trajectory : bool, default False
        Keep theta and P_theta after every measurement.

    Returns
    -------
    RunOutput or None
        What :func:`run_recursion` returns, to rounding.
    """
    if not applies(problem, freeze):
        return None
    facts = Facts.of(problem)
    runs, n_samples, _ = problem.z.shape
    log = _log(runs, keep_trajectory)
    driver = _run_one if runs == 1 else _run_floats if runs <= FEW_RUNS else _run_arrays
    s, S_last = driver(problem, state, facts, log)
    return _output(s, S_last, log, n_samples)
