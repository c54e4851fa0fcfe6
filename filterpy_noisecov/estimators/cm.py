"""Correlation method (CM): autocovariance least squares on fixed-gain innovations.

The measurements run through a fixed-gain filter; the sample autocovariances
of its innovations are linear in ``(Q, R)`` (``C = A theta + offset``, see
:mod:`filterpy_noisecov.estimators._design`), and ``theta`` solves the
least-squares fit (:mod:`filterpy_noisecov.estimators._solve`), optionally
refined with the gain of the estimate (:mod:`filterpy_noisecov.estimators._refine`).

References
----------
B. J. Odelson, M. R. Rajamani, J. B. Rawlings, "A new autocovariance
least-squares method for estimating noise covariances", Automatica 42 (2006).
J. Duník, M. Šimandl, "Estimation of state and measurement noise covariance
matrices by multi-step prediction", IFAC World Congress (2008) (the K = 0
predictor variant).
M. R. Rajamani, J. B. Rawlings, "Estimation of the disturbance structure from
data using semidefinite programming and optimal weighting", Automatica 45
(2009) (the PSD-constrained problem).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial
from typing import Any, ClassVar, cast

import numpy as np
from numpy.typing import ArrayLike

from .._arguments import as_initial_state, as_inputs, check_filter_gain
from .._autocovariance import check_lags, streamed_autocovariance
from .._gain import usable_filter
from .._linalg import FloatArray
from .._model import LinearModel, NoiseStructure, check_model
from .._result import CMEstimate
from .._threads import blas_limited
from .._validation import (
    as_covariance,
    as_float_array,
    as_matrix,
    as_time_series,
    check_count,
    check_informative,
    data_scale,
    root_mean_square,
)
from ..exceptions import DataError, DimensionError, ModelError, UnstableFilterError
from ._cm_checks import check_start, warn_capped_burn_in
from ._cm_gaps import GappedPass, cm_from_gapped_innovations, time_varying_gains
from ._dask_cm import batched_dask, is_dask_array, is_dask_data
from ._dask_fleet import DaskFleet, DaskPass
from ._design import (
    DEFAULT_RANK_RTOL,
    check_rank_rtol,
    cm_design,
    default_burn_in,
    default_n_lags,
    identifiable_design,
    observability_index,
)
from ._fleet import Fleet, FleetPass, is_fleet
from ._memo import _resolved, cached_design, default_lags, gain_facts
from ._refine import (
    DEFAULT_MAX_ITERATIONS,
    DEFAULT_TOLERANCE,
    check_refine,
    check_tolerance,
    refined,
    share_scaled,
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
from ._solve import Constraint, check_constraint, cm_parameter_covariance, solve_cm

__all__ = [
    "CM",
    "DEFAULT_MAX_ITERATIONS",
    "DEFAULT_RANK_RTOL",
    "DEFAULT_TOLERANCE",
    "CMOptions",
    "Constraint",
    "cm_design",
    "cm_parameter_covariance",
    "default_burn_in",
    "default_n_lags",
    "estimate_cm",
    "estimate_cm_from_autocovariance",
    "observability_index",
    "run_cm",
]


@dataclass(frozen=True)
class CMOptions(Options):
    """Options of the correlation method.

    Parameters
    ----------
    filter_gain : (n, p) array_like, optional
        Filter-form gain ``L`` (filterpy's ``K``) of the innovation filter;
        zeros give the K = 0 predictor of Duník & Šimandl (needs a stable
        ``F``). Give this or the guesses ``Q0``, ``R0`` (their steady-state
        gain is used), not both.
    n_lags : int, optional
        Lags ``0 .. n_lags - 1`` fitted; default :func:`default_n_lags`
        (observability index + 1, at least 2).
    burn_in : int, optional
        Innovations dropped at the start; default :func:`default_burn_in`
        (until ``||Fbar^b|| <= 0.01``, at most 10 % of the log).
    constraint : {"psd", "none"}, default "psd"
        ``"psd"``: the least squares constrained to ``Q >= 0, R >= 0`` (equal
        to the unconstrained solution whenever that is PSD); ``"none"``: the
        unconstrained, unbiased solution (for Monte Carlo bias studies),
        with a warning when it is indefinite. The unconstrained solution is
        always in the result.
    rank_rtol : float, default 1e-9
        Relative threshold of the identifiability test.
    refine : bool, default False
        Re-estimate with the steady-state gain of each estimate until no
        parameter moves by more than ``tolerance`` standard errors (the gain
        matters for the variance: far-off guesses give an unbiased but noisy
        first pass). Recommended for one log from rough guesses; the tuning
        adapters and ``noisecov estimate`` do it. Runs per log, so a batch of
        logs needs ``refine=False`` (one vectorised pass).
    max_iterations : int, default 5
        Most estimation passes when refining.
    tolerance : float, default 0.25
        Refinement stops when every parameter moved less than this many
        standard errors between two passes.
    per_log : bool, default False
        With a list of logs (a pooled fleet): also estimate each log on its own
        (same gain, lags and burn-in), in ``result.per_log``.
    """

    filter_gain: ArrayLike | None = None
    n_lags: int | None = cli_option(None, count_flag(1), "autocovariance lags (default: n + 1)")
    burn_in: int | None = cli_option(None, count_flag(0), "innovations dropped at the start")
    constraint: Constraint = "psd"
    rank_rtol: float = DEFAULT_RANK_RTOL
    refine: bool = False
    max_iterations: int = cli_option(
        DEFAULT_MAX_ITERATIONS, count_flag(1), "most refinement passes (5)"
    )
    tolerance: float = cli_option(
        DEFAULT_TOLERANCE, positive_flag, "refinement stops below this many standard errors"
    )

    per_log: bool = False

    TUNING: ClassVar[dict[str, Any]] = {"refine": True}


def resolve_gain(
    model: LinearModel,
    filter_gain: ArrayLike | None,
    Q0: ArrayLike | None,
    R0: ArrayLike | None,
    n_samples: int = 0,
) -> tuple[FloatArray, str, tuple[str, ...]]:
    """The innovation filter's gain, how it was chosen, and notes on what was adjusted.

    From guesses ``Q0``, ``R0`` the gain is their usable steady-state filter
    (:func:`filterpy_noisecov._gain.usable_filter`: ``R0`` floored, ``Q0`` lifted
    where it would leave a mode uncorrected), so singular guesses still start
    a stabilising filter.
    """
    if filter_gain is not None:
        if Q0 is not None or R0 is not None:
            raise ModelError(
                "pass either filter_gain or the initial guesses Q0 and R0, not both: the "
                "guesses only serve to compute a steady-state gain."
            )
        L = check_filter_gain(model, filter_gain, radius=_cached_radius(model))
        return L, "K = 0 predictor" if not np.any(L) else "given filter gain", ()
    if Q0 is None or R0 is None:
        raise ModelError(
            "the correlation method needs an innovation filter: pass filter_gain (filter form, "
            "e.g. np.zeros((n_states, n_outputs)) for the K = 0 predictor) or both Q0 and R0 "
            "(their steady-state Kalman gain is used)."
        )
    Q0_arr = as_covariance(Q0, "Q0", model.n_noise)
    R0_arr = as_covariance(R0, "R0", model.n_outputs)
    usable = usable_filter(model, Q0_arr, R0_arr, n_samples=max(n_samples, 1))
    notes = tuple(f"starting gain: {line}" for line in usable.describe() if "exceeds" not in line)
    return check_filter_gain(model, usable.gain.filter_gain), "steady-state gain of Q0, R0", notes


def _cached_radius(model: LinearModel) -> Callable[[FloatArray], float]:
    """``rho(F - K_p H)`` of a gain, remembered with its other facts."""
    return lambda L: gain_facts(model, L).spectral_radius


def _check_refinement_options(o: CMOptions, refining: bool) -> None:
    """max_iterations and tolerance steer the refinement: refuse them without it."""
    changed = [
        f"{name}={value!r}"
        for name, value, default in (
            ("max_iterations", o.max_iterations, DEFAULT_MAX_ITERATIONS),
            ("tolerance", o.tolerance, DEFAULT_TOLERANCE),
        )
        if value != default
    ]
    if changed and not refining:
        raise ModelError(
            f"{' and '.join(changed)} steer(s) the refinement, which is off (refine=False: one "
            "pass); pass refine=True as well, or drop them."
        )


@blas_limited  # small, skinny products throughout: a second BLAS thread only waits
def run_cm(model: LinearModel, data: Data, options: CMOptions) -> CMEstimate:
    """The correlation method's entry function (see :func:`estimate_cm`)."""
    check_model(model)
    for need in (model.require_discrete, model.require_noise_inputs):
        need("the correlation method")
    o = options
    if is_dask_data(data.measurements):  # a task graph per pass (see _dask_cm)
        if is_dask_array(data.measurements) and np.ndim(data.measurements) == 3:
            return batched_dask(run_cm, model, data, o)
        return _run_fleet(model, data, o)
    if is_fleet(data.measurements, model.n_outputs):
        return _run_fleet(model, data, o)
    if o.per_log is not False:
        raise ModelError(
            f"per_log={o.per_log!r} applies to a list of logs (a pooled fleet), whose logs it "
            "also estimates one by one; an (n_runs, N, p) array already gives one estimate per "
            "run (pass list(measurements) to pool them), and a single log has no other."
        )
    z, rms = _measurements(model, data)
    one_pass: _Pass | GappedPass
    share = None
    if rms is None or model.is_time_varying:  # the time-varying design of the gaps (or model)
        share = _reporting_share(z)
        start_gain, gain_source, notes = _gapped_gain(model, o, z.shape[-2])
        refining = check_refine(o.refine, z.ndim == 3)
        _check_refinement_options(o, refining)
        recorded = _recorded_options(model, data, o, refining, None)
        one_pass = GappedPass.of(model, data, z, o, refining, recorded)
    else:
        start_gain, gain_source, notes = resolve_gain(model, o.filter_gain, o.Q0, o.R0, z.shape[-2])
        check_informative(z, "measurements", finite=True)  # a finite RMS: no NaN
        one_pass = _Pass.of(model, data, z, o, rms)
    if not one_pass.refining:
        est = _first_pass(model, one_pass, start_gain, gain_source, o, share, z.shape[-2])
        if o.filter_gain is None and z.ndim == 2:
            notes += (
                "one pass with the gain of Q0, R0; refine=True re-estimates with the gain of "
                "the estimate (lower variance when the guesses are far off)",
            )
        return replace(est, notes=est.notes + notes) if notes else est  # replace copies arrays
    start_covariances = None
    if o.Q0 is not None and o.R0 is not None:  # resolve_gain has checked them
        start_covariances = (
            as_covariance(o.Q0, "Q0", model.n_noise),
            as_covariance(o.R0, "R0", model.n_outputs),
        )
    max_iterations = one_pass.recorded["max_iterations"]  # checked with the other options
    tolerance = one_pass.recorded["tolerance"]
    return refined(
        model,
        one_pass,
        start_gain,
        gain_source,
        notes,
        max_iterations,
        tolerance,
        start_covariances,
        share,
        z.shape[-2],
    )


def _run_fleet(model: LinearModel, data: Data, o: CMOptions) -> CMEstimate:
    """CM pooled over a list of logs (see :mod:`filterpy_noisecov.estimators._fleet`)."""
    fleet: Fleet | DaskFleet
    one_pass: FleetPass | DaskPass
    if is_dask_data(data.measurements):
        fleet = DaskFleet.of(model, data)
    else:
        fleet = Fleet.of(model, data, check_start)
    share = fleet.reporting_share() if fleet.any_missing else None
    gain, source, notes = _gapped_gain(model, o, fleet.shortest)
    refining = check_refine(o.refine, False)  # one pooled estimate: refinable
    _check_refinement_options(o, refining)
    recorded = _recorded_options(model, data, o, refining, None)
    if isinstance(fleet, DaskFleet):
        one_pass = DaskPass.of(model, fleet, o, refining, recorded)
    else:
        one_pass = FleetPass.of(model, fleet, o, refining, recorded)
    if not refining:
        est = _first_pass(model, one_pass, gain, source, o, share, fleet.shortest)
        if o.filter_gain is None:
            notes += (
                "one pass with the gain of Q0, R0; refine=True re-estimates with the gain of "
                "the pooled estimate (lower variance when the guesses are far off)",
            )
        return replace(est, notes=est.notes + notes) if notes else est
    start_covariances = None
    if o.Q0 is not None and o.R0 is not None:  # resolve_gain has checked them
        start_covariances = (
            as_covariance(o.Q0, "Q0", model.n_noise),
            as_covariance(o.R0, "R0", model.n_outputs),
        )
    return refined(
        model,
        one_pass,
        gain,
        source,
        notes,
        recorded["max_iterations"],
        recorded["tolerance"],
        start_covariances,
        share,
        fleet.shortest,
    )


def _measurements(model: LinearModel, data: Data) -> tuple[FloatArray, float | None]:
    """The measurement log and, when it misses no entry, its RMS (None: NaN, None or
    masked entries are missing samples).

    One pass over the values: the RMS, which is finite exactly when every value is
    (it is scaled where squares would overflow); only a log for which it is not is looked
    at again, for missing entries (NaN) or infinities (refused).
    """
    read = partial(as_time_series, data.measurements, "measurements", model.n_outputs)
    z = read(channel_name="n_outputs", allow_missing=True, check_values=False)
    rms = root_mean_square(z)
    if np.isfinite(rms):
        return z, rms
    read(channel_name="n_outputs", allow_missing=True)  # refuses infinities, names them
    return z, None


def _recorded_options(
    model: LinearModel, data: Data, o: CMOptions, refining: bool, lags: int | None
) -> dict[str, Any]:
    """The checked options a CM result records (``lags`` None: checked here, default later)."""
    check_constraint(o.constraint)
    if lags is None and o.n_lags is not None:
        lags = check_lags(o.n_lags)
    if o.burn_in is not None:
        check_count(o.burn_in, "burn_in", minimum=0)
    return {
        "n_lags": lags,
        "constraint": o.constraint,
        "rank_rtol": check_rank_rtol(o.rank_rtol),
        "x0_given": data.x0 is not None,
        "inputs_given": data.inputs is not None,
        "refine": refining,
        "max_iterations": check_count(o.max_iterations, "max_iterations"),
        "tolerance": check_tolerance(o.tolerance),
    }


def _first_pass(
    model: LinearModel,
    one_pass: Callable[[FloatArray, str], CMEstimate],
    gain: FloatArray,
    source: str,
    o: CMOptions,
    share: FloatArray | None,
    n_samples: int,
) -> CMEstimate:
    """One pass with the start gain; on a gapped log whose filter diverges through the gaps
    with the gain of ``Q0``, ``R0``, one with the gain of ``R0`` per reporting share."""
    try:
        return one_pass(gain, source)
    except UnstableFilterError:
        if share is None or o.filter_gain is not None or o.Q0 is None or o.R0 is None:
            raise
    R0 = share_scaled(as_covariance(o.R0, "R0", model.n_outputs), share)
    L, _, _ = resolve_gain(model, None, o.Q0, R0, n_samples)
    return one_pass(L, source + ", R0 per reporting share (the plain gain diverges in the gaps)")


def _reporting_share(z: FloatArray) -> FloatArray:
    """The share of samples in which each output reports, ``(p,)`` (over all runs)."""
    observed = ~np.isnan(z.reshape(-1, z.shape[-1]))
    return np.asarray(observed.mean(axis=0))


def _gapped_gain(
    model: LinearModel, o: CMOptions, n_samples: int
) -> tuple[FloatArray, str, tuple[str, ...]]:
    """The innovation filter's gain for a gapped log or a time-varying model.

    A time-invariant model takes the gap-free choice (the filter masks the gain through
    the gaps; see :func:`_first_pass` for a gain that diverges there). A time-varying one
    takes a given constant gain, or the Kalman gains of ``Q0``, ``R0`` along the model
    (one per step).
    """
    if not model.is_time_varying:
        return resolve_gain(model, o.filter_gain, o.Q0, o.R0, n_samples)
    if o.filter_gain is not None:
        if o.Q0 is not None or o.R0 is not None:
            raise ModelError(
                "pass either filter_gain or the initial guesses Q0 and R0, not both: the "
                "guesses only serve to compute the filter's gains."
            )
        L = as_matrix(
            o.filter_gain, "filter_gain", (model.n_states, model.n_outputs), allow_scalar=True
        )
        return L, "given filter gain", ()
    if o.Q0 is None or o.R0 is None:
        raise ModelError(
            "the correlation method needs an innovation filter: pass filter_gain (filter form, "
            "(n_states, n_outputs)) or both Q0 and R0 (their Kalman gains along the "
            "time-varying model are used)."
        )
    Q0 = as_covariance(o.Q0, "Q0", model.n_noise)
    R0 = as_covariance(o.R0, "R0", model.n_outputs, positive_definite=True)
    gains = time_varying_gains(model, Q0, R0, n_samples)
    return gains, "Kalman gains of Q0, R0 along the time-varying model", ()


@dataclass(frozen=True, eq=False)
class _Pass:
    """One CM pass for a given gain, on data checked (and scaled) once."""

    model: LinearModel
    z: FloatArray
    u: FloatArray
    start: FloatArray
    scale: float
    lags: int
    fixed_burn: int | None
    options: CMOptions
    refining: bool
    recorded: dict[str, Any]

    @classmethod
    def of(cls, model: LinearModel, data: Data, z: FloatArray, o: CMOptions, rms: float) -> _Pass:
        """Check the inputs and the options, and scale data near the ends of float64
        (``rms``: the measurements' RMS, which both checks below need)."""
        u = as_inputs(model, data.inputs, z)
        start = as_initial_state(model, data.x0, z.shape[:-2])
        check_start(model, z, u, start, rms)
        scale = data_scale(z, rms)
        if scale != 1.0:  # exact (a power of two): the autocovariances stay inside float64
            z, u, start = z / scale, u / scale, start / scale
        lags = default_lags(model) if o.n_lags is None else check_lags(o.n_lags)
        fixed_burn = None if o.burn_in is None else check_count(o.burn_in, "burn_in", minimum=0)
        refining = check_refine(o.refine, z.ndim == 3)
        _check_refinement_options(o, refining)
        recorded = _recorded_options(model, data, o, refining, lags)
        return cls(model, z, u, start, scale, lags, fixed_burn, o, refining, recorded)

    def __call__(self, L: FloatArray, source: str) -> CMEstimate:
        """The estimate with filter gain ``L`` (``source`` says where it came from)."""
        model, n_samples, lags = self.model, self.z.shape[-2], self.lags
        facts = gain_facts(model, L)
        burn = facts.burn_in(n_samples) if self.fixed_burn is None else self.fixed_burn
        if self.fixed_burn is None:
            warn_capped_burn_in(facts, burn)
        if n_samples - burn < 2 * lags:
            raise DataError(
                f"too few samples for the lags: {n_samples} samples, burn-in {burn}, so "
                f"{n_samples - burn} innovations remain but n_lags = {lags} needs at least "
                f"{2 * lags}; use a longer log or fewer lags."
            )
        o = self.options
        design = cached_design(model, L, lags, o.structure, self.recorded["rank_rtol"])
        C_hat = streamed_autocovariance(
            model, self.z, L, self.u, self.start, lags, burn, kernel=facts.kernel
        )
        used = self.recorded | {
            "gain": source,
            "burn_in": burn,
            "structure_Q": design.structure.Q.kind,
            "structure_R": design.structure.R.kind,
        }
        return solve_cm(
            design,
            C_hat,
            o.constraint,
            used,
            n_samples=n_samples,
            burn_in=burn,
            scale2=self.scale**2,
            facts=facts,
        )


@documented(CMOptions)
def estimate_cm(
    model: LinearModel,
    measurements: ArrayLike,
    *,
    inputs: ArrayLike | None = None,
    x0: ArrayLike | None = None,
    **options: Any,
) -> CMEstimate:
    """Estimate Q and R by autocovariance least squares (the correlation method).

    The measurements run through a fixed-gain filter; the sample
    autocovariances of its innovations are linear in ``(Q, R)``
    (``C = A theta + offset``), and ``theta`` solves the least-squares fit.
    Any gain with ``F - K_p H`` stable gives consistent estimates; the variance
    depends on it (a gain near the optimal one is best).

    Parameters
    ----------
    model : LinearModel
        Discrete-time, time-invariant model.
    measurements : (N, p) or (n_runs, N, p) array_like, or list of (N_i, p)
        Measurement log(s), time-first. A leading batch axis estimates every
        log separately in one vectorised call. A *list* (or tuple) of logs, of
        any lengths, is a fleet: one estimate pooled from all of them (the
        logs' lag sums add; see :class:`CMStatistics`), whatever their lengths,
        so a list of equal-length logs is pooled too (``np.stack(logs)`` for
        per-run estimates); ``per_log=True`` adds each log's own estimate.
        The default burn-in of a fleet is each log's default, the lags the
        largest default of its logs. A ``dask.array`` (or a list with some)
        runs as a task graph on the active Dask scheduler: a log chunked along
        time is filtered chunk by chunk in parallel, exactly (the default lags
        are then ``default_n_lags(model)``: the gap pattern is not read first).
    inputs : (N, m) or (n_runs, N, m) array_like, optional
        Known inputs (required when the model has ``B``/``D``); for a fleet a
        list with one ``(N_i, m)`` entry per log.
    x0 : (n,) or (n_runs, n) array_like, optional
        Prior state estimate ``x[0|-1]`` that starts the filter (zeros); for a
        fleet a list with one ``(n,)`` entry (or None) per log.
    {options}

    Returns
    -------
    CMEstimate
        With ``passes`` (estimation passes made) and ``refinement_converged``.

    Raises
    ------
    IdentifiabilityError
        The structure has more free parameters than the data can determine;
        the message names the invisible parameter combinations and the
        structures that would work.
    UnstableFilterError
        ``F - K_p H`` is not stable (or K = 0 with an unstable ``F``).
    DataError, DimensionError, CovarianceError, ModelError
        Bad data, shapes, guesses or options.

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel, simulate, estimate_cm
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> z = simulate(model, 0.5, 1.0, 100_000, rng=0)
    >>> est = estimate_cm(model, z, filter_gain=[[0.2]])
    >>> np.round([est.Q[0, 0], est.R[0, 0]], 1)
    array([0.5, 1. ])
    """
    return run_cm(
        model, Data(measurements, inputs, x0), cast(CMOptions, make_options("cm", options))
    )


#: The CM options that apply when the autocovariances are given directly.
AUTOCOVARIANCE_OPTIONS = ("structure", "constraint", "rank_rtol")


def estimate_cm_from_autocovariance(
    model: LinearModel,
    autocovariance: ArrayLike,
    *,
    filter_gain: ArrayLike,
    n_used: int | None = None,
    **options: Any,
) -> CMEstimate:
    """Solve the CM least squares from given autocovariances ``C[0..n_lags-1]``.

    Use it with autocovariances computed elsewhere (logged innovations, or the
    exact population values of :func:`theoretical_autocovariance`, which give
    back the true ``Q`` and ``R`` when the structure is identifiable).

    Parameters
    ----------
    model : LinearModel
    autocovariance : (n_lags, p, p) or (n_runs, n_lags, p, p) array_like
        ``C[j] = E[e[k+j] e[k]^T]`` of the innovations of ``filter_gain``.
    filter_gain : (n, p) array_like
        Filter-form gain that produced the innovations.
    n_used : int, optional
        Number of innovations behind the autocovariances (standard errors
        need it; without it they are NaN).
    **options
        ``structure``, ``constraint``, ``rank_rtol``: as in :func:`estimate_cm`.

    Examples
    --------
    >>> from filterpy_noisecov import (LinearModel, theoretical_autocovariance,
    ...                                estimate_cm_from_autocovariance)
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> C = theoretical_autocovariance(model, 0.5, 1.0, filter_gain=[[0.2]], n_lags=2)
    >>> est = estimate_cm_from_autocovariance(model, C, filter_gain=[[0.2]])
    >>> round(float(est.Q[0, 0]), 12), round(float(est.R[0, 0]), 12)
    (0.5, 1.0)
    """
    stray = sorted(set(options) - set(AUTOCOVARIANCE_OPTIONS))
    if stray:
        raise ModelError(
            f"option(s) {', '.join(stray)} do not apply to given autocovariances (only "
            f"{', '.join(AUTOCOVARIANCE_OPTIONS)} do); remove them."
        )
    o = cast(CMOptions, make_options("cm", options))
    check_model(model)
    model.require_discrete("the correlation method")
    model.require_time_invariant("the correlation method")
    L = check_filter_gain(model, filter_gain)
    C = as_float_array(autocovariance, "autocovariance")
    p = model.n_outputs
    if C.ndim not in (3, 4) or C.shape[-2:] != (p, p):
        raise DimensionError(
            f"autocovariance has shape {C.shape} but should be (n_lags, {p}, {p}) or "
            f"(n_runs, n_lags, {p}, {p})."
        )
    if not np.all(np.isfinite(C)):
        raise DataError("autocovariance contains NaN or infinite values.")
    lags = C.shape[-3]
    design = identifiable_design(model, L, lags, o.structure, o.rank_rtol)
    recorded = {
        "gain": "given filter gain",
        "n_lags": lags,
        "burn_in": 0,
        "constraint": check_constraint(o.constraint),
        "rank_rtol": float(o.rank_rtol),
        "structure_Q": design.structure.Q.kind,
        "structure_R": design.structure.R.kind,
    }
    used = 0 if n_used is None else check_count(n_used, "n_used", minimum=0)
    return solve_cm(design, C, o.constraint, recorded, n_samples=used, burn_in=0)


def cm_from_logged_innovations(
    model: LinearModel,
    innovations: FloatArray,
    *,
    filter_gain: ArrayLike,
    n_lags: int,
    burn_in: int,
    structure: NoiseStructure | None,
    **options: Any,
) -> CMEstimate:
    """CM from logged innovations with missing entries (NaN) of a fixed-gain filter that did
    not correct with them (a skipped update, or the observed part of a vector).

    Each lag is averaged over the pairs that exist and fitted with the time-varying design
    of the pattern (see :mod:`filterpy_noisecov.estimators._cm_gaps`); ``options`` as in
    :func:`estimate_cm_from_autocovariance`.
    """
    stray = sorted(set(options) - set(AUTOCOVARIANCE_OPTIONS) - {"structure"})
    if stray:
        raise ModelError(
            f"option(s) {', '.join(stray)} do not apply to logged innovations (only "
            f"{', '.join(AUTOCOVARIANCE_OPTIONS)} do); remove them."
        )
    o = cast(CMOptions, make_options("cm", options | {"structure": structure}))
    check_model(model)
    model.require_discrete("the correlation method")
    L = check_filter_gain(model, filter_gain)
    lags = check_lags(n_lags)
    burn = check_count(burn_in, "burn_in", minimum=0)
    resolved = _resolved(o.structure, model.n_noise, model.n_outputs)
    resolved.require_free_parameters()
    recorded = {
        "gain": "given filter gain",
        "constraint": check_constraint(o.constraint),
        "rank_rtol": check_rank_rtol(o.rank_rtol),
        "structure_Q": resolved.Q.kind,
        "structure_R": resolved.R.kind,
    }
    return cm_from_gapped_innovations(
        model, innovations, L, lags, burn, resolved, o.constraint, o.rank_rtol, recorded
    )


#: The registry entry of the correlation method.
CM = register(
    Estimator(
        "cm",
        CMOptions,
        run_cm,
        "correlation method: autocovariance least squares on fixed-gain innovations",
        fleets=True,
    )
)
