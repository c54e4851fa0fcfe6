"""The correlation-method start of nonlinear tuning: CM on the filter's own linearisation.

Linearised along its trajectory, a UKF or EKF with gains ``K_k`` is a time-varying
innovation filter of the model ``x[k+1] = F_k x[k] + G w[k]``, ``z[k] = H_k x[k] + v[k]``:
its prediction errors follow ``eps[k+1] = F_k (I - K_k H_k) eps[k] + G w[k] - F_k K_k v[k]``
and its innovations ``y_k = H_k eps[k] + v[k]`` have autocovariances linear in
``(Q, R)``. The time-varying correlation method of the missing-data case
(:mod:`filterpy_noisecov.estimators._design_tv`) fits them from the filter's logged
innovations in one least-squares solve, without another pass of the filter. The answer
is only as good as the linearisation (and is PSD-constrained), which is why it is a
*start* for the likelihood, not the estimate; it is fitted twice, the second time on the
linearisation of the first answer (a 10x-off guess makes a noisy first round).
:func:`starting_point` evaluates the guess and the CM answer and keeps the better.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from .._linalg import FloatArray
from .._model import LinearModel, ResolvedStructure
from .._nonlinear_pass import Linearisation, PassOutput
from ..exceptions import ModelError, NoiseCovError
from ._cm_gaps import cm_from_gapped_innovations
from ._design import DEFAULT_RANK_RTOL, default_n_lags
from ._nonlinear_mle import NonlinearProblem

__all__ = ["linearised_cm", "starting_point"]


def linearised_cm(
    linearisation: Linearisation,
    innovations: FloatArray,
    noise_input: FloatArray,
    structure: ResolvedStructure,
    run: int = 0,
) -> tuple[FloatArray, FloatArray]:
    """``(Q, R)`` (``Q`` in the coordinates of ``noise_input``) by the time-varying CM on the
    linearisation of parameter set ``run`` and its innovations ``(N, p)`` (NaN: missing).

    Raises whatever the correlation method raises (an unidentifiable structure, too short
    a log, an unstable linearisation); the caller falls back to the filter's own guess.
    """
    F = linearisation.F[run]
    H = linearisation.H[run]
    gains = linearisation.gains[run]
    N = F.shape[0]
    model = LinearModel(F, H, G=noise_input)
    mean_model = LinearModel(F.mean(axis=0), H.mean(axis=0), G=noise_input)
    lags = default_n_lags(mean_model)
    burn = min(max(2 * F.shape[1], 5), N // 10)
    recorded = {
        "gain": "the nonlinear filter's own gains along its trajectory",
        "constraint": "psd",
        "structure_Q": structure.Q.kind,
        "structure_R": structure.R.kind,
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a start: the likelihood reports on the answer
        est = cm_from_gapped_innovations(
            model, innovations, gains, lags, burn, structure, "psd", DEFAULT_RANK_RTOL, recorded
        )
    return np.asarray(est.Q), np.asarray(est.R)


def _one(values: FloatArray) -> Any:
    """A float for one run, the array for a batch."""
    return float(values[0]) if values.shape[0] == 1 else np.asarray(values)


def starting_point(
    problem: NonlinearProblem,
    R0: FloatArray,
    name: str,
    Qw0: FloatArray,
    runs: int,
    start: str,
    passes: Callable[..., PassOutput],
) -> tuple[FloatArray, PassOutput, list[str], list[tuple[str, Any]], list[str]]:
    """``theta`` per run, its pass, which start each run took, the starts' likelihoods and
    notes.

    ``start="filter"``: the filter's own ``Qw0``, ``R0``. ``"cm"``: the CM answer (two
    rounds; a run where it fails keeps the guess). ``"auto"``: per run, whichever of the
    two has the higher likelihood. ``passes(Q, R, runs, linearise)`` runs the filter.
    """
    every = np.arange(runs)
    theta_f = problem.theta_of(np.repeat(Qw0[None], runs, 0), np.repeat(R0[None], runs, 0))
    Qw, R = problem.matrices(theta_f)
    G = problem.noise_input
    problem.n_passes += 1 if problem.batched else runs
    problem.n_evaluations += runs
    out_f = passes(G @ Qw @ G.T, R, every, start != "filter")
    notes: list[str] = []
    if not np.any(np.isfinite(out_f.log_likelihood)) and start == "filter":
        raise ModelError(
            f"the {name} breaks down on the log with its own Q and R (an innovation "
            "covariance S is not positive definite or a value is not finite); give the filter "
            "Q and R of the right size, or try start='cm'."
        )
    candidates: list[tuple[str, Any]] = [("filter", _one(out_f.log_likelihood))]
    if start == "filter":
        return theta_f, out_f, ["filter"] * runs, candidates, notes
    theta_c, cm_ok, ll_c, out_c, failures = _cm_start(problem, out_f, theta_f, Qw0, R0, passes)
    if failures:
        notes.append(
            f"the correlation-method start failed in {len(failures)} run(s) ({failures[0]}); "
            "those started from the filter's Q, R."
        )
    if start == "cm" and not np.any(cm_ok):
        raise ModelError(
            f"start='cm' failed: {failures[0] if failures else 'no finite estimate'}; use "
            "start='filter' (the filter's own Q, R)."
        )
    candidates.append(("cm", _one(ll_c)))
    take_c = _takes_cm(name, start, cm_ok, ll_c, out_f.log_likelihood)
    theta = np.where(take_c[:, None], theta_c, theta_f)
    first = out_f
    if out_c is not None and np.any(take_c):
        first = _merge(out_f, out_c, take_c, np.cumsum(cm_ok) - 1, np.arange(runs))
    labels = ["cm" if t else "filter" for t in take_c]
    return theta, first, labels, candidates, notes


def _cm_start(
    problem: NonlinearProblem,
    out_f: PassOutput,
    theta_f: FloatArray,
    Qw0: FloatArray,
    R0: FloatArray,
    passes: Callable[..., PassOutput],
) -> tuple[FloatArray, np.ndarray, FloatArray, PassOutput | None, list[str]]:
    """The CM start of every run: ``theta``, where it worked, its likelihood, its pass (of
    the runs where it worked) and the failures.

    Two rounds: the first on the guess's linearisation (a poor gain makes it noisy), the
    second on the linearisation of the first round's estimate, kept where it is better.
    """
    runs = theta_f.shape[0]
    every = np.arange(runs)
    theta_c, cm_ok, failures = _cm_round(problem, out_f, theta_f, Qw0, R0)
    ll_c = np.full(runs, np.nan)
    if not np.any(cm_ok):
        return theta_c, cm_ok, ll_c, None, failures
    out_1 = passes(*_filter_noise(problem, theta_c[cm_ok]), every[cm_ok], True)
    problem.n_passes += 1 if problem.batched else int(cm_ok.sum())
    problem.n_evaluations += int(cm_ok.sum())
    ll_c[cm_ok] = out_1.log_likelihood
    theta_2, ok_2, _ = _cm_round(problem, out_1, theta_c[cm_ok], Qw0, R0)
    if not np.any(ok_2):
        return theta_c, cm_ok, ll_c, _strip(out_1), failures
    rows = every[cm_ok][ok_2]
    out_2 = problem.evaluate(theta_2[ok_2], rows)
    better = out_2.log_likelihood > ll_c[rows]
    theta_c[rows[better]] = theta_2[ok_2][better]
    ll_c[rows[better]] = out_2.log_likelihood[better]
    taken = np.isin(np.arange(out_1.log_likelihood.size), np.flatnonzero(ok_2)[better])
    positions = np.cumsum(ok_2) - 1
    out_c = _merge(_strip(out_1), out_2, taken, positions, np.arange(out_1.log_likelihood.size))
    return theta_c, cm_ok, ll_c, out_c, failures


def _takes_cm(
    name: str, start: str, cm_ok: np.ndarray, ll_c: FloatArray, ll_f: FloatArray
) -> np.ndarray:
    """Per run: start from CM (better likelihood, asked for, or the guess breaks down)."""
    take_c = cm_ok & ((ll_c > ll_f) | (start == "cm") | ~np.isfinite(ll_f))
    take_c &= np.isfinite(np.where(cm_ok, ll_c, -np.inf))
    if not np.all(np.isfinite(np.where(take_c, ll_c, ll_f))):
        raise ModelError(
            f"the {name} breaks down on the log with its own Q and R and with the "
            "correlation method's start; give the filter Q and R of the right size."
        )
    return take_c


def _filter_noise(problem: NonlinearProblem, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``Q`` in the filter's coordinates and ``R`` of ``theta``."""
    Qw, R = problem.matrices(theta)
    G = problem.noise_input
    return G @ Qw @ G.T, R


