"""Maximum likelihood of a nonlinear filter's own innovations: scoring, curvature, flatness.

The objective is the prediction-error log-likelihood of the user's filter (UKF or
EKF) as a function of the free parameters ``theta`` of ``Q`` and ``R`` in log
coordinates (log-variances, log-Cholesky factors; :class:`MatrixParametrisation`):

    l(theta) = sum_k -1/2 (log det S_k + y_k^T S_k^-1 y_k + p_k log 2 pi).

Each evaluation is a filter pass; the passes dominate, so the search uses as few as
it can. **Fisher scoring with finite-difference sensitivities**: one pass at
``theta`` and one at each ``theta + h e_j`` give the per-step derivatives
``dy_k/dtheta_j``, ``dS_k/dtheta_j`` (forward differences), from which both the
score

    g_j = sum_k -1/2 tr(S^-1 dS_j) + 1/2 y^T S^-1 dS_j S^-1 y - y^T S^-1 dy_j

and the expected (Fisher) information

    I_ij = sum_k 1/2 tr(S^-1 dS_i S^-1 dS_j) + dy_i^T S^-1 dy_j

follow, so a Gauss-Newton step ``I^-1 g`` costs ``k + 1`` passes and converges in
a handful of iterations (L-BFGS-B on the same differences needs ``k + 1`` passes per
gradient and many more gradients). With a vectorised pass the step's trial point
and its ``k`` perturbations run as one batch: one pass per iteration.

Standard errors come from the observed information: the negative Hessian of
``l`` by central second differences in ``theta`` (``1 + k + k^2`` evaluations, one
batched pass when vectorised), mapped to the entries of ``Q`` and ``R`` by the delta
method. A direction of ``theta`` along which the curvature vanishes (relative to the
others, after scaling to unit diagonal) is reported as the linear identifiability
test reports an invisible direction, with a :class:`FlatLikelihoodWarning`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .._linalg import FloatArray
from .._model import ResolvedStructure
from .._nonlinear_pass import ObservedSteps, PassOutput
from .._parametrisation import MatrixParametrisation
from .._result import BoolArray, IdentifiabilityReport
from .mle import _log_coordinates, _log_parametrisation

__all__ = [
    "FLAT_RTOL",
    "Fit",
    "NonlinearProblem",
    "at_zero",
    "curvature",
    "flatness_report",
    "maximise",
]

#: Forward-difference step of the sensitivities (log coordinates; relative otherwise).
SENSITIVITY_STEP = 1e-5
#: Step of the second differences that give the observed information.
HESSIAN_STEP = 1e-3
#: A scaled-information eigenvalue below this share of the largest is a flat direction.
FLAT_RTOL = 1e-6
#: Longest scoring step in a log coordinate (a factor e^2 on a variance).
MAX_LOG_STEP = 2.0
#: Most step halvings of the line search.
MAX_HALVINGS = 12

PassFunction = Callable[[FloatArray, FloatArray, np.ndarray], PassOutput]


@dataclass
class NonlinearProblem:
    """The likelihood of ``n_runs`` logs as a function of ``theta``.

    ``passes(Q, R, runs)`` runs the filter for ``M`` parameter sets (``Q`` ``(M, n, n)``
    in the filter's coordinates, ``R`` ``(M, p, p)``) over the logs ``runs`` ``(M,)``;
    ``batched`` says whether one call is one pass (vectorised) or ``M`` passes.
    """

    passes: PassFunction
    structure: ResolvedStructure
    noise_input: FloatArray
    steps: ObservedSteps
    batched: bool
    param_Q: MatrixParametrisation = field(init=False)
    param_R: MatrixParametrisation = field(init=False)
    n_passes: int = 0
    n_evaluations: int = 0

    def __post_init__(self) -> None:
        self.param_Q = _log_parametrisation(self.structure.Q, "Q")
        self.param_R = _log_parametrisation(self.structure.R, "R")

    @property
    def k(self) -> int:
        """Free parameters."""
        return self.structure.n_parameters

    @property
    def kq(self) -> int:
        """Free parameters of ``Q``."""
        return self.structure.Q.n_parameters

    @property
    def is_log(self) -> BoolArray:
        """Which coordinates are logarithms of variances."""
        return np.concatenate(
            [
                self.param_Q.facts()[0] & (self.param_Q.kind == "log"),
                self.param_R.facts()[0] & (self.param_R.kind == "log"),
            ]
        )

    def matrices(self, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``Q`` (noise coordinates) and ``R`` of ``theta`` ``(..., k)``."""
        with np.errstate(over="ignore", invalid="ignore"):
            Qw = self.param_Q.evaluate(theta[..., : self.kq])[0]
            R = self.param_R.evaluate(theta[..., self.kq :])[0]
        return Qw, R

    def theta_of(self, Qw: FloatArray, R: FloatArray) -> FloatArray:
        """Log coordinates of ``(r, g, g)``, ``(r, p, p)`` covariances (floored like
        :meth:`MatrixParametrisation.initial`)."""
        parts = []
        for param, M in ((self.param_Q, Qw), (self.param_R, R)):
            if param.n_parameters == 0:
                parts.append(np.zeros((M.shape[0], 0)))
            elif param.kind == "linear":
                parts.append(param.structure.parameters(M))
            else:
                parts.append(_log_coordinates(param, 0.5 * (M + np.swapaxes(M, 1, 2))))
        return np.concatenate(parts, axis=1)

    def evaluate(self, theta: FloatArray, runs: np.ndarray) -> PassOutput:
        """One (batched) evaluation of the parameter sets ``theta`` ``(M, k)`` on ``runs``."""
        Qw, R = self.matrices(theta)
        G = self.noise_input
        Q = G @ Qw @ G.T
        self.n_passes += 1 if self.batched else theta.shape[0]
        self.n_evaluations += theta.shape[0]
        return self.passes(Q, R, runs)

    def entries(self, theta: FloatArray) -> FloatArray:
        """The free entries of ``Q`` and ``R`` (linear coordinates) of ``theta`` ``(r, k)``."""
        Qw, R = self.matrices(theta)
        return np.concatenate(
            [self.structure.Q.parameters(Qw), self.structure.R.parameters(R)], axis=1
        )

    def jacobian(self, theta: FloatArray) -> FloatArray:
        """``d entries_i / d theta_j`` ``(r, k, k)`` (the delta method's map)."""
        r, k = theta.shape
        jac = np.zeros((r, k, k))
        for param, part in ((self.param_Q, slice(0, self.kq)), (self.param_R, slice(self.kq, k))):
            if param.n_parameters:
                dM = param.evaluate(theta[:, part])[1]  # (r, k_part, m, m)
                jac[:, part, part] = np.swapaxes(param.structure.parameters(dM), 1, 2)
        return jac


def _steps(problem: NonlinearProblem, theta: FloatArray, base: float) -> FloatArray:
    """Difference steps ``(r, k)``: ``base`` in log coordinates; otherwise ``base`` times the
    coordinate's size, at least its matrix's (a Cholesky entry: the largest standard
    deviation; a linear entry: the largest variance)."""
    Qw, R = problem.matrices(theta)
    sizes = []
    for param, M in ((problem.param_Q, Qw), (problem.param_R, R)):
        top = np.abs(np.diagonal(M, axis1=-2, axis2=-1)).max(axis=-1, initial=0.0)
        unit = np.sqrt(top) if param.kind == "log" else top
        sizes.append(np.repeat(unit[:, None], param.n_parameters, axis=1))
    unit = np.maximum(np.concatenate(sizes, axis=1), 1e-300)
    size = np.maximum(np.abs(theta), unit)
    return np.where(problem.is_log, base, base * size)


def _sensitivities(
    base: PassOutput, moved: PassOutput, h: FloatArray, steps: ObservedSteps
) -> tuple[FloatArray, FloatArray]:
    """Score ``(r, k)`` and Fisher information ``(r, k, k)`` from a pass at ``theta``
    (``r`` sets) and at ``theta + h_j e_j`` (``r k`` sets, run-major)."""
    r, k = h.shape
    g = np.zeros((r, k))
    info = np.zeros((r, k, k))
    e0, S0 = base.innovations, base.covariances
    e1 = moved.innovations.reshape(r, k, *e0.shape[1:])
    S1 = moved.covariances.reshape(r, k, *S0.shape[1:])
    for o, rows in steps.groups:
        y = e0[:, rows][:, :, o]  # (r, T, q)
        S = S0[:, rows][:, :, o[:, None], o[None, :]]
        dy = (e1[:, :, rows][:, :, :, o] - y[:, None]) / h[:, :, None, None]
        dS = (S1[:, :, rows][:, :, :, o[:, None], o[None, :]] - S[:, None]) / h[
            :, :, None, None, None
        ]
        Si = np.linalg.inv(S)
        a = np.einsum("rtij,rtj->rti", Si, y)
        SidS = np.einsum("rtij,rktjl->rktil", Si, dS)
        g += (
            -0.5 * np.einsum("rktii->rk", SidS)
            + 0.5 * np.einsum("rti,rktij,rtj->rk", a, dS, a)
            - np.einsum("rti,rkti->rk", a, dy)
        )
        info += 0.5 * np.einsum("rktij,rltji->rkl", SidS, SidS) + np.einsum(
            "rkti,rtij,rltj->rkl", dy, Si, dy
        )
    return g, 0.5 * (info + np.swapaxes(info, 1, 2))


#: Scoring ignores directions whose scaled information is below this share of the largest.
PSEUDO_INVERSE_RTOL = 1e-9


def _direction(info: FloatArray, g: FloatArray) -> FloatArray:
    """``I^+ g``: the scoring step, with the information scaled to unit diagonal and its
    near-null directions (a flat likelihood) left out, so that no step is taken along them."""
    d = np.sqrt(np.maximum(np.diagonal(info, axis1=1, axis2=2), 1e-300))
    scaled = info / (d[:, :, None] * d[:, None, :])
    w, v = np.linalg.eigh(scaled)
    top = np.abs(w).max(axis=1, keepdims=True)
    keep = w > PSEUDO_INVERSE_RTOL * top
    inverse_w = np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)
    step = np.einsum("rij,rj->ri", v, np.einsum("rji,rj->ri", v, g / d) * inverse_w)
    return np.asarray(step / d)


