"""Maximum likelihood (MLE): the exact Gaussian likelihood of the measurements.

The log-likelihood and its exact score come from one pass of the Kalman filter
with forward sensitivities (:mod:`filterpy_noisecov._likelihood`; constant gain
once the Riccati recursion has settled). It is maximised over the free
parameters of ``Q`` and ``R`` in log coordinates (log-variances, log-Cholesky
factors of full matrices; positive by construction) from the correlation
method's estimate: Fisher scoring with the steady-state expected information
that the same pass returns while far from the maximum (and to the end for long
logs), Newton's method with the Hessian from differences of the exact score
near the maximum of a short log, a line search, and all runs of a batch
stepped together. A variance whose maximum is at zero is reached exactly: once
the iterate heads there and the one-sided derivative at zero says the
likelihood falls, the variance is fixed at zero (``on_boundary``).

Uncertainty comes from the observed information (the negative Hessian of the
log-likelihood in the free entries of ``Q`` and ``R``; the expected one for
long logs); at a boundary the interval of that entry is one-sided.

References
----------
J. Durbin, S. J. Koopman, *Time Series Analysis by State Space Methods*, 2nd
ed., Oxford (2012), ch. 5 and 7 (the diffuse start, maximum likelihood, the score).
P. de Jong, "The diffuse Kalman filter", Annals of Statistics 19 (1991).
"""

from __future__ import annotations

import numbers
import warnings
from dataclasses import dataclass, replace
from typing import Any, Literal, NamedTuple, cast

import numpy as np
import scipy.optimize
import scipy.stats
from numpy.typing import ArrayLike

from .._arguments import as_initial_state, as_inputs
from .._batching import Batch
from .._likelihood import (
    RICCATI_TOLERANCE,
    LikelihoodPass,
    NoiseDerivatives,
    Start,
    diffuse_start,
    known_start,
    likelihood_pass,
    stationary_start,
)
from .._linalg import FloatArray, spectral_radius
from .._model import LinearModel, ResolvedStructure, check_model, resolve_noise_structure
from .._parametrisation import START_FLOOR, MatrixParametrisation
from .._result import BoolArray, MLEEstimate
from .._threads import blas_limited
from .._uncertainty import relative_standard_errors, warn_short_log
from .._validation import as_covariance, as_time_series, data_scale
from .._warnings import warn
from ..exceptions import (
    ConvergenceWarning,
    CovarianceError,
    DataError,
    IdentifiabilityError,
    ModelError,
    NoiseCovError,
    StartWarning,
)
from ._registry import (
    Data,
    Estimator,
    Options,
    cli_option,
    count_flag,
    documented,
    make_options,
    positive_flag,
    register,
)
from .cm import run_cm
from .threeom import require_identifiable

__all__ = [
    "MLE",
    "LikelihoodRatioTest",
    "MLEOptions",
    "estimate_mle",
    "likelihood_ratio_test",
    "log_likelihood",
    "run_mle",
]

Initialization = Literal["auto", "stationary", "diffuse", "known"]

#: Newton stops when the predicted gain of the log-likelihood per scalar measurement is below this.
DEFAULT_TOLERANCE = 1e-12
#: Relative step of the score differences that give the Hessian.
DIFFERENCE_STEP = 1e-5
#: A log-variance below this share of its scale, still falling, is tested for a zero maximum.
BOUNDARY_SHARE = 1e-3
#: Most halvings of a Newton step before the run falls back to a quasi-Newton search.
MAX_HALVINGS = 30


@dataclass(frozen=True)
class MLEOptions(Options):
    """Options of maximum likelihood.

    Parameters
    ----------
    P0 : (n, n) array_like, optional
        Covariance of the first state ``x[0|-1]`` around ``x0`` (then
        ``initialization="known"``).
    initialization : {"auto", "stationary", "diffuse", "known"}, default "auto"
        ``"stationary"``: the first state is drawn from the stationary
        distribution of the model, ``P0 = F P0 F^T + G Q G^T``, which depends
        on ``Q`` itself (statsmodels' default for a stationary model; needs a
        stable, time-invariant ``F``). ``"diffuse"``: the exact diffuse start
        of Durbin & Koopman for the modes with ``|lambda| >= 1`` (a flat prior,
        e.g. the level of a random walk) and the stationary start of the
        others. ``"known"``: from ``x0``, ``P0``. ``"auto"``: known when ``P0``
        is given, else stationary for a stable ``F`` and diffuse otherwise.
    start : {"cm", "guess"}, default "cm"
        ``"cm"``: Newton starts from the correlation method's estimate with
        the steady-state gain of ``Q0``, ``R0`` (without them: of a first CM
        pass), which is close to the maximum. ``"guess"``: from ``Q0``, ``R0``
        themselves (also where CM is not available: missing measurements, a
        time-varying model).
    max_iterations : int, default 50
        Most Newton iterations.
    tolerance : float, default 1e-12
        Newton stops when the predicted gain of the log-likelihood (half the
        Newton decrement) falls below this times the number of scalar
        measurements.
    riccati_tolerance : float, default 1e-12
        Relative change of the filter covariance and its derivatives between
        two steps below which the constant gain is used for the rest of the log
        (0: never).
    """

    P0: ArrayLike | None = None
    initialization: Initialization = "auto"
    start: Literal["cm", "guess"] = "cm"
    max_iterations: int = cli_option(50, count_flag(1), "most Newton iterations (50)")
    tolerance: float = cli_option(
        DEFAULT_TOLERANCE,
        positive_flag,
        "Newton stops below this log-likelihood gain per value (1e-12)",
    )
    riccati_tolerance: float = RICCATI_TOLERANCE


