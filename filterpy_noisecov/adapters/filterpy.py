"""Tune a filterpy ``KalmanFilter`` (or anything with its attributes) from logged data.

Only attributes are read (``F, H, Q, R, B, M, x, P, dim_x, dim_z, alpha``), so
the maintained fork ``bayesian-filters`` works too. The caller's filter is
never modified: :func:`tune` returns a tuned deep copy, and
:func:`apply_tuning` is the explicit in-place alternative.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from .._autocovariance import sample_autocovariance
from .._identifiability import Hint, Vocabulary
from .._linalg import FloatArray, project_psd
from .._model import CovarianceStructure, LinearModel, NoiseStructure, StructureSpec
from .._nonlinear_result import NonlinearTuningReport
from .._tuning import TuningReport, tuning_report
from .._validation import as_float_array, short_repr
from ..estimators.cm import (
    cm_design,
    cm_from_logged_innovations,
    default_n_lags,
    estimate_cm_from_autocovariance,
)
from ..exceptions import DataError, DimensionError, IdentifiabilityError, ModelError
from ._common import TuningJob, reworded
from ._logs import as_measurement_log, filter_dims, is_saver, start_of_log
from ._nonlinear import is_nonlinear_filter
from ._nonlinear_tune import tune_nonlinear

QStructure = Literal["full", "diagonal", "scale", "factor"]

__all__ = [
    "FILTER_VOCABULARY",
    "FilterModel",
    "Tuned",
    "apply_tuning",
    "model_from_filter",
    "tune",
    "tune_from_innovations",
]

#: How the fixes of an unidentifiable structure are spelled for tune().
FILTER_VOCABULARY = Vocabulary(
    more_lags="more lags (n_lags={n_lags})",
    diagonal="a diagonal {symbol} ({lower}_structure='diagonal')",
    diagonal_both="diagonal Q and R (q_structure='diagonal', r_structure='diagonal')",
    drop_inputs=(
        "no process noise on {names} (q_structure=<NaN pattern with that row and column of Q "
        "fixed at 0>)"
    ),
    drop_item="state {i}",
    fix=(
        "{names} fixed at {values} (q_structure / r_structure=<matrix with those numbers and "
        "NaN marking the free entries>)"
    ),
    known="{symbol} known (r_structure=<the known R, no NaN>)",
    sources=(
        ("Q0", "kf.Q"),
        ("R0", "kf.R"),
        ("structure", "q_structure=... and r_structure=..."),
        ("P0", "kf.P, or the Saver's P_prior"),
    ),
)


class Tuned(NamedTuple):
    """``(filter, estimate)``: the tuned copy of the filter and the tuning report
    (:class:`NonlinearTuningReport` for a UKF or EKF)."""

    filter: Any
    estimate: TuningReport | NonlinearTuningReport


class FilterModel(NamedTuple):
    """What :func:`model_from_filter` reads from a filter.

    Attributes
    ----------
    model : LinearModel
        ``F, H, B`` of the filter, with ``G`` the noise input of ``q_structure``.
    structure : NoiseStructure
        The Q structure in ``G``'s coordinates (R: full; :func:`tune` sets it).
    noise_input : (n, g) ndarray
        ``G``: the filter's ``Q`` is ``G Qw G^T``.
    q_scale_basis : bool
        True for ``q_structure="scale"`` (one factor on ``kf.Q``).
    """

    model: LinearModel
    structure: NoiseStructure
    noise_input: FloatArray
    q_scale_basis: bool


def _matrix_attr(kf: Any, name: str, shape: tuple[int, int]) -> FloatArray:
    value = getattr(kf, name, None)
    if value is None:
        raise DimensionError(
            f"the filter has no attribute {name}; expected a filterpy KalmanFilter."
        )
    arr = as_float_array(value, f"kf.{name}")
    if arr.ndim != 2:
        if arr.ndim == 0 and shape[0] == shape[1]:
            fix = (
                f"filterpy adds a scalar {name} to every entry, so set "
                f"kf.{name} = np.eye({shape[0]}) * {float(arr):g}"
            )
        elif arr.size == shape[0] * shape[1]:
            fix = f"reshape it: kf.{name} = np.reshape(kf.{name}, {shape})"
        else:
            fix = f"give all {shape[0] * shape[1]} entries"
        raise DimensionError(
            f"kf.{name} has shape {arr.shape} (value {short_repr(arr.tolist())}) but must be a "
            f"2-D {shape} array: {fix}."
        )
    if arr.shape != shape:
        raise DimensionError(f"kf.{name} has shape {arr.shape} but should be {shape}.")
    if not np.all(np.isfinite(arr)):
        raise DataError(f"kf.{name} contains NaN or infinite values; all entries must be finite.")
    return arr


def model_from_filter(kf: Any, q_structure: QStructure | StructureSpec = "full") -> FilterModel:
    """The :class:`LinearModel` and noise structure a filterpy filter describes.

    Parameters
    ----------
    kf : filterpy.kalman.KalmanFilter
        Or any object with its attributes.
    q_structure : {"full", "diagonal", "scale", "factor"} or structure spec
        ``"full"`` or ``"diagonal"`` (Q in state coordinates), ``"scale"``
        (Q = c * kf.Q, one parameter: the ``var`` of ``Q_discrete_white_noise``),
        ``"factor"`` (Q = G Qw G^T on the range of ``kf.Q`` with a full ``Qw``),
        or any :class:`NoiseStructure` spec for Q (e.g. a NaN pattern).

    Returns
    -------
    FilterModel

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy.kalman import KalmanFilter
    >>> from filterpy.common import Q_discrete_white_noise
    >>> from filterpy_noisecov.adapters.filterpy import model_from_filter
    >>> kf = KalmanFilter(dim_x=2, dim_z=1)
    >>> kf.Q = Q_discrete_white_noise(2, dt=1.0, var=1.0)
    >>> model_from_filter(kf, "scale").noise_input.shape  # kf.Q has rank 1
    (2, 1)
    """
    alpha_value = getattr(kf, "alpha", 1.0)
    if isinstance(alpha_value, bool) or not isinstance(alpha_value, (int, float, np.number)):
        raise ModelError(f"kf.alpha is {alpha_value!r}; expected a number (1 for a plain filter).")
    alpha = float(alpha_value)
    if alpha != 1.0:
        raise ModelError(
            f"kf.alpha = {alpha} (a fading-memory filter) changes the model the noise covariances "
            "describe; set kf.alpha = 1 to tune Q and R."
        )
    dim_x, dim_z = filter_dims(kf)
    F = _matrix_attr(kf, "F", (dim_x, dim_x))
    H = _matrix_attr(kf, "H", (dim_z, dim_x))
    Q = _matrix_attr(kf, "Q", (dim_x, dim_x))
    _matrix_attr(kf, "R", (dim_z, dim_z))
    M = getattr(kf, "M", None)
    if M is not None and np.any(np.asarray(M, dtype=float)):
        raise ModelError(
            "kf.M (cross covariance E[w[k-1] v[k]^T]) is nonzero; correlated process and "
            "measurement noise is not supported yet: set kf.M to zeros."
        )
    B = getattr(kf, "B", None)
    B_arr = None if B is None else np.asarray(B, dtype=np.float64)
    if B_arr is not None and (B_arr.ndim != 2 or B_arr.shape[0] != dim_x):
        raise DimensionError(f"kf.B has shape {B_arr.shape} but should be ({dim_x}, dim_u).")
    named = q_structure if isinstance(q_structure, str) else None
    if named in ("scale", "factor"):
        w, v = np.linalg.eigh(0.5 * (Q + Q.T))
        keep = w > 1e-12 * max(float(w.max()), 0.0)
        if not np.any(keep):
            raise ModelError(
                f"q_structure={q_structure!r} needs a nonzero kf.Q to take its shape from."
            )
        G = v[:, keep] * np.sqrt(w[keep])
        r = G.shape[1]
        q_spec: StructureSpec = (
            CovarianceStructure.from_basis(np.eye(r)[None], "Q") if named == "scale" else "full"
        )
        model = LinearModel(F, H, G=G, B=B_arr)
        return FilterModel(model, NoiseStructure(Q=q_spec), G, named == "scale")
    model = LinearModel(F, H, B=B_arr)
    return FilterModel(model, NoiseStructure(Q=q_structure), np.eye(dim_x), False)


def _to_filter_q(fm: FilterModel, Qw: FloatArray) -> FloatArray:
    return np.asarray(project_psd(fm.noise_input @ Qw @ fm.noise_input.T))


def _skipped_updates(saver: Any, dim: int) -> np.ndarray:
    """Steps where a Saver's filter skipped the update (its ``z`` is missing there).

    filterpy's ``update(None)`` records ``y = 0`` and the filter runs open loop: those
    ``y`` are no innovations, so they are marked missing, and the correlation method
    fits the time-varying autocovariances of a filter that predicts through the gap.
    """
    z = as_measurement_log(saver, dim, "innovations")
    return np.asarray(np.isnan(z).any(axis=1))


def _filter_candidates(
    kf: Any, exc: IdentifiabilityError, current: Any, r_structure: StructureSpec
) -> tuple[Hint, ...]:
    """tune()'s own Q structures ('scale', 'factor', 'diagonal') that pass the rank test."""
    context = exc.context
    if not context:
        return ()
    labels = {
        "diagonal": "q_structure='diagonal'",
        "scale": "q_structure='scale' (Q = c * kf.Q: one parameter, the var of "
        "Q_discrete_white_noise)",
        "factor": "q_structure='factor' (Q on the range of kf.Q)",
    }
    found = []
    already = {h.symbol for h in exc.hints if h.kind == "diagonal"}
    for name, text in labels.items():
        if (isinstance(current, str) and current == name) or (
            name == "diagonal" and "Q" in already
        ):
            continue
        try:
            fm = model_from_filter(kf, name)
            structure = NoiseStructure(Q=fm.structure.Q, R=r_structure).resolve(
                fm.model.n_noise, fm.model.n_outputs
            )
        except (ModelError, DimensionError):
            continue
        design = cm_design(fm.model, context["filter_gain"], context["n_lags"], structure)
        if design.identifiability.identifiable:
            found.append(Hint("custom", text=text))
    return tuple(found)