@dataclass
class Fit:
    """Where the search ended, per run."""

    theta: FloatArray
    log_likelihood: FloatArray
    score: FloatArray
    fisher: FloatArray
    converged: BoolArray
    iterations: np.ndarray
    last: PassOutput | None = None  # the pass at theta (innovations of the fit)
    theta0: FloatArray | None = None  # where the search started


#: A log-variance this far (natural log) below its start, with no curvature, is at zero.
ZERO_DROP = float(np.log(1e4))


def at_zero(problem: NonlinearProblem, fit: Fit, information: FloatArray) -> BoolArray:
    """``(r, k)``: log-variances the search drove to (near) zero, where the likelihood is
    highest: more than :data:`ZERO_DROP` below their start and without curvature there
    (a variance's log has no minimum at zero, so its curvature vanishes with it)."""
    start = fit.theta if fit.theta0 is None else fit.theta0
    diag = np.abs(np.diagonal(information, axis1=1, axis2=2))
    top = np.nanmax(diag, axis=1, initial=0.0)[:, None]
    flat = ~(diag > FLAT_RTOL * top)
    return np.asarray(problem.is_log[None] & (fit.theta < start - ZERO_DROP) & flat)


def _perturbed(theta: FloatArray, h: FloatArray) -> FloatArray:
    """``theta + h_j e_j`` for every run and coordinate, run-major ``(r k, k)``."""
    r, k = theta.shape
    return (theta[:, None, :] + h[:, :, None] * np.eye(k)[None]).reshape(r * k, k)