class _Problem:
    """The likelihood of a batch of logs as a function of the log coordinates ``theta``."""

    def __init__(
        self,
        model: LinearModel,
        z: FloatArray,
        u: FloatArray,
        x0: FloatArray,
        start: tuple[str, FloatArray | None],
        structure: ResolvedStructure,
        riccati_tolerance: float,
    ) -> None:
        self.model, self.z, self.u, self.x0 = model, z, u, x0
        self.initialization, self.P0 = start
        self.first_error = _first_error(model, z, u, x0)
        self.structure = structure
        self.param_Q = _log_parametrisation(structure.Q, "Q")
        self.param_R = _log_parametrisation(structure.R, "R")
        self.facts = (self.param_Q.facts(), self.param_R.facts())
        self.kq = structure.Q.n_parameters
        self.k = structure.n_parameters
        self.tolerance = riccati_tolerance
        self.n_evaluations = 0
        logs = np.concatenate([self.facts[0][0], self.facts[1][0]])
        #: Log coordinates that may reach zero exactly (their Jacobian at zero is linear).
        self.can_vanish = logs & np.concatenate(
            [
                np.full(self.kq, _vanishes_linearly(self.param_Q)),
                np.full(self.k - self.kq, _vanishes_linearly(self.param_R)),
            ]
        )
        self.is_log = logs & (np.array([p.kind for p in self._params()]) == "log")

    def _params(self) -> list[MatrixParametrisation]:
        return [self.param_Q] * self.kq + [self.param_R] * (self.k - self.kq)

    def matrices(self, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``Q``, ``R`` of each row of ``theta``."""
        Q = self.param_Q.evaluate_with(theta[:, : self.kq], *self.facts[0])[0]
        R = self.param_R.evaluate_with(theta[:, self.kq :], *self.facts[1])[0]
        return Q, R

    def noise(self, theta: FloatArray, linear: BoolArray | None = None) -> NoiseDerivatives:
        """``Q``, ``R`` and their Jacobians; columns in ``linear`` (a ``(runs, k)`` mask) are
        derivatives in the variance itself, not its logarithm (for the test at zero)."""
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            Q, dQ = self.param_Q.evaluate_with(theta[:, : self.kq], *self.facts[0])
            R, dR = self.param_R.evaluate_with(theta[:, self.kq :], *self.facts[1])
        runs = theta.shape[0]
        g, p = self.model.n_noise, self.model.n_outputs
        dQ_all = np.zeros((runs, self.k, g, g))
        dR_all = np.zeros((runs, self.k, p, p))
        dQ_all[:, : self.kq] = dQ
        dR_all[:, self.kq :] = dR
        if linear is not None and np.any(linear):
            basis = np.zeros((self.k, max(g, p), max(g, p)))
            basis[: self.kq, :g, :g] = self.structure.Q.basis
            basis[self.kq :, :p, :p] = self.structure.R.basis
            rows, cols = np.nonzero(linear)
            q = cols < self.kq
            dQ_all[rows[q], cols[q]] = basis[cols[q], :g, :g]
            dR_all[rows[~q], cols[~q]] = basis[cols[~q], :p, :p]
        return NoiseDerivatives(Q, R, dQ_all, dR_all)

    def evaluate(
        self,
        theta: FloatArray,
        rows: np.ndarray[Any, np.dtype[np.intp]],
        *,
        linear: BoolArray | None = None,
        with_score: bool = True,
    ) -> LikelihoodPass:
        """Log-likelihood (and score in ``theta``) of the runs ``rows``."""
        return self.run(self.noise(theta, linear), rows, with_score=with_score)

    def linear_noise(self, entries: FloatArray) -> NoiseDerivatives:
        """``Q``, ``R`` of the linear entries, with the structure's basis as Jacobian."""
        Q, R = self.structure.split(entries)
        runs = entries.shape[0]
        g, p = self.model.n_noise, self.model.n_outputs
        dQ = np.zeros((runs, self.k, g, g))
        dR = np.zeros((runs, self.k, p, p))
        dQ[:, : self.kq] = self.structure.Q.basis
        dR[:, self.kq :] = self.structure.R.basis
        return NoiseDerivatives(Q, R, dQ, dR)

    def run(
        self,
        noise: NoiseDerivatives,
        rows: np.ndarray[Any, np.dtype[np.intp]],
        *,
        with_score: bool = True,
    ) -> LikelihoodPass:
        """One filter pass over the runs ``rows``; ``-inf`` where the model breaks down."""
        self.n_evaluations += 1
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            start = first_state(
                self.initialization,
                self.model,
                self.x0[rows],
                self.P0,
                noise,
                self.first_error[rows],
            )
            out = likelihood_pass(
                self.model,
                self.z[rows],
                self.u[rows],
                start,
                noise,
                with_score=with_score,
                tolerance=self.tolerance,
            )
        bad = ~np.isfinite(out.log_likelihood) | ~np.all(np.isfinite(out.score), axis=1)
        if np.any(bad):  # outside the model's domain (e.g. an overflowing variance)
            out.log_likelihood[bad] = -np.inf
            out.score[bad] = 0.0
        return out


def _log_parametrisation(structure: Any, symbol: str) -> MatrixParametrisation:
    """Log coordinates where the structure allows them, linear otherwise."""
    try:
        return MatrixParametrisation(structure, "log", symbol)
    except ModelError:
        return MatrixParametrisation(structure, "linear", symbol)


def _vanishes_linearly(param: MatrixParametrisation) -> bool:
    """A log coordinate of this matrix can sit at exactly zero with a linear derivative there
    (one variance per coordinate); a log-Cholesky factor of a full matrix cannot."""
    return param.kind == "log" and (param.structure.kind != "full" or param.structure.size == 1)


@dataclass
class _Search:
    """The iterate of every run and what is known about it."""

    theta: FloatArray  # (runs, k)
    loglik: FloatArray  # (runs,)
    score: FloatArray  # (runs, k)
    at_zero: BoolArray  # (runs, k): fixed at zero variance
    converged: BoolArray  # (runs,)
    iterations: np.ndarray[Any, np.dtype[np.int64]]
    fallback: BoolArray  # (runs,): finished by the quasi-Newton fallback
    fisher: FloatArray  # (runs, k, k): steady-state expected information (NaN: unknown)

    def accept(
        self,
        rows: np.ndarray[Any, np.dtype[np.intp]],
        out: LikelihoodPass,
        theta: FloatArray,
        keep: BoolArray,
    ) -> None:
        """Move the runs ``rows[keep]`` to ``theta[keep]`` with what ``out`` says there."""
        take = rows[keep]
        self.theta[take] = theta[keep]
        self.loglik[take] = out.log_likelihood[keep]
        self.score[take] = np.where(self.at_zero[take], 0.0, out.score[keep])
        self.fisher[take] = np.nan if out.information is None else out.information[keep]


def _difference_steps(theta: FloatArray, problem: _Problem, scale: FloatArray) -> FloatArray:
    """Per-coordinate steps: relative in log coordinates, in units of the matrix otherwise."""
    return np.where(
        problem.is_log, DIFFERENCE_STEP, DIFFERENCE_STEP * np.maximum(np.abs(theta), scale)
    )


def _hessian(
    problem: _Problem,
    theta: FloatArray,
    score: FloatArray,
    rows: np.ndarray[Any, np.dtype[np.intp]],
    free: BoolArray,
    scale: FloatArray,
) -> FloatArray:
    """Negative Hessian of the log-likelihood from forward differences of the exact score."""
    runs, k = theta.shape
    hess = np.zeros((runs, k, k))
    steps = _difference_steps(theta, problem, scale)
    for j in range(k):
        if not np.any(free[:, j]):
            continue
        shifted = theta.copy()
        shifted[:, j] += steps[:, j]
        moved = problem.evaluate(shifted, rows).score
        hess[:, :, j] = -(moved - score) / steps[:, j, None]
    hess = 0.5 * (hess + np.swapaxes(hess, 1, 2))
    pair = free[:, :, None] & free[:, None, :]
    return np.where(pair, hess, np.eye(k))


def _newton_direction(hess: FloatArray, score: FloatArray, free: BoolArray) -> FloatArray:
    """``H^-1 g`` with the Hessian's eigenvalues made positive (a saddle-free Newton step)."""
    w, v = np.linalg.eigh(hess)
    top = np.abs(w).max(axis=1, keepdims=True)
    w = np.maximum(np.abs(w), 1e-10 * top + 1e-300)
    g = np.where(free, score, 0.0)
    step = np.einsum("rij,rj->ri", v, np.einsum("rji,rj->ri", v, g) / w)
    return np.where(free, step, 0.0)


#: Fisher scoring (no Hessian differences) while it promises a gain above this log-likelihood.
FISHER_GAIN = 1.0
#: From this many measured values on, the expected information is within ~1 % of the observed
#: one (their gap shrinks like 1/sqrt(N)): Fisher scoring converges fast enough to the end.
FISHER_ALL_THE_WAY = 10_000


def _fisher_steps(
    fisher: FloatArray, score: FloatArray, free: BoolArray, n_samples: FloatArray
) -> tuple[FloatArray, BoolArray]:
    """Fisher-scoring steps ``I^-1 g`` and the runs that take them: a known, positive definite
    information and a predicted gain above :data:`FISHER_GAIN` (near the maximum of a short
    log Newton's quadratic convergence needs the observed Hessian), or a long log."""
    k = score.shape[1]
    known = np.all(np.isfinite(fisher), axis=(1, 2))
    pair = free[:, :, None] & free[:, None, :]
    info = np.where(pair & known[:, None, None], fisher, np.eye(k))
    w, v = np.linalg.eigh(info)
    ok = known & (w[:, 0] > 1e-12 * np.abs(w[:, -1]))
    g = np.where(free, score, 0.0)
    step = np.einsum("rij,rj->ri", v, np.einsum("rji,rj->ri", v, g) / np.where(ok[:, None], w, 1.0))
    step = np.where(ok[:, None] & free, step, 0.0)
    far = ok & (
        (0.5 * np.einsum("rk,rk->r", step, score) > FISHER_GAIN) | (n_samples >= FISHER_ALL_THE_WAY)
    )
    return step, far


def _newton(
    problem: _Problem,
    search: _Search,
    scale: FloatArray,
    variance_scale: FloatArray,
    max_iterations: int,
    tolerance: float,
    n_scalars: FloatArray,
) -> None:
    """Newton iterations of every unconverged run, in place."""
    for _ in range(max_iterations):
        active = np.flatnonzero(~search.converged & ~search.fallback)
        if active.size == 0:
            return
        theta, score = search.theta[active], search.score[active]
        free = ~search.at_zero[active]
        step, far = _fisher_steps(search.fisher[active], score, free, n_scalars[active])
        near = np.flatnonzero(~far)
        if near.size:
            hess = _hessian(
                problem, theta[near], score[near], active[near], free[near], scale[active[near]]
            )
            step[near] = _newton_direction(hess, score[near], free[near])
        gain = 0.5 * np.einsum("rk,rk->r", step, score)
        done = gain <= tolerance * n_scalars[active]
        _polish(problem, search, active[done], step[done])
        search.converged[active[done]] = True
        search.iterations[active] += 1
        moving = ~done
        if not np.any(moving):
            continue
        act, step = active[moving], step[moving]
        longest = np.abs(np.where(problem.is_log, step, 0.0)).max(axis=1)
        step *= np.minimum(1.0, 2.0 / np.maximum(longest, 1e-300))[:, None]  # at most e^2
        _to_zero(problem, search, act, step, variance_scale[act])
        _line_search(problem, search, act, step)


def _polish(
    problem: _Problem,
    search: _Search,
    rows: np.ndarray[Any, np.dtype[np.intp]],
    step: FloatArray,
) -> None:
    """Take the last (tiny) Newton step of converged runs where it does not lower the
    likelihood: Newton's quadratic convergence puts them at the maximum to round-off."""
    if rows.size == 0:
        return
    trial = np.where(search.at_zero[rows], -np.inf, search.theta[rows] + step)
    out = problem.evaluate(trial, rows)
    search.accept(rows, out, trial, out.log_likelihood >= search.loglik[rows])


def _to_zero(
    problem: _Problem,
    search: _Search,
    rows: np.ndarray[Any, np.dtype[np.intp]],
    step: FloatArray,
    variance_scale: FloatArray,
) -> None:
    """Fix at zero the variances that head there while the likelihood falls away from zero."""
    theta = search.theta[rows]
    with np.errstate(over="ignore"):
        small = np.exp(theta) < BOUNDARY_SHARE * variance_scale
    heading = problem.can_vanish & small & (step < 0) & ~search.at_zero[rows]
    if not np.any(heading):
        return
    for j in np.flatnonzero(heading.any(axis=0)):
        runs = np.flatnonzero(heading[:, j])
        trial = theta[runs].copy()
        trial[:, j] = -np.inf
        linear = np.zeros(trial.shape, dtype=bool)
        linear[:, j] = True
        out = problem.evaluate(trial, rows[runs], linear=linear)
        falls = (out.score[:, j] <= 0.0) & (out.log_likelihood >= search.loglik[rows[runs]])
        hit = rows[runs[falls]]
        if hit.size:
            search.theta[hit, j] = -np.inf
            search.at_zero[hit, j] = True
            search.loglik[hit] = out.log_likelihood[falls]
            score = out.score[falls]
            score[:, j] = 0.0
            search.score[hit] = score
            search.fisher[hit] = np.nan  # that pass was in the variance, not its logarithm
            step[runs[falls]] = 0.0


def _line_search(
    problem: _Problem,
    search: _Search,
    rows: np.ndarray[Any, np.dtype[np.intp]],
    step: FloatArray,
) -> None:
    """Backtracking (Armijo) along each run's Newton step, in place."""
    gain = np.einsum("rk,rk->r", step, search.score[rows])
    length = np.ones(rows.size)
    pending = np.arange(rows.size)
    for _ in range(MAX_HALVINGS):
        trial = search.theta[rows[pending]] + length[pending, None] * step[pending]
        trial = np.where(search.at_zero[rows[pending]], -np.inf, trial)
        out = problem.evaluate(trial, rows[pending])
        ok = (
            out.log_likelihood
            >= search.loglik[rows[pending]] + 1e-4 * length[pending] * gain[pending]
        )
        search.accept(rows[pending], out, trial, ok)
        pending = pending[~ok]
        if pending.size == 0:
            return
        length[pending] *= 0.5
    search.fallback[rows[pending]] = True


def _quasi_newton(problem: _Problem, search: _Search, max_iterations: int) -> None:
    """Finish the runs Newton could not, one by one, with BFGS on the exact score."""
    for r in np.flatnonzero(search.fallback & ~search.converged):
        rows = np.array([r])
        free = ~search.at_zero[r]
        base = search.theta[r].copy()

        def objective(
            x: FloatArray,
            base: FloatArray = base,
            free: BoolArray = free,
            rows: np.ndarray[Any, np.dtype[np.intp]] = rows,
        ) -> Any:
            theta = base.copy()
            theta[free] = x
            out = problem.evaluate(theta[None], rows)
            if not np.isfinite(out.log_likelihood[0]):
                return np.inf, np.zeros(x.size)
            return -out.log_likelihood[0], -out.score[0, free]

        found = scipy.optimize.minimize(
            objective, base[free], jac=True, method="BFGS", options={"maxiter": 20 * max_iterations}
        )
        theta = base.copy()
        theta[free] = found.x
        out = problem.evaluate(theta[None], rows)
        if out.log_likelihood[0] >= search.loglik[r]:
            search.theta[r], search.loglik[r] = theta, out.log_likelihood[0]
            search.score[r] = np.where(free, out.score[0], 0.0)
        search.converged[r] = bool(found.success)


class _Uncertainty(NamedTuple):
    information: FloatArray  # (runs, k, k) observed, in the linear entries
    covariance: FloatArray  # (runs, k, k)
    flat: BoolArray  # (runs,)


def _observed_information(
    problem: _Problem, entries: FloatArray, at_zero: BoolArray, sizes: FloatArray
) -> _Uncertainty:
    """Negative Hessian of the log-likelihood in the free entries (central differences of
    the exact score; one-sided for an entry at zero), and its inverse."""
    runs, k = entries.shape
    rows = np.arange(runs)
    info = np.zeros((runs, k, k))
    steps = 1e-4 * sizes
    for j in range(k):
        up, down = entries.copy(), entries.copy()
        up[:, j] += steps[:, j]
        down[:, j] -= np.where(at_zero[:, j], 0.0, steps[:, j])
        width = np.where(at_zero[:, j], 1.0, 2.0) * steps[:, j]
        rise = problem.run(problem.linear_noise(up), rows).score
        fall = problem.run(problem.linear_noise(down), rows).score
        info[:, :, j] = -(rise - fall) / width[:, None]
    info = 0.5 * (info + np.swapaxes(info, 1, 2))
    covariance = np.full((runs, k, k), np.nan)
    flat = np.zeros(runs, dtype=bool)
    for r in range(runs):
        covariance[r], flat[r] = _inverse_information(info[r], at_zero[r])
    return _Uncertainty(info, covariance, flat)


def _expected_information(
    problem: _Problem, search: _Search, n_scalars: FloatArray
) -> _Uncertainty | None:
    """The expected information of long logs in the entries, from the steady-state Fisher
    information the last pass computed in ``theta`` (no extra pass); None where it does not
    apply: a short log (there the observed information is the honest one), an entry at
    zero, or a filter that never became steady."""
    fisher = search.fisher
    usable = (
        np.all(n_scalars >= FISHER_ALL_THE_WAY)
        and not np.any(search.at_zero)
        and not np.isnan(problem.z).any()  # the steady information counts every sample
        and np.all(np.isfinite(fisher))
    )
    if not usable:
        return None
    runs, k = search.theta.shape
    jac = np.zeros((runs, k, k))  # d entries_i / d theta_j
    for param, part in (
        (problem.param_Q, slice(0, problem.kq)),
        (problem.param_R, slice(problem.kq, k)),
    ):
        if param.n_parameters:
            dM = param.evaluate(search.theta[:, part])[1]
            jac[:, part, part] = np.swapaxes(param.structure.parameters(dM), 1, 2)
    covariance = np.full((runs, k, k), np.nan)
    information = np.full((runs, k, k), np.nan)
    flat = np.zeros(runs, dtype=bool)
    for r in range(runs):
        inverse, flat[r] = _inverse_information(fisher[r], search.at_zero[r])
        if flat[r]:
            return None  # ill-conditioned in log coordinates: the entries' own information
        covariance[r] = jac[r] @ inverse @ jac[r].T
        try:
            information[r] = np.linalg.inv(covariance[r])
        except np.linalg.LinAlgError:
            return None
    return _Uncertainty(information, covariance, flat)


def _inverse_information(info: FloatArray, at_zero: BoolArray) -> tuple[FloatArray, bool]:
    """The inverse information, and whether the free entries' information is singular.

    When the whole matrix is positive definite it is simply inverted. Otherwise (an entry
    at zero where the likelihood curves upward, so it has no Wald bound) the free entries
    get the inverse of their own block, the conditional covariance given the zeros, and
    the entries at zero stay NaN.
    """
    k = info.shape[0]
    covariance = np.full((k, k), np.nan)
    if not np.all(np.isfinite(info)):
        return covariance, True
    w, v = np.linalg.eigh(info)
    if w[0] > 1e-10 * abs(w[-1]):
        return (v / w) @ v.T, False
    free = np.flatnonzero(~at_zero)
    if free.size == k or free.size == 0:
        return covariance, True
    w, v = np.linalg.eigh(info[np.ix_(free, free)])
    if w[0] <= 1e-10 * abs(w[-1]):
        return covariance, True
    covariance[np.ix_(free, free)] = (v / w) @ v.T
    return covariance, False


def _release_zeros(
    problem: _Problem, search: _Search, variance_scale: FloatArray, n_scalars: FloatArray
) -> BoolArray:
    """Free the variances fixed at zero whose one-sided derivative there turned positive
    (the other parameters moved since); True for the runs that must search again."""
    rows = np.flatnonzero(search.at_zero.any(axis=1))
    again = np.zeros(search.theta.shape[0], dtype=bool)
    if rows.size == 0:
        return again
    out = problem.evaluate(search.theta[rows], rows, linear=search.at_zero[rows])
    rise = out.score * BOUNDARY_SHARE * variance_scale[rows]
    wrong = search.at_zero[rows] & (rise > 1e-9 * n_scalars[rows, None])
    for i in np.flatnonzero(wrong.any(axis=1)):
        r = rows[i]
        for j in np.flatnonzero(wrong[i]):
            search.theta[r, j] = np.log(10 * BOUNDARY_SHARE * variance_scale[r, j])
            search.at_zero[r, j] = False
        again[r] = True
    if np.any(again):
        idx = np.flatnonzero(again)
        fresh = problem.evaluate(search.theta[idx], idx)
        search.accept(idx, fresh, search.theta[idx], np.ones(idx.size, dtype=bool))
        search.converged[idx] = False
        search.fallback[idx] = False
    return again


def _variance_scales(model: LinearModel, z: FloatArray, k_q: int, k: int) -> FloatArray:
    """A natural size of each parameter of each run: the measurements' mean square for ``R``,
    that over ``||H G||^2`` for ``Q`` (for boundary tests and difference steps)."""
    with np.errstate(invalid="ignore"):
        square = np.nanmean(z.reshape(z.shape[0], -1) ** 2, axis=1)
    square = np.where(np.isfinite(square) & (square > 0), square, 1.0)
    gain = float(np.sum((model.H @ model.G) ** 2)) if not model.is_time_varying else 1.0
    q_scale = square / max(gain / max(model.n_outputs, 1), 1e-300)
    return np.concatenate(
        [np.repeat(q_scale[:, None], k_q, axis=1), np.repeat(square[:, None], k - k_q, axis=1)],
        axis=1,
    )


def _starting_point(
    model: LinearModel, data: Data, o: MLEOptions, batch: Batch, missing: bool
) -> tuple[FloatArray, FloatArray, str]:
    """``Q``, ``R`` per run to start from, and where they came from.

    ``start="cm"``: the correlation method with the steady-state gain of ``Q0``,
    ``R0`` (or, without them, of a first CM pass with K = 0 or, for an unstable
    ``F``, with the gain of identity guesses; for a batch the gain of the mean
    first-pass estimate): CM with a good gain is close to efficient, so Newton
    starts near the maximum. ``start="guess"``, or where CM is not available
    (missing data, a time-varying model): ``Q0``, ``R0`` themselves.
    """
    runs = batch.n_runs
    if (o.Q0 is None) != (o.R0 is None):
        raise ModelError("give both Q0 and R0 (a starting point), or neither (start from CM).")
    if o.start not in ("cm", "guess"):
        raise ModelError(f"start must be 'cm' or 'guess', got {o.start!r}.")
    guessed = o.Q0 is not None and o.R0 is not None
    if guessed and (o.start == "guess" or model.is_time_varying or missing):
        return _guesses(model, o, runs, "Q0, R0")
    if model.is_time_varying or missing or o.start == "guess":
        why = (
            "start='guess' was asked for"
            if o.start == "guess"
            else "the model is time-varying"
            if model.is_time_varying
            else "measurements are missing"
        )
        raise ModelError(
            f"method='mle' needs a starting point Q0=..., R0=... here ({why}; the correlation "
            "method's estimate is not available), e.g. the filter's current Q, R."
        )
    try:
        return _cm_start(model, data, o, runs, guessed)
    except IdentifiabilityError:
        raise  # a property of the model and structure: the MLE cannot see it either
    except NoiseCovError as exc:
        if not guessed:
            raise ModelError(
                f"method='mle' starts from the correlation method, which cannot start here "
                f"({exc}); give a starting point Q0=..., R0=... (start='guess')."
            ) from exc
        return _guesses(model, o, runs, "Q0, R0 (the correlation method could not start)")


def _guesses(
    model: LinearModel, o: MLEOptions, runs: int, label: str
) -> tuple[FloatArray, FloatArray, str]:
    """``Q0``, ``R0`` as the start of every run."""
    Q0 = as_covariance(cast(ArrayLike, o.Q0), "Q0", model.n_noise)
    R0 = as_covariance(cast(ArrayLike, o.R0), "R0", model.n_outputs)
    return np.broadcast_to(Q0, (runs, *Q0.shape)), np.broadcast_to(R0, (runs, *R0.shape)), label


def _cm_start(
    model: LinearModel, data: Data, o: MLEOptions, runs: int, guessed: bool
) -> tuple[FloatArray, FloatArray, str]:
    """The correlation method's estimate to start from (see :func:`_starting_point`)."""
    if guessed:
        Q, R = _cm_pass(model, data, o, {"Q0": o.Q0, "R0": o.R0}, runs)
        return Q, R, "correlation method with the steady-state gain of Q0, R0"
    stable = spectral_radius(model.F) < 1.0
    first: dict[str, Any] = (
        {"filter_gain": np.zeros((model.n_states, model.n_outputs))}
        if stable
        else {"Q0": np.eye(model.n_noise), "R0": np.eye(model.n_outputs)}
    )
    Q, R = _cm_pass(model, data, o, first, runs)
    try:
        Q, R = _cm_pass(model, data, o, {"Q0": Q.mean(axis=0), "R0": R.mean(axis=0)}, runs)
    except NoiseCovError:
        pass  # no usable gain from the first pass: start from it as it is
    return Q, R, "correlation method, two passes (the second with the gain of the first)"


def _cm_pass(
    model: LinearModel, data: Data, o: MLEOptions, gain: dict[str, Any], runs: int
) -> tuple[FloatArray, FloatArray]:
    """One (batched) pass of the correlation method with the given gain or guesses."""
    cm_options = make_options("cm", {**gain, "structure": o.structure})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the MLE reports on its own answer, not its start
        start = run_cm(model, data, cast(Any, cm_options))
    Q = np.asarray(start.Q).reshape(runs, model.n_noise, model.n_noise)
    R = np.asarray(start.R).reshape(runs, model.n_outputs, model.n_outputs)
    return Q, R


def _initial_theta(
    problem: _Problem, Q: FloatArray, R: FloatArray, scale: FloatArray
) -> FloatArray:
    """Log coordinates of each run's start, all runs at once (what
    :meth:`MatrixParametrisation.initial` gives one matrix; an all-zero matrix is lifted to a
    small multiple of its natural scale first: a logarithm has no zero)."""
    parts = []
    for param, M, s in (
        (problem.param_Q, Q, scale[:, : problem.kq]),
        (problem.param_R, R, scale[:, problem.kq :]),
    ):
        if param.n_parameters == 0:
            parts.append(np.zeros((M.shape[0], 0)))
            continue
        M = 0.5 * (M + np.swapaxes(M, 1, 2))
        if param.kind == "linear":
            parts.append(param.structure.parameters(M))
            continue
        empty = ~np.any(np.diagonal(M, axis1=1, axis2=2) > 0, axis=1)
        lift = np.where(empty, BOUNDARY_SHARE * s.max(axis=1), 0.0)
        M = M + lift[:, None, None] * np.eye(M.shape[1])
        parts.append(_log_coordinates(param, M))
    return np.concatenate(parts, axis=1)


def _log_coordinates(param: MatrixParametrisation, M: FloatArray) -> FloatArray:
    """Batched :meth:`MatrixParametrisation.initial` for log coordinates (same floors)."""
    diag, index = param.facts()
    if param.structure.kind == "full":
        w, v = np.linalg.eigh(M)
        floor = START_FLOOR * w.max(axis=1, keepdims=True)
        L = np.linalg.cholesky((v * np.maximum(w, floor)[:, None, :]) @ np.swapaxes(v, 1, 2))
        values = L[:, index[:, 0], index[:, 1]]
        return np.where(diag, 2.0 * np.log(np.where(diag, values, 1.0)), values)
    linear = param.structure.parameters(M)
    top = np.abs(M).max(axis=(1, 2))
    largest = np.where(diag, linear, -np.inf).max(axis=1, initial=0.0)
    floor = START_FLOOR * np.maximum(largest, top)
    positive = np.maximum(np.where(diag, linear, 1.0), floor[:, None])
    return np.where(diag, np.log(positive), linear)


@blas_limited  # small products in a loop over time: a second BLAS thread only waits
def run_mle(model: LinearModel, data: Data, options: MLEOptions) -> MLEEstimate:
    """Maximum likelihood's entry function (see :func:`estimate_mle`)."""
    o = options
    check_model(model)
    model.require_discrete("maximum likelihood")
    model.require_noise_inputs("maximum likelihood")
    batch, ub, x0, unit = _checked_data(model, data)
    initialization, P0 = _initialization(model, o)
    structure = resolve_noise_structure(o.structure, model.n_noise, model.n_outputs)
    structure.require_free_parameters()
    # Far from 1 the information (~ 1 / unit^4) would leave float64: work in scaled units,
    # exactly (a power of two), and give everything back in the data's units.
    zb, ub, x0 = batch.runs / unit, ub / unit, x0 / unit
    P0 = None if P0 is None else P0 / unit**2
    raw_structure, structure = structure, structure.scaled(unit**-2)
    n_scalars = (~np.isnan(zb)).sum(axis=(1, 2)).astype(np.float64)
    if float(n_scalars.min()) < structure.n_parameters:
        raise DataError(
            f"maximum likelihood needs at least as many measured values as parameters: "
            f"{int(n_scalars.min())} for {structure.n_parameters} parameters; use a longer log."
        )
    _check_numbers(o)
    problem = _Problem(model, zb, ub, x0, (initialization, P0), structure, o.riccati_tolerance)
    Q0, R0, started_from = _starting_point(model, data, o, batch, bool(np.isnan(zb).any()))
    Q0, R0 = Q0 / unit**2, R0 / unit**2
    if not model.is_time_varying:
        require_identifiable(model, problem.param_Q, problem.param_R, Q0[0], R0[0])
    scale = _variance_scales(model, zb, problem.kq, structure.n_parameters)
    search, fell_back = _maximise(problem, _initial_theta(problem, Q0, R0, scale), o, scale)
    recorded = {
        "initialization": initialization,
        "P0": P0,
        "start": started_from,
        "x0_given": data.x0 is not None,
        "max_iterations": int(o.max_iterations),
        "tolerance": float(o.tolerance),
        "riccati_tolerance": float(o.riccati_tolerance),
        "time_varying": model.is_time_varying,
    }
    _warn_far_start(problem)
    scaled = _result(problem, search, batch, scale, n_scalars, fell_back, recorded)
    return _in_data_units(scaled, problem, raw_structure, unit, n_scalars, batch)


def _in_data_units(
    est: MLEEstimate,
    problem: _Problem,
    structure: ResolvedStructure,
    unit: float,
    n_scalars: FloatArray,
    batch: Batch,
) -> MLEEstimate:
    """The estimate of data divided by ``unit``, in the data's own units."""
    if unit == 1.0:
        return est
    square = unit**2
    linear = np.array([p.kind == "linear" for p in problem._params()])
    theta = np.where(
        problem.is_log,
        est.theta + np.log(square),
        est.theta * np.where(linear, square, unit),
    )
    shift = batch.pick(n_scalars * np.log(unit))
    with np.errstate(over="ignore", under="ignore"):
        covariance = est.parameter_covariance * np.float64(square) * np.float64(square)
        information = est.information / np.float64(square) / np.float64(square)
    notes = est.notes
    lost = np.isfinite(est.parameter_covariance) & (est.parameter_covariance != 0)
    tiny = np.finfo(np.float64).tiny  # below it, subnormal numbers lose their digits
    if np.any(lost & ((np.abs(covariance) < tiny) | ~np.isfinite(covariance))):
        notes = (
            *notes,
            f"the parameter covariance leaves float64 in the data's units (data near "
            f"{unit:.0e}), so standard errors read 0 or inf; estimate on rescaled data for them.",
        )
    return replace(
        est,
        Q=est.Q * square,
        R=est.R * square,
        theta=theta,
        entries=est.entries * square,
        parameter_covariance=covariance,
        information=information,
        log_likelihood=est.log_likelihood - shift,
        aic=est.aic + 2.0 * shift,
        bic=est.bic + 2.0 * shift,
        structure=structure,
        notes=notes,
    )


def _warn_far_start(problem: _Problem) -> None:
    """StartWarning when the first measurement is more than :data:`FAR_START` standard
    deviations from the start. The scale is taken from the data, not from the estimate
    (which absorbs the jump): the prior spread ``H P0 H^T`` (known start) or the measurements'
    own variance (stationary start), plus half the mean square of their differences."""
    if problem.initialization == "diffuse":
        return  # the diffuse directions take any start; the rest is stationary
    z = problem.z
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        # An output never observed twice in a row has no step to average (NaN, no warning).
        warnings.simplefilter("ignore", RuntimeWarning)
        steps = 0.5 * np.nanmean(np.diff(z, axis=1) ** 2, axis=1)  # (runs, p)
        if problem.P0 is not None:
            H = problem.model.at(0)[1]
            spread = np.broadcast_to(np.diag(H @ problem.P0 @ H.T), steps.shape)
        else:
            spread = np.nanvar(z, axis=1)
        scale = spread + steps
        error = problem.first_error
        seen = np.isfinite(error) & np.isfinite(scale) & (scale > 0)
        nis = np.where(seen, error**2 / np.where(seen, scale, 1.0), 0.0).sum(axis=1)
    far = nis > FAR_START**2 * np.maximum(seen.sum(axis=1), 1)
    if np.any(far):
        worst = float(np.sqrt(nis[far].max() / max(z.shape[2], 1)))
        where = "" if z.shape[0] == 1 else f" in {int(far.sum())} of {z.shape[0]} run(s)"
        warn(
            f"the first measurement is about {worst:.3g} standard deviations from the start x0"
            f"{', P0' if problem.P0 is not None else ' (stationary start)'}{where}: the "
            "likelihood explains that jump with noise, so Q and R are biased by the start; "
            "give x0 near the first state, a larger P0, or initialization='diffuse' (or remove "
            "the data's mean if the model has none).",
            StartWarning,
        )


#: Standard deviations of the first innovation beyond which the start is called far off.
FAR_START = 100.0


def _check_numbers(o: MLEOptions) -> None:
    """max_iterations a positive integer, tolerance positive, riccati_tolerance >= 0."""
    count = o.max_iterations
    if isinstance(count, bool) or not isinstance(count, numbers.Integral) or count < 1:
        raise ModelError(f"max_iterations must be a positive integer, got {count!r}.")
    for name, value, least in (
        ("tolerance", o.tolerance, "positive"),
        ("riccati_tolerance", o.riccati_tolerance, "zero or positive (0: never settle)"),
    ):
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
        ok = ok and np.isfinite(float(value)) and (value > 0 or (value == 0 and "zero" in least))
        if not ok:
            raise ModelError(f"{name} must be a finite number, {least}; got {value!r}.")


def _checked_data(model: LinearModel, data: Data) -> tuple[Batch, FloatArray, FloatArray, float]:
    """The measurements (NaN = missing) as a batch, the inputs and ``x0`` per run, and the
    unit (a power of two, 1 unless the data's squares would leave float64)."""
    z = as_time_series(
        data.measurements,
        "measurements",
        model.n_outputs,
        channel_name="n_outputs",
        allow_missing=True,
    )
    batch = Batch.of(z)
    zb = batch.runs
    if np.all(np.isnan(zb)):
        raise DataError("measurements are all missing (NaN); nothing to estimate from.")
    unit = data_scale(np.nan_to_num(zb))  # a power of two; refuses data beyond float64
    if model.n_steps is not None and zb.shape[1] > model.n_steps:
        raise ModelError(
            f"measurements have {zb.shape[1]} samples but the time-varying model only "
            f"{model.n_steps} steps."
        )
    raw_u = data.inputs
    u = as_inputs(model, raw_u, zb if raw_u is None or np.ndim(raw_u) == 3 else z)
    ub = np.broadcast_to(u if u.ndim == 3 else u[None], (*zb.shape[:-1], model.n_inputs))
    x0 = np.broadcast_to(
        as_initial_state(model, data.x0, zb.shape[:1]), (zb.shape[0], model.n_states)
    )
    return batch, np.asarray(ub), x0, unit


def _maximise(
    problem: _Problem, theta: FloatArray, o: MLEOptions, scale: FloatArray
) -> tuple[_Search, BoolArray]:
    """Newton from ``theta`` (BFGS where it stalls), releasing zeros the optimum left; the
    search and which runs needed the fallback."""
    runs = theta.shape[0]
    n_scalars = (~np.isnan(problem.z)).sum(axis=(1, 2)).astype(np.float64)
    first = problem.evaluate(theta, np.arange(runs))
    search = _Search(
        theta,
        first.log_likelihood.copy(),
        first.score.copy(),
        np.zeros((runs, problem.k), dtype=bool),
        np.zeros(runs, dtype=bool),
        np.zeros(runs, dtype=np.int64),
        ~np.isfinite(first.log_likelihood),
        np.full((runs, problem.k, problem.k), np.nan)
        if first.information is None
        else first.information.copy(),
    )
    step_scale = np.where(problem.is_log, 1.0, np.sqrt(scale))
    fell_back = np.zeros(runs, dtype=bool)
    for _ in range(3):
        _newton(problem, search, step_scale, scale, int(o.max_iterations), o.tolerance, n_scalars)
        search.fallback |= ~search.converged  # stalled, or out of iterations
        fell_back |= search.fallback
        _quasi_newton(problem, search, int(o.max_iterations))
        if not np.any(_release_zeros(problem, search, scale, n_scalars)):
            break
    return search, fell_back


def _initialization(model: LinearModel, o: MLEOptions) -> tuple[str, FloatArray | None]:
    """Which start of the state the likelihood uses, and ``P0`` when it is known."""
    kind = o.initialization
    if kind not in ("auto", "stationary", "diffuse", "known"):
        raise ModelError(
            f"initialization must be 'auto', 'stationary', 'diffuse' or 'known', got {kind!r}."
        )
    if kind == "known" or (kind == "auto" and o.P0 is not None):
        if o.P0 is None:
            raise ModelError("initialization='known' needs P0 (the covariance of x0).")
        return "known", as_covariance(o.P0, "P0", model.n_states)
    if o.P0 is not None:
        raise ModelError(
            f"P0 was given with initialization={kind!r}, which computes the start from Q; "
            "drop one of them."
        )
    if model.is_time_varying:
        raise ModelError(
            f"the {'stationary' if kind == 'auto' else kind} start needs a time-invariant model; "
            "give P0 (and x0) for a time-varying one."
        )
    radius = spectral_radius(model.F)
    if kind == "auto":
        kind = "stationary" if radius < 1.0 else "diffuse"
    if kind == "stationary" and radius >= 1.0:
        raise ModelError(
            f"the stationary start needs a stable F, but its spectral radius is {radius:.6g} (a "
            "random walk or an unstable mode has no stationary distribution); use "
            "initialization='diffuse' (a flat prior on those modes) or give the covariance of "
            "the first state, P0=... (and x0=...)."
        )
    return kind, None


def first_state(
    kind: str,
    model: LinearModel,
    x0: FloatArray,
    P0: FloatArray | None,
    noise: NoiseDerivatives,
    first_error: FloatArray | None = None,
) -> Start:
    """The distribution of the first state for a start ``kind`` (see :class:`MLEOptions`);
    ``first_error`` centres a diffuse start on the first measurement."""
    if kind == "known" and P0 is not None:
        return known_start(x0, P0, x0.shape[0], noise.n_parameters)
    if kind == "diffuse":
        return diffuse_start(model, x0, noise, first_error)
    return stationary_start(model, x0, noise)


def _first_error(model: LinearModel, z: FloatArray, u: FloatArray, x0: FloatArray) -> FloatArray:
    """``z[0] - H x0 - D u[0]`` of each run (NaN where an entry is missing)."""
    H, D = model.at(0)[1], model.at(0)[4]
    return np.asarray(z[:, 0] - x0 @ H.T - u[:, 0] @ D.T)


def _result(
    problem: _Problem,
    search: _Search,
    batch: Batch,
    scale: FloatArray,
    n_scalars: FloatArray,
    fell_back: BoolArray,
    recorded: dict[str, Any],
) -> MLEEstimate:
    """Q, R, the observed information, boundary and convergence reports."""
    structure = problem.structure
    with np.errstate(all="ignore"):
        Q, R = problem.matrices(search.theta)
    entries = np.concatenate([structure.Q.parameters(Q), structure.R.parameters(R)], axis=1)
    with np.errstate(all="ignore"):
        sizes = 1.0 / relative_standard_errors(structure, entries, np.ones_like(entries))
    sizes = np.where(np.isfinite(sizes) & (sizes > 0), sizes, BOUNDARY_SHARE * scale)
    uncertainty = _expected_information(problem, search, n_scalars)
    recorded["information"] = "expected" if uncertainty is not None else "observed"
    if uncertainty is None:
        uncertainty = _observed_information(problem, entries, search.at_zero, sizes)
    loglik = search.loglik
    k = problem.k
    samples = (~np.all(np.isnan(problem.z), axis=2)).sum(axis=1)
    notes = _notes(problem, search, uncertainty, fell_back, batch)
    if not np.all(search.converged):
        bad = int((~search.converged).sum())
        warn(
            f"maximum likelihood did not converge in {bad} of {batch.n_runs} run(s) within "
            f"{recorded['max_iterations']} Newton iterations and the quasi-Newton fallback; see "
            "result.converged (a flat likelihood or a poor start: try Q0, R0 nearer the answer).",
            ConvergenceWarning,
        )
    se = np.sqrt(np.maximum(np.diagonal(uncertainty.covariance, axis1=1, axis2=2), 0.0))
    ok = ~uncertainty.flat
    if np.any(ok):
        relative = relative_standard_errors(structure, entries[ok], se[ok])
        warn_short_log(
            structure.names, relative, np.zeros(relative.shape, dtype=bool), problem.z.shape[1]
        )
    pick = batch.pick
    names = problem.param_Q.names + problem.param_R.names
    return MLEEstimate(
        Q=pick(Q),
        R=pick(R),
        method="mle",
        variant=f"exact likelihood, {recorded['initialization']} start",
        options=recorded,
        parameter_names=names,
        theta=pick(search.theta),
        n_samples=problem.z.shape[1],
        entry_names=structure.names,
        entries=pick(entries),
        parameter_covariance=pick(uncertainty.covariance),
        on_boundary=pick(np.asarray(search.at_zero.any(axis=1))),
        notes=notes,
        structure=structure,
        log_likelihood=pick(loglik),
        aic=pick(2.0 * k - 2.0 * loglik),
        bic=pick(k * np.log(np.maximum(samples, 1)) - 2.0 * loglik),
        converged=pick(search.converged),
        iterations=pick(search.iterations),
        at_zero=pick(search.at_zero),
        variances=problem.is_log.copy(),
        information=pick(uncertainty.information),
        n_observed=pick(n_scalars.astype(np.int64)),
        n_evaluations=problem.n_evaluations,
    )


def _notes(
    problem: _Problem,
    search: _Search,
    uncertainty: _Uncertainty,
    fell_back: BoolArray,
    batch: Batch,
) -> tuple[str, ...]:
    notes = []
    names = problem.structure.names
    zeros = search.at_zero
    if np.any(zeros):
        which = [names[j] for j in np.flatnonzero(zeros.any(axis=0))]
        where = "" if batch.single else f" in {int(zeros.any(axis=1).sum())} run(s)"
        notes.append(
            f"{', '.join(which)} at zero{where}: the likelihood is highest there (the one-sided "
            "derivative at zero is negative); its confidence interval is one-sided, [0, upper]."
        )
    unbounded = zeros & ~np.isfinite(np.diagonal(uncertainty.covariance, axis1=1, axis2=2))
    if np.any(unbounded & ~uncertainty.flat[:, None]):
        which = [names[j] for j in np.flatnonzero(unbounded.any(axis=0))]
        notes.append(
            f"{', '.join(which)}: the likelihood curves upward at zero, so there is no Wald "
            "bound (its upper limit is NaN); the other standard errors are those of the fit "
            "with it at zero. A likelihood-ratio bound (refit with it fixed) is the honest "
            "interval there."
        )
    if np.any(uncertainty.flat):
        where = "" if batch.single else f" in {int(uncertainty.flat.sum())} run(s)"
        notes.append(
            f"the information is singular{where}: the likelihood is flat in some "
            "direction, so those standard errors are NaN (fix a parameter or use a simpler "
            "structure)."
        )
    if np.any(fell_back):
        notes.append(
            f"Newton's method stalled or ran out of iterations in {int(fell_back.sum())} run(s); "
            "they were finished by BFGS on the exact score."
        )
    return tuple(notes)


def log_likelihood(
    model: LinearModel,
    Q: ArrayLike,
    R: ArrayLike,
    measurements: ArrayLike,
    *,
    inputs: ArrayLike | None = None,
    x0: ArrayLike | None = None,
    P0: ArrayLike | None = None,
) -> Any:
    """Exact Gaussian log-likelihood of the measurements under ``(Q, R)``.

    The prediction-error decomposition of the Kalman filter from ``x0`` (zeros)
    and ``P0``; without ``P0`` the first state is drawn from the stationary
    distribution for a stable ``F``, and the unstable modes are diffuse otherwise
    (see :class:`MLEOptions`). NaN entries are missing.

    Parameters
    ----------
    model : LinearModel
    Q, R : array_like
    measurements : (N, p) or (n_runs, N, p) array_like
    inputs : (N, m) or (n_runs, N, m) array_like, optional
    x0 : (n,) or (n_runs, n) array_like, optional
    P0 : (n, n) array_like, optional

    Returns
    -------
    float or (n_runs,) ndarray

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, simulate, log_likelihood
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> z = simulate(model, 0.5, 1.0, 1000, rng=0)
    >>> bool(log_likelihood(model, 0.5, 1.0, z) > log_likelihood(model, 2.0, 0.2, z))
    True
    """
    check_model(model)
    batch, ub, x, unit = _checked_data(model, Data(measurements, inputs, x0))
    Q_arr = as_covariance(Q, "Q", model.n_noise) / unit**2
    R_arr = as_covariance(R, "R", model.n_outputs) / unit**2
    zb, ub, x = batch.runs / unit, ub / unit, x / unit  # exact: a power of two
    runs = zb.shape[0]
    kind, P0_arr = _initialization(model, MLEOptions(P0=P0))
    P0_arr = None if P0_arr is None else P0_arr / unit**2
    noise = NoiseDerivatives(
        np.broadcast_to(Q_arr, (runs, *Q_arr.shape)),
        np.broadcast_to(R_arr, (runs, *R_arr.shape)),
        np.zeros((runs, 0, *Q_arr.shape)),
        np.zeros((runs, 0, *R_arr.shape)),
    )
    start = first_state(kind, model, x, P0_arr, noise, _first_error(model, zb, ub, x))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        out = likelihood_pass(model, zb, np.asarray(ub), start, noise, with_score=False)
    if not np.all(np.isfinite(out.log_likelihood)):
        raise CovarianceError(
            "the log-likelihood is undefined for this Q and R: an innovation covariance is "
            "singular or not finite (R = 0 with no process noise reaching a measured output, "
            "or covariances beyond float64); give an R with positive variances."
        )
    value = batch.pick(out.log_likelihood - out.n_observed * np.log(unit))
    return float(value) if batch.single else value


class LikelihoodRatioTest(NamedTuple):
    """A likelihood-ratio test of a restricted structure against a more general one.

    Attributes
    ----------
    statistic : float or (n_runs,) ndarray
        ``2 (log L_general - log L_restricted)``.
    df : int
        Difference in free parameters.
    p_value : float or (n_runs,) ndarray
        ``P(chi2_df > statistic)``; conservative (too large) when the restriction
        puts a variance on the boundary, where the null distribution is a mixture
        of chi-square laws.
    """

    statistic: Any
    df: int
    p_value: Any


def likelihood_ratio_test(restricted: MLEEstimate, general: MLEEstimate) -> LikelihoodRatioTest:
    """Test a restricted structure (e.g. diagonal ``Q``) against a general one (full ``Q``).

    Both estimates must come from ``method="mle"`` on the same measurements, with
    the restricted structure nested in the general one.

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel, NoiseStructure, estimate, simulate
    >>> from filterpy_noisecov import likelihood_ratio_test
    >>> model = LinearModel([[0.8, 0.1], [0.0, 0.6]], np.eye(2))
    >>> z = simulate(model, np.diag([0.5, 0.3]), np.eye(2), 3000, rng=2)
    >>> diagonal = estimate(model, z, method="mle", structure=NoiseStructure(Q="diagonal"))
    >>> full = estimate(model, z, method="mle")
    >>> test = likelihood_ratio_test(diagonal, full)
    >>> test.df, bool(test.p_value > 0.01)
    (1, True)
    """
    for name, est in (("restricted", restricted), ("general", general)):
        if not isinstance(est, MLEEstimate):
            raise ModelError(
                f"{name} must be an estimate from method='mle', got {type(est).__name__}."
            )
    df = len(general.entry_names) - len(restricted.entry_names)
    if df <= 0:
        raise ModelError(
            f"the general structure must have more free parameters than the restricted one "
            f"({len(general.entry_names)} vs {len(restricted.entry_names)}); swap the arguments."
        )
    if restricted.n_samples != general.n_samples or np.shape(restricted.Q) != np.shape(general.Q):
        raise ModelError("both estimates must come from the same measurements.")
    statistic = 2.0 * (np.asarray(general.log_likelihood) - np.asarray(restricted.log_likelihood))
    statistic = np.maximum(statistic, 0.0)  # a nested maximum cannot be lower (round-off)
    p_value = scipy.stats.chi2.sf(statistic, df)
    if np.ndim(statistic) == 0:
        return LikelihoodRatioTest(float(statistic), df, float(p_value))
    return LikelihoodRatioTest(statistic, df, p_value)


@documented(MLEOptions)
def estimate_mle(
    model: LinearModel,
    measurements: ArrayLike,
    *,
    inputs: ArrayLike | None = None,
    x0: ArrayLike | None = None,
    **options: Any,
) -> MLEEstimate:
    """Estimate Q and R by maximising the exact Gaussian likelihood of the measurements.

    Works for time-invariant and time-varying models, with known inputs, missing
    measurements (NaN rows or entries, masked arrays, None) and a batch of logs
    (all runs stepped together). Starts from the correlation method's estimate
    (two passes, the second with the gain of the first, or one with the gain of
    ``Q0``, ``R0`` when they are given); with missing measurements or a
    time-varying model, where CM is not available, ``Q0`` and ``R0`` are required
    and are the start.

    Parameters
    ----------
    model : LinearModel
    measurements : (N, p) or (n_runs, N, p) array_like
        NaN marks a missing value.
    inputs : (N, m) or (n_runs, N, m) array_like, optional
        Known inputs (required when the model has ``B``/``D``).
    x0 : (n,) or (n_runs, n) array_like, optional
        Mean of the first state (zeros).
    {options}

    Returns
    -------
    MLEEstimate
        ``entries`` with standard errors from the observed information,
        ``log_likelihood``, ``aic``, ``bic``, ``converged`` and
        :meth:`MLEEstimate.confidence_intervals`.

    Raises
    ------
    ModelError
        An unstable ``F`` with the stationary start (give ``P0``), or no
        starting point where CM cannot give one.
    IdentifiabilityError
        A structure the data cannot determine.

    Warns
    -----
    ConvergenceWarning
        A run that did not converge.
    ShortLogWarning
        A standard error above half its parameter's size.
    StartWarning
        The first measurement far outside the prior ``x0``, ``P0``.

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, simulate, estimate_mle
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> z = simulate(model, 0.5, 1.0, 2000, rng=1)
    >>> est = estimate_mle(model, z)
    >>> bool(abs(est.Q[0, 0] - 0.5) < 3 * est.standard_errors[0]), bool(est.converged)
    (True, True)
    """
    opts = cast(MLEOptions, make_options("mle", options))
    return run_mle(model, Data(measurements, inputs, x0), opts)


MLE = register(
    Estimator(
        "mle",
        MLEOptions,
        run_mle,
        "maximum likelihood: exact Gaussian likelihood, Newton on the exact score",
    )
)