def tune(
    kf: Any,
    zs: Any,
    *,
    us: ArrayLike | Sequence[Any] | None = None,
    method: str | None = None,
    q_structure: QStructure | StructureSpec = "full",
    r_structure: StructureSpec = "full",
    **options: Any,
) -> Tuned:
    """Estimate Q and R from a measurement log and return a tuned copy of the filter.

    A filterpy ``UnscentedKalmanFilter`` or ``ExtendedKalmanFilter`` (pass
    ``HJacobian=..., Hx=...`` for the latter) is tuned by maximising its own
    innovation likelihood: see
    :func:`filterpy_noisecov.adapters._nonlinear_tune.tune_nonlinear`
    for its options (``start``, ``vectorized``, ``predict_first``, ...).

    The filter's own F, H, B describe the model and its current Q, R give
    the starting gain. With ``method="cm"`` the estimate is refined: after
    each pass the steady-state gain of the estimate is used for the next,
    until no parameter changes by more than ``tolerance`` times its standard
    error (a far-off starting filter makes the first pass unbiased but noisy).
    The copy gets the new ``Q`` and ``R`` (2-D float, symmetric, PSD, ``R``
    positive definite) and the steady-state filter gain in ``K``; ``x``, ``P``
    and ``M`` are left as they were. An estimate on the PSD boundary (a zero
    eigenvalue) is written back floored so that the filter stays usable (see
    ``report.adjustments``); a tuned filter whose innovations fail the
    whiteness or NIS test warns.

    Parameters
    ----------
    kf : filterpy.kalman.KalmanFilter
        Or any object with its attributes; never modified.
    zs : (N, dim_z) array, list of (dim_z, 1) columns, or filterpy Saver
        Measurements, one per ``predict``/``update`` cycle, starting at the
        filter's current prior ``kf.x`` (for a Saver: at its first saved prior
        ``x_prior[0]``, ``P_prior[0]``). Missing measurements are NaN (a row, or
        single entries), masked, ``None`` steps, or the steps a Saver recorded
        after ``update(None)``; a method that cannot take them says so
        (``method="mle"`` does). The diagnostics of a log with gaps use the
        exact Kalman filter of each Q, R (see :func:`filterpy_noisecov._tuning.diagnose`).
    us : (N, dim_u) array_like or list, optional
        Control inputs (``predict(u)``), required when ``kf.B`` is set.
    method : str, default "cm" ("mle" for a UKF or EKF)
        A registered method: the correlation method (refined: ``refine=True``
        is its tuning default) or 3-OM (one recursive pass from ``kf.Q``,
        ``kf.R``, ``kf.x``, ``kf.P``).
    q_structure : {"full", "diagonal", "scale", "factor"} or structure spec
        What of Q is estimated; ``"scale"`` estimates a single factor on
        ``kf.Q`` (the ``var`` of ``Q_discrete_white_noise``).
    r_structure : structure spec
        ``"full"``, ``"diagonal"``, or a NaN pattern.
    **options
        Options of the method (e.g. ``max_iterations``, ``tolerance``,
        ``n_lags``, ``burn_in``, ``constraint`` for CM; see
        :func:`filterpy_noisecov.estimate_cm`, :func:`filterpy_noisecov.estimate_threeom`);
        ``Q0``, ``R0``, ``P0`` and ``structure`` come from the filter.

    Returns
    -------
    Tuned
        ``(filter, estimate)``: the tuned copy and the :class:`TuningReport`.

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy.kalman import KalmanFilter
    >>> from filterpy.common import Q_discrete_white_noise
    >>> from filterpy_noisecov import LinearModel, simulate, tune
    >>> kf = KalmanFilter(dim_x=2, dim_z=1)
    >>> kf.F = np.array([[1.0, 1.0], [0.0, 1.0]]); kf.H = np.array([[1.0, 0.0]])
    >>> kf.Q = Q_discrete_white_noise(2, dt=1.0, var=10.0); kf.R = np.array([[0.1]])
    >>> truth = LinearModel(kf.F, kf.H, G=[[0.5], [1.0]])       # var 0.05, R = 1
    >>> zs = simulate(truth, [[0.05]], [[1.0]], 20_000, rng=1)
    >>> tuned, report = tune(kf, zs, q_structure="scale")
    >>> round(10.0 * report.q_scale, 2), round(float(tuned.R[0, 0]), 1)  # var, R
    (0.05, 1.0)
    >>> float(kf.R[0, 0])  # the original filter is untouched
    0.1
    """
    if is_nonlinear_filter(kf, options):
        if method not in (None, "mle"):
            raise ModelError(
                f"a nonlinear filter is tuned by maximum likelihood (method='mle'), got "
                f"method={method!r}; the correlation method serves as its start (start='cm')."
            )
        return Tuned(
            *tune_nonlinear(
                kf, zs, us=us, q_structure=q_structure, r_structure=r_structure, **options
            )
        )
    method = "cm" if method is None else method
    fm = model_from_filter(kf, q_structure)
    model = fm.model
    z = as_measurement_log(zs, model.n_outputs)
    x0, P0 = start_of_log(kf, zs)
    u = None
    if us is not None or model.n_inputs:
        if us is None:
            raise DimensionError(
                f"kf.B is set ({model.n_inputs} control input(s)) but us is None; pass the "
                f"controls of every step, shape ({z.shape[0]}, {model.n_inputs})."
            )
        if not model.n_inputs:
            raise DimensionError("us was given but kf.B is None; set kf.B or drop us.")
        u = as_measurement_log(us, model.n_inputs, "us", allow_missing=False)
        if u.shape[0] != z.shape[0]:
            raise DimensionError(f"us has {u.shape[0]} steps but zs has {z.shape[0]}.")
    Q_old = _matrix_attr(kf, "Q", (model.n_states, model.n_states))
    R_old = _matrix_attr(kf, "R", (model.n_outputs, model.n_outputs))
    structure = NoiseStructure(Q=fm.structure.Q, R=r_structure)
    named = q_structure if isinstance(q_structure, str) else None
    Qw_old = (
        np.eye(fm.noise_input.shape[1])
        if fm.noise_input.shape[1] != model.n_states or named in ("scale", "factor")
        else Q_old
    )
    job = TuningJob(
        model, z, method, Qw_old, R_old, structure, u, x0, P0, options, FILTER_VOCABULARY
    )
    try:
        estimate = job.estimate()
    except IdentifiabilityError as exc:
        extra = _filter_candidates(kf, exc, q_structure, r_structure)
        raise reworded(exc, FILTER_VOCABULARY, extra) from exc
    q_scale = float(np.asarray(estimate.entries)[0]) if fm.q_scale_basis else None
    report = job.report(estimate, lambda Qw: _to_filter_q(fm, Qw), q_scale)
    tuned = copy.deepcopy(kf)
    apply_tuning(tuned, report)
    return Tuned(tuned, report)