def _strip(out: PassOutput) -> PassOutput:
    return PassOutput(out.log_likelihood, out.innovations, out.covariances, out.states)


def _cm_round(
    problem: NonlinearProblem,
    out: PassOutput,
    theta: FloatArray,
    Qw0: FloatArray,
    R0: FloatArray,
) -> tuple[FloatArray, np.ndarray, list[str]]:
    """CM on the linearisation of each parameter set of ``out``: ``theta`` (the input where
    it failed), which succeeded, and the failures. A zero variance of the (PSD-constrained)
    CM answer is lifted to a thousandth of the guess's (a logarithm has no zero)."""
    lin = out.linearisation
    if lin is None:  # the passes of a CM round are run with linearise=True
        raise ValueError("the correlation-method start needs the pass's linearisation")
    theta = theta.copy()
    ok = np.zeros(theta.shape[0], dtype=bool)
    failures: list[str] = []
    for r in range(theta.shape[0]):
        try:
            Qc, Rc = linearised_cm(
                lin, out.innovations[r], problem.noise_input, problem.structure, run=r
            )
        except (NoiseCovError, np.linalg.LinAlgError) as exc:
            failures.append(str(exc))
            continue
        lifted = problem.theta_of((Qc + 1e-3 * Qw0)[None], (Rc + 1e-3 * R0)[None])[0]
        if np.all(np.isfinite(lifted)):
            theta[r], ok[r] = lifted, True
    return theta, ok, failures


def _merge(
    a: PassOutput, b: PassOutput, take_b: np.ndarray, pos: np.ndarray, index: np.ndarray
) -> PassOutput:
    """``a`` with the runs ``take_b`` replaced by ``b[pos]``."""
    pick = np.where(take_b, pos, 0)

    def mix(x: FloatArray, y: FloatArray) -> FloatArray:
        shape = (-1,) + (1,) * (x.ndim - 1)
        return np.where(take_b.reshape(shape), y[pick], x[index])

    return PassOutput(
        mix(a.log_likelihood, b.log_likelihood),
        mix(a.innovations, b.innovations),
        mix(a.covariances, b.covariances),
        mix(a.states, b.states),
    )