def _take(out: PassOutput, index: np.ndarray) -> PassOutput:
    return PassOutput(
        out.log_likelihood[index],
        out.innovations[index],
        out.covariances[index],
        out.states[index],
    )


def maximise(
    problem: NonlinearProblem,
    theta: FloatArray,
    start: PassOutput,
    *,
    max_iterations: int = 50,
    tolerance: float = 1e-4,
) -> Fit:
    """Fisher scoring with a backtracking line search from ``theta`` ``(r, k)``, whose pass
    ``start`` is given, for every run at once (converged runs drop out).

    Stops when half the scoring decrement ``g^T I^-1 g / 2`` (the log-likelihood the
    step promises) is below ``tolerance``.
    """
    r, k = theta.shape
    theta = theta.copy()
    ll = start.log_likelihood.copy()
    base = start
    fit = Fit(
        theta,
        ll,
        np.zeros((r, k)),
        np.full((r, k, k), np.nan),
        np.zeros(r, dtype=bool),
        np.zeros(r, dtype=np.int64),
        start,
        theta.copy(),
    )
    pending: dict[int, PassOutput] = {}  # speculative perturbations of accepted points
    bases = [_take(base, np.array([i])) for i in range(r)]
    for _ in range(max_iterations):
        active = np.flatnonzero(~fit.converged)
        if active.size == 0:
            break
        h = _steps(problem, fit.theta[active], SENSITIVITY_STEP)
        have = [int(i) for i in active if int(i) in pending]
        need = np.array([int(i) for i in active if int(i) not in pending], dtype=np.intp)
        moved_parts: dict[int, PassOutput] = {i: pending.pop(i) for i in have}
        if need.size:
            hn = _steps(problem, fit.theta[need], SENSITIVITY_STEP)
            out = problem.evaluate(_perturbed(fit.theta[need], hn), np.repeat(need, k))
            for j, i in enumerate(need):
                moved_parts[int(i)] = _take(out, np.arange(j * k, (j + 1) * k))
        moved = _stack([moved_parts[int(i)] for i in active])
        based = _stack([bases[int(i)] for i in active])
        g, info = _sensitivities(based, moved, h, problem.steps)
        fit.score[active], fit.fisher[active] = g, info
        step = _direction(info, g)
        longest = np.abs(np.where(problem.is_log, step, 0.0)).max(axis=1, initial=0.0)
        step *= np.minimum(1.0, MAX_LOG_STEP / np.maximum(longest, 1e-300))[:, None]
        gain = 0.5 * np.einsum("rk,rk->r", step, g)
        fit.iterations[active] += 1
        done = gain < tolerance
        fit.converged[active[done]] = True
        moving = active[~done]
        if moving.size:
            _line_search(problem, fit, moving, step[~done], gain[~done], bases, pending)
    fit.last = _stack(bases)
    return fit