def apply_tuning(kf: Any, report: TuningReport) -> None:
    """Write a tuning result into ``kf`` **in place**: ``Q``, ``R`` and the steady-state ``K``.

    Values are 2-D float arrays, symmetric and PSD, shaped like the filter's
    own; ``M`` is left alone (never a same-time cross covariance).

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy.kalman import KalmanFilter
    >>> from filterpy_noisecov import LinearModel, simulate, tune, apply_tuning
    >>> kf = KalmanFilter(dim_x=1, dim_z=1)
    >>> kf.F = np.array([[0.9]]); kf.H = np.array([[1.0]]); kf.Q = np.eye(1); kf.R = np.eye(1)
    >>> _, report = tune(kf, simulate(LinearModel(kf.F, kf.H), 0.5, 1.0, 5000, rng=0))
    >>> apply_tuning(kf, report)
    >>> kf.Q.shape, kf.Q.dtype, bool(kf.Q[0, 0] < 0.7)
    ((1, 1), dtype('float64'), True)
    """
    dim_x, dim_z = filter_dims(kf)
    if report.Q.shape != (dim_x, dim_x) or report.R.shape != (dim_z, dim_z):
        raise DimensionError(
            f"the report is for Q {report.Q.shape} and R {report.R.shape} but the filter has "
            f"dim_x = {dim_x}, dim_z = {dim_z}."
        )
    kf.Q = np.array(0.5 * (report.Q + report.Q.T), dtype=np.float64)
    kf.R = np.array(0.5 * (report.R + report.R.T), dtype=np.float64)
    kf.K = np.array(report.filter_gain, dtype=np.float64)