def _stack(parts: list[PassOutput]) -> PassOutput:
    return PassOutput(
        np.concatenate([p.log_likelihood for p in parts]),
        np.concatenate([p.innovations for p in parts]),
        np.concatenate([p.covariances for p in parts]),
        np.concatenate([p.states for p in parts]),
    )


def _line_search(
    problem: NonlinearProblem,
    fit: Fit,
    rows: np.ndarray,
    step: FloatArray,
    gain: FloatArray,
    bases: list[PassOutput],
    pending: dict[int, PassOutput],
) -> None:
    """Backtracking along each run's scoring step; a vectorised pass also evaluates the
    trial point's perturbations (used as the next sensitivities when it is accepted)."""
    k = problem.k
    length = np.ones(rows.size)
    todo = np.arange(rows.size)
    for _ in range(MAX_HALVINGS):
        trial = fit.theta[rows[todo]] + length[todo, None] * step[todo]
        runs = rows[todo]
        if problem.batched:
            h = _steps(problem, trial, SENSITIVITY_STEP)
            sets = np.concatenate([trial, _perturbed(trial, h)])
            out = problem.evaluate(sets, np.concatenate([runs, np.repeat(runs, k)]))
            head = _take(out, np.arange(runs.size))
        else:
            out = problem.evaluate(trial, runs)
            head = out
        ok = head.log_likelihood >= fit.log_likelihood[runs] + 1e-4 * length[todo] * 2 * gain[todo]
        for j in np.flatnonzero(ok):
            i = int(runs[j])
            fit.theta[i] = trial[j]
            fit.log_likelihood[i] = head.log_likelihood[j]
            bases[i] = _take(head, np.array([j]))
            if problem.batched:
                start = runs.size + j * k
                pending[i] = _take(out, np.arange(start, start + k))
        todo = todo[~ok]
        if todo.size == 0:
            return
        length[todo] *= 0.5
    fit.converged[rows[todo]] = True  # no ascent along the step: at the maximum to round-off


def curvature(problem: NonlinearProblem, fit: Fit) -> FloatArray:
    """Negative Hessian of the log-likelihood in ``theta`` ``(r, k, k)`` by central second
    differences (``f(+i+j)``, ``f(-i-j)``, ``f(+-i)``, ``f(0)``); NaN where a stencil point
    broke the filter."""
    theta = fit.theta
    r, k = theta.shape
    h = _steps(problem, theta, HESSIAN_STEP)
    pairs = [(i, j) for i in range(k) for j in range(i + 1, k)]
    eye = np.eye(k)
    sets = [theta]
    for i in range(k):
        sets += [theta + h[:, i, None] * eye[i], theta - h[:, i, None] * eye[i]]
    for i, j in pairs:
        both = h[:, i, None] * eye[i] + h[:, j, None] * eye[j]
        sets += [theta + both, theta - both]
    stacked = np.stack(sets, axis=1)  # (r, s, k)
    s = stacked.shape[1]
    out = problem.evaluate(stacked.reshape(r * s, k), np.repeat(np.arange(r), s))
    f = out.log_likelihood.reshape(r, s)
    f0 = f[:, 0]
    plus, minus = f[:, 1 : 2 * k + 1 : 2], f[:, 2 : 2 * k + 2 : 2]
    hess = np.zeros((r, k, k))
    idx = np.arange(k)
    hess[:, idx, idx] = (plus - 2 * f0[:, None] + minus) / h**2
    for n_pair, (i, j) in enumerate(pairs):
        fpp, fmm = f[:, 2 * k + 1 + 2 * n_pair], f[:, 2 * k + 2 + 2 * n_pair]
        value = (fpp - plus[:, i] - plus[:, j] + 2 * f0 - minus[:, i] - minus[:, j] + fmm) / (
            2 * h[:, i] * h[:, j]
        )
        hess[:, i, j] = hess[:, j, i] = value
    bad = ~np.all(np.isfinite(f), axis=1)
    hess[bad] = np.nan
    return -hess