def tune_from_innovations(
    kf: Any,
    innovations: Any,
    *,
    filter_gain: ArrayLike | None = None,
    q_structure: QStructure | StructureSpec = "full",
    r_structure: StructureSpec = "full",
    n_lags: int | None = None,
    burn_in: int = 0,
    **options: Any,
) -> Tuned:
    """Tune from logged innovations of a fixed-gain filter, without re-running it.

    For users who logged ``kf.y`` (e.g. a Saver's ``y``) while running
    ``update_steadystate`` with a fixed gain. A single CM pass (the gain cannot
    be changed after the fact).

    Parameters
    ----------
    kf : filterpy.kalman.KalmanFilter
        Supplies F, H and the structure; never modified.
    innovations : (N, dim_z) array, list of columns, or a Saver (its ``y``)
        NaN (or None, masked) marks a lost innovation record, passed on to the
        autocovariance estimate (which decides whether it can use it). A Saver
        whose filter skipped updates (``update(None)``) is refused: filterpy
        records ``y = 0`` there and the fixed-gain filter runs open loop, so
        tune from the measurements (``tune(kf, saver, method="mle")``).
    filter_gain : (dim_x, dim_z) array_like, optional
        The filter-form gain that produced the innovations (default ``kf.K``).
    q_structure, r_structure
        As in :func:`tune`.
    n_lags : int, optional
        Lags of the sample autocovariance (default as in :func:`tune`).
    burn_in : int, default 0
        Innovations dropped at the start.
    **options
        ``constraint``, ``rank_rtol``: as in :func:`filterpy_noisecov.estimate_cm`.

    Returns
    -------
    Tuned

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy.kalman import KalmanFilter
    >>> from filterpy_noisecov import LinearModel, simulate, innovations, tune_from_innovations
    >>> kf = KalmanFilter(dim_x=1, dim_z=1)
    >>> kf.F = np.array([[0.9]]); kf.H = np.array([[1.0]]); kf.K = np.array([[0.2]])
    >>> model = LinearModel(kf.F, kf.H)
    >>> ys = innovations(model, simulate(model, 0.5, 1.0, 50_000, rng=2), filter_gain=kf.K)
    >>> _, report = tune_from_innovations(kf, ys)
    >>> round(float(report.Q[0, 0]), 1), round(float(report.R[0, 0]), 1)
    (0.5, 1.0)
    """
    fm = model_from_filter(kf, q_structure)
    model = fm.model
    source = innovations
    skipped = None
    if is_saver(innovations) and hasattr(innovations, "y"):
        skipped = _skipped_updates(innovations, model.n_outputs)
        source = innovations.y
    e = as_measurement_log(source, model.n_outputs, "innovations")
    if skipped is not None and skipped.any():
        e = np.where(skipped[:, None], np.nan, e)  # filterpy's y = 0 there is no innovation
    L = as_float_array(kf.K if filter_gain is None else filter_gain, "filter_gain")
    lags = default_n_lags(model) if n_lags is None else n_lags
    C = sample_autocovariance(e, lags, burn_in=burn_in)  # validates n_lags and burn_in
    n_used = int(np.count_nonzero(~np.isnan(e[int(burn_in) :]).all(axis=1)))  # observed ones
    if n_used < 2 * C.shape[0]:
        raise DataError(
            f"{n_used} innovations are too few for n_lags = {C.shape[0]}: at least "
            f"{2 * C.shape[0]} are needed after the burn-in."
        )
    structure = NoiseStructure(Q=fm.structure.Q, R=r_structure)
    try:
        if np.isnan(e).any():  # the time-varying design of the filter through its gaps
            est = cm_from_logged_innovations(
                model,
                e,
                filter_gain=L,
                n_lags=lags,
                burn_in=burn_in,
                structure=structure,
                **options,
            )
        else:
            est = estimate_cm_from_autocovariance(
                model, C, filter_gain=L, structure=structure, n_used=n_used, **options
            )
    except IdentifiabilityError as exc:
        raise reworded(exc, FILTER_VOCABULARY) from exc
    report = tuning_report(
        model,
        None,  # the measurements are not at hand, only the innovations
        est,
        (np.asarray(est.Q), np.asarray(est.R)),
        to_caller=lambda Qw: _to_filter_q(fm, Qw),
        inputs=None,
        x0=None,
        n_samples=e.shape[0],
        q_scale=float(np.asarray(est.entries)[0]) if fm.q_scale_basis else None,
    )
    tuned = copy.deepcopy(kf)
    apply_tuning(tuned, report)
    return Tuned(tuned, report)