def flatness_report(
    information: FloatArray, jacobian: FloatArray, names: tuple[str, ...]
) -> IdentifiabilityReport:
    """The curvature's rank test: the directions (in the entries of ``Q`` and ``R``) along
    which the likelihood is flat, as :class:`IdentifiabilityReport`.

    The information in ``theta`` (log coordinates, unitless) is scaled to unit diagonal so
    the test does not depend on the parameters' sizes; a coordinate whose own curvature is
    below :data:`FLAT_RTOL` of the largest has no effect (``negligible``), and eigenvalues
    of the scaled matrix below ``FLAT_RTOL`` of the largest (or negative: no maximum
    there) are flat directions, mapped to the entries by the Jacobian.
    """
    k = information.shape[0]
    if not np.all(np.isfinite(information)):
        return IdentifiabilityReport(
            False, 0, k, float("inf"), np.zeros(k), names, np.eye(k), FLAT_RTOL
        )
    diag = np.diag(information).copy()
    top = float(np.max(np.abs(diag), initial=0.0))
    negligible = diag <= FLAT_RTOL * top
    kept = np.flatnonzero(~negligible)
    null_theta = [np.eye(k)[:, i] for i in np.flatnonzero(negligible)]
    sing = np.zeros(k)
    rank = 0
    cond = float("inf")
    if kept.size:
        d = np.sqrt(diag[kept])
        scaled = information[np.ix_(kept, kept)] / np.outer(d, d)
        w, v = np.linalg.eigh(scaled)
        w_top = float(w[-1])
        flat = w <= FLAT_RTOL * w_top
        rank = int(np.count_nonzero(~flat))
        sing[: kept.size] = np.sqrt(np.maximum(w[::-1], 0.0))
        for col in np.flatnonzero(flat):
            direction = np.zeros(k)
            direction[kept] = v[:, col] / d
            null_theta.append(direction)
        if rank == k:
            cond = float(np.sqrt(w_top / w[0]))
    null = np.zeros((k, 0))
    if null_theta:
        mapped = jacobian @ np.stack(null_theta, axis=1)
        u, s, _ = np.linalg.svd(mapped, full_matrices=False)
        null = u[:, s > 1e-12 * max(float(s.max(initial=0.0)), 1e-300)]
    return IdentifiabilityReport(
        identifiable=not null_theta,
        rank=rank,
        n_parameters=k,
        condition_number=cond if k else 1.0,
        singular_values=np.sort(sing)[::-1],
        parameter_names=names,
        null_space=null,
        rtol=FLAT_RTOL,
        negligible=tuple(names[i] for i in np.flatnonzero(negligible)),
    )


def entry_covariance(
    information: FloatArray, jacobian: FloatArray, flat: bool
) -> tuple[FloatArray, FloatArray]:
    """Covariance ``J I^-1 J^T`` of the entries and their information ``J^-T I J^-1``
    (NaN when the likelihood is flat)."""
    k = information.shape[0]
    if flat or not np.all(np.isfinite(information)):
        return np.full((k, k), np.nan), np.full((k, k), np.nan)
    w, v = np.linalg.eigh(information)
    inverse = (v / w) @ v.T
    cov = jacobian @ inverse @ jacobian.T
    try:
        J_inv = np.linalg.inv(jacobian)
        info = J_inv.T @ information @ J_inv
    except np.linalg.LinAlgError:
        info = np.full((k, k), np.nan)
    return 0.5 * (cov + cov.T), 0.5 * (info + info.T)


def describe(report: IdentifiabilityReport) -> list[str]:
    """The flat directions (a parameter without effect is one of them), as readable lines."""
    return report.describe_null_space()
