"""The correlation method on logs with missing samples and on time-varying models.

The fixed-gain filter runs through the gaps (``_innovations.gapped_innovations``), the
lag products are averaged over the pairs that exist, and the least-squares design
is the matching time-varying one (:mod:`filterpy_noisecov.estimators._design_tv`), so the
estimate is unbiased for any gap pattern after the burn-in. Standard errors come from batch means
of the lag products (Bartlett's formula assumes a stationary, gap-free sequence).
Gap-free logs of time-invariant models never come here (they keep the vectorised path
and its results bit for bit).
"""

from __future__ import annotations

import warnings
from collections import Counter
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import scipy.linalg

from .._arguments import as_initial_state, as_inputs
from .._autocovariance import AutocovarianceMap, MaskedLagSums, masked_lag_sums
from .._gain import burn_in_for
from .._identifiability import factored_rank_test
from .._innovations import ObservedPattern, gapped_innovations
from .._linalg import FloatArray, project_psd, spectral_radius
from .._model import LinearModel, ResolvedStructure
from .._result import CMEstimate, NoiseCovEstimate
from .._validation import check_count, data_scale
from .._warnings import warn
from ..exceptions import DataError, IdentifiabilityError, ModelError, UnstableFilterError
from ._cm_checks import check_start, warn_capped_burn_in
from ._design import (
    CMDesign,
    check_rank_rtol,
    default_n_lags,
    lag_zero_block,
)
from ._design_tv import expected_lag_sums
from ._memo import _resolved, gain_facts
from ._registry import Data
from ._solve import check_constraint, solve_cm

__all__ = ["GappedPass", "cm_from_gapped_innovations", "time_varying_gains"]

#: Batches of the batch-means standard errors: at least this many filter memories long,
BATCH_MEMORIES = 4
#: ... and this many of them at most; fewer than MIN_BATCHES give no standard errors.
MAX_BATCHES = 200
MIN_BATCHES = 8


def first_steps(model: LinearModel) -> LinearModel:
    """The time-invariant model of step 0 (defaults of lags and burn-in for a varying one)."""
    if not model.is_time_varying:
        return model
    F, H, G, B, D = model.at(0)
    return LinearModel(F, H, G=G, B=B, D=D, dt=model.dt)


def check_model_length(model: LinearModel, n_samples: int) -> None:
    """Refuse a time-varying model with fewer steps than the log has samples."""
    if model.is_time_varying and (model.n_steps or 0) < n_samples:
        raise DataError(
            f"the time-varying model has {model.n_steps} steps but measurements has "
            f"{n_samples} samples: give F_k, H_k, ... for every sample."
        )


def time_varying_gains(model: LinearModel, Q0: FloatArray, R0: FloatArray, n: int) -> FloatArray:
    """Filter-form Kalman gains of guesses along a time-varying model.

    The Riccati recursion starts at step 0's steady state when it exists (else at
    ``G Q0 G^T`` plus the identity) and runs with every output observed; the gapped
    filter masks the gain where entries are missing.

    Parameters
    ----------
    model : LinearModel
        Time-varying, with at least ``n`` steps.
    Q0 : (g, g) ndarray
    R0 : (p, p) ndarray
        Positive definite.
    n : int
        Steps of the log.

    Returns
    -------
    (n, n_states, n_outputs) ndarray
        ``L_k = P_k H_k^T (H_k P_k H_k^T + R0)^-1``.
    """
    check_model_length(model, n)
    base = first_steps(model)
    try:
        P = scipy.linalg.solve_discrete_are(base.F.T, base.H.T, base.G @ Q0 @ base.G.T, R0)
    except (np.linalg.LinAlgError, ValueError):
        P = base.G @ Q0 @ base.G.T + np.eye(model.n_states)
    gains = np.empty((n, model.n_states, model.n_outputs))
    for k in range(n):
        Fk, Hk, Gk, _, _ = model.at(k)
        S = Hk @ P @ Hk.T + R0
        Lk = np.linalg.solve(S, Hk @ P).T  # P H^T S^-1 (S symmetric)
        gains[k] = Lk
        P_post = P - Lk @ S @ Lk.T
        P = Fk @ P_post @ Fk.T + Gk @ Q0 @ Gk.T
        P = 0.5 * (P + P.T)
    return gains


def _observed_checks(pattern: ObservedPattern, n_lags: int, burn: int) -> None:
    """Refuse channels never observed (or constant) in a run, and too few observed samples."""
    obs = pattern.observed.reshape(-1, *pattern.observed.shape[-2:])
    counts = obs[:, burn:].sum(axis=1)  # (runs, p)
    if np.any(counts < 2 * n_lags):
        run, channel = (int(i) for i in np.argwhere(counts < 2 * n_lags)[0])
        where = f" in run {run}" if pattern.observed.ndim == 3 else ""
        raise DataError(
            f"output {channel} of measurements has {int(counts[run, channel])} observed samples "
            f"after the burn-in ({burn}){where}, too few for n_lags = {n_lags} (at least "
            f"{2 * n_lags}); drop that output (its row of H), use a longer log, or fewer lags."
        )
    z = pattern.filled.reshape(obs.shape)
    with np.errstate(invalid="ignore"):
        top = np.where(obs, z, -np.inf).max(axis=1)
        low = np.where(obs, z, np.inf).min(axis=1)
    if np.any(top == low):
        run, channel = (int(i) for i in np.argwhere(top == low)[0])
        where = f" in run {run}" if pattern.observed.ndim == 3 else ""
        raise DataError(
            f"output {channel} of measurements is constant ({top[run, channel]:g}) over its "
            f"{int(obs[run, :, channel].sum())} observed samples{where}: a dead or saturated "
            "sensor carries no noise to estimate; drop that output (its row of H)."
        )


#: Longest first lag of a sensor's own autocovariance that the default lags reach for.
MAX_PATTERN_LAG = 64
#: A lag shows a sensor's own autocovariance when this share of its samples pair there.
SEEN_SHARE = 0.25


def pattern_lags(default: int, observed: np.ndarray) -> int:
    """Default lags of a gapped log: the gap-free default, extended so that every output's
    own autocovariance is seen at a lag other than 0 (a sensor reporting every 10th step
    pairs with itself only at lags 10, 20, ...)."""
    obs = observed.reshape(-1, *observed.shape[-2:])
    n_samples = obs.shape[1]
    per_output = obs.sum(axis=(0, 1)).astype(np.float64)
    lags = default
    unseen = np.ones(obs.shape[2], dtype=bool)
    for j in range(1, min(MAX_PATTERN_LAG, n_samples // 4) + 1):
        pairs = np.count_nonzero(obs[:, j:] & obs[:, :-j], axis=(0, 1))
        seen = unseen & (pairs >= SEEN_SHARE * per_output)
        if seen.any():
            lags = max(lags, j + 1)
            unseen &= ~seen
        if not unseen.any():
            break
    return lags


def first_observation(pattern: ObservedPattern) -> int:
    """The first step with an observed entry, the latest over the runs of a batch."""
    runs = pattern.observed.reshape(-1, *pattern.observed.shape[-2:]).any(axis=-1)
    return int(np.max(np.argmax(runs, axis=1), initial=0))


def observed_rms(pattern: ObservedPattern) -> float:
    """RMS of the observed entries."""
    count = pattern.n_observed
    if count == 0:
        return 0.0
    z = pattern.filled.reshape(-1)
    with np.errstate(over="ignore"):
        total = float(z @ z)
    return float(np.sqrt(total / count)) if np.isfinite(total) else float(np.max(np.abs(z)))


def n_batches_for(memory: int, n_used: int, n_lags: int) -> int:
    """Batches of the batch-means standard errors (0 when the log is too short)."""
    length = max(BATCH_MEMORIES * max(memory, 1), 4 * n_lags, 16)
    batches = min(n_used // length, MAX_BATCHES)
    return batches if batches >= MIN_BATCHES else 0


def batch_means_covariance(lags: MaskedLagSums) -> FloatArray:
    """Covariance of the vectorised sample autocovariances, ``(..., rows, rows)``.

    The sample autocovariance is a ratio ``S / n`` of sums over the batches; its
    linearisation ``sum_b (S_b - C n_b) / n`` is a sum of nearly independent batch
    terms: their outer products, plus those of neighbouring batches (which share the
    pairs near their boundary), estimate its covariance; projected to PSD.
    """
    C = lags.autocovariance
    rows = C.shape[-3] * C.shape[-2] * C.shape[-1]
    lead = C.shape[:-3]
    with np.errstate(invalid="ignore"):
        terms = lags.batch_sums - np.nan_to_num(C)[..., None, :, :, :] * lags.batch_counts
    counts = np.maximum(lags.counts, 1.0).reshape(*lead, rows)
    d = terms.reshape(*lead, terms.shape[-4], rows) / counts[..., None, :]
    cov = np.einsum("...bi,...bj->...ij", d, d)
    cross = np.einsum("...bi,...bj->...ij", d[..., 1:, :], d[..., :-1, :])
    cov = cov + cross + np.swapaxes(cross, -1, -2)
    return np.asarray(project_psd(0.5 * (cov + np.swapaxes(cov, -1, -2))))


@dataclass(frozen=True, eq=False)
class GappedPass:
    """One CM pass on a gapped log or a time-varying model, for a given gain.

    Same interface as the gap-free pass: ``refining``, ``recorded`` and a call with a
    gain and its source.
    """

    model: LinearModel
    pattern: ObservedPattern
    u: FloatArray
    start: FloatArray
    scale: float
    lags: int
    fixed_burn: int | None
    constraint: str
    structure: ResolvedStructure
    refining: bool
    recorded: dict[str, Any]

    @classmethod
    def of(
        cls,
        model: LinearModel,
        data: Data,
        z: FloatArray,
        options: Any,
        refining: bool,
        recorded: dict[str, Any],
    ) -> GappedPass:
        """Check the data (with its missing entries) and scale it near the ends of float64."""
        check_model_length(model, z.shape[-2])
        if model.is_time_varying and refining:
            raise ModelError(
                "refine=True re-estimates with steady-state gains, which a time-varying model "
                "does not have: pass refine=False (the gains of Q0, R0 follow the model)."
            )
        pattern = ObservedPattern.of(z)
        if pattern.n_observed == 0:
            raise DataError("measurements has no observed value (all NaN); pass a log.")
        u = as_inputs(model, data.inputs, z)
        if model.n_inputs and not np.all(np.isfinite(u)):
            raise DataError(
                "inputs contain NaN or infinite values; known inputs must be known at every "
                "step (only measurements may be missing)."
            )
        start = as_initial_state(model, data.x0, z.shape[:-2])
        rms = observed_rms(pattern)
        check_start(first_steps(model), pattern.filled, u, start, rms, pattern.observed)
        scale = data_scale(pattern.filled, rms)
        if scale != 1.0:
            pattern = ObservedPattern(pattern.observed, pattern.filled / scale)
            u, start = u / scale, start / scale
        base = first_steps(model)
        if options.n_lags is None:
            lags = pattern_lags(default_n_lags(base), pattern.observed)
        else:
            lags = int(recorded["n_lags"])
        fixed_burn = (
            None if options.burn_in is None else check_count(options.burn_in, "burn_in", minimum=0)
        )
        structure = _resolved(options.structure, model.n_noise, model.n_outputs)
        structure.require_free_parameters()
        recorded = recorded | {
            "n_lags": lags,
            "missing_entries": int(pattern.observed.size - pattern.n_observed),
            "time_varying": model.is_time_varying,
        }
        return cls(
            model,
            pattern,
            u,
            start,
            scale,
            lags,
            fixed_burn,
            check_constraint(options.constraint),
            structure,
            refining,
            recorded,
        )

    def __call__(self, gain: FloatArray, source: str) -> CMEstimate:
        """The estimate with filter gain ``gain`` (``(n, p)``, or ``(N, n, p)`` per step)."""
        model, pattern, lags = self.model, self.pattern, self.lags
        n_samples = pattern.filled.shape[-2]
        closed0 = _closed_loop_at0(model, gain)
        if model.is_time_varying and spectral_radius(closed0) >= 1.0:
            raise UnstableFilterError(
                f"the filter gain leaves the first step's F - F L H unstable (spectral radius "
                f"{spectral_radius(closed0):.3g} >= 1): pass a stabilising filter_gain, or Q0, "
                "R0 (their Kalman gains follow the model)."
            )
        if self.fixed_burn is None:
            # Through a leading gap the filter corrects nothing: the start-up transient
            # decays only from the first observation on (the latest one of a batch).
            first = first_observation(pattern)
            burn = first + burn_in_for(closed0, n_samples - first)
            if not model.is_time_varying:
                warn_capped_burn_in(gain_facts(model, gain), burn - first)
        else:
            burn = self.fixed_burn
        if n_samples - burn < 2 * lags:
            raise DataError(
                f"too few samples for the lags: {n_samples} samples, burn-in {burn}, so "
                f"{n_samples - burn} innovations remain but n_lags = {lags} needs at least "
                f"{2 * lags}; use a longer log or fewer lags."
            )
        _observed_checks(pattern, lags, burn)
        with np.errstate(over="ignore", invalid="ignore"):
            e = gapped_innovations(model, pattern, gain, self.u, self.start)
        _check_stable_innovations(e, pattern)
        memory = burn_in_for(closed0, n_samples, cap=n_samples)
        # A batch spans a few filter memories of the stretch that holds data, and has a few
        # observations of every output.
        obs = pattern.observed.reshape(-1, *pattern.observed.shape[-2:])[:, burn:]
        steps = np.flatnonzero(obs.any(axis=(0, 2)))
        span = int(steps[-1] - steps[0] + 1) if steps.size else 0
        fewest = int(obs.sum(axis=1).min())
        n_batches = max(min(n_batches_for(memory, span, lags), fewest // 4), 1)
        sums = masked_lag_sums(e, pattern.observed, lags, burn, n_batches)
        # Every output needs observations in enough batches (per run).
        heard = np.diagonal(sums.batch_counts[..., 0, :, :], axis1=-2, axis2=-1) > 0
        enough = int(np.count_nonzero(heard, axis=-2).min()) >= MIN_BATCHES
        used = self.recorded | {
            "gain": source,
            "burn_in": burn,
            "structure_Q": self.structure.Q.kind,
            "structure_R": self.structure.R.kind,
        }
        return estimate_from_sums(
            model,
            gain,
            pattern.observed,
            sums,
            lags,
            burn,
            self.structure,
            self.constraint,
            used,
            self.scale**2,
            batch_errors=n_batches >= MIN_BATCHES and enough,
        )


def _closed_loop_at0(model: LinearModel, gain: FloatArray) -> FloatArray:
    base = first_steps(model)
    L = gain[0] if gain.ndim == 3 else gain
    return np.asarray(base.F - base.F @ L @ base.H)


def estimate_from_sums(
    model: LinearModel,
    gain: FloatArray,
    observed: np.ndarray,
    sums: MaskedLagSums,
    lags: int,
    burn: int,
    structure: ResolvedStructure,
    constraint: str,
    used: dict[str, Any],
    scale2: float,
    *,
    batch_errors: bool,
) -> CMEstimate:
    """Solve the time-varying least squares of each distinct gap pattern and stack the runs."""
    single = observed.ndim == 2
    obs = observed[None] if single else observed
    runs = obs.shape[0]
    n_samples = obs.shape[1]
    C = sums.autocovariance.reshape(runs, lags, *sums.counts.shape[-2:])
    counts = sums.counts.reshape(runs, lags, *sums.counts.shape[-2:])
    rows = C[0].size
    if batch_errors:
        cov = batch_means_covariance(sums).reshape(runs, rows, rows)
    else:  # never Bartlett's formula here: it assumes a stationary, gap-free sequence
        cov = np.full((runs, rows, rows), np.nan)
    Q_cols = np.concatenate([structure.Q.basis, structure.Q.offset[None]])
    R_cols = np.concatenate([structure.R.basis, structure.R.offset[None]])
    groups = _pattern_groups(obs)
    results: list[tuple[np.ndarray, CMEstimate]] = []
    caught_all: list[warnings.WarningMessage] = []
    rtol = check_rank_rtol(used["rank_rtol"])
    bounds = _gap_free_bounds(model, gain, structure, lags)
    leaders = np.array([members[0] for members in groups])
    with np.errstate(over="ignore", invalid="ignore"):
        expected_all = expected_lag_sums(model, gain, obs[leaders], Q_cols, R_cols, lags, burn)
    _check_stable_on_pattern(expected_all, counts, n_samples)
    for group, members in enumerate(groups):
        design = _pattern_design(
            model,
            gain,
            expected_all[group],
            counts[members[0]],
            structure,
            lags,
            rtol,
            n_samples,
            bounds,
        )
        data = np.where(counts[members] > 0, np.nan_to_num(C[members]), 0.0)
        if single:  # one log: an unbatched result
            data = data[0]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            est = solve_cm(
                design,
                data,
                constraint,  # type: ignore[arg-type]
                used,
                n_samples=n_samples,
                burn_in=burn,
                scale2=scale2,
                sample_covariance=cov[0] if single else cov[members],
            )
        caught_all.extend(caught)
        results.append((members, est))
    _reissue_summary(caught_all, runs)
    est = results[0][1] if len(results) == 1 else _stacked(results, runs)
    observed_count = int(np.count_nonzero(obs))
    notes = (
        f"{observed_count} of {obs.size} measurement entries observed; CM with the "
        "time-varying design of the gap pattern"
        + ("" if batch_errors else "; the log is too short for batch-means standard errors"),
    )
    return replace(est, notes=est.notes + notes)


#: Expected lag covariances beyond this size mean the filter diverges through the gaps.
MAX_EXPECTED = 1e100


#: Innovations this many times the data's RMS mean the filter diverges through the gaps.
MAX_INNOVATION_RATIO = 1e50

_UNSTABLE = (
    "the innovation filter is not stable on this gap pattern: its gain, fit for outputs "
    "that report at every step, lets the prediction error grow through the gaps ({what}); "
    "pass Q0, R0 (the gain then accounts for how often each output reports), a filter_gain "
    "that is stable with the sensors that report most, or use method='mle'."
)


def _check_stable_innovations(e: FloatArray, pattern: ObservedPattern) -> None:
    """Refuse innovations that overflow or dwarf the data: the filter diverged."""
    with np.errstate(over="ignore", invalid="ignore"):
        worst = float(np.max(np.abs(e), initial=0.0))
    size = max(observed_rms(pattern), np.finfo(float).tiny)
    if np.isfinite(worst) and worst <= MAX_INNOVATION_RATIO * size:
        return
    what = (
        "its innovations overflow"
        if not np.isfinite(worst)
        else (f"its innovations reach {worst:.3g}, {worst / size:.2g} times the data's RMS")
    )
    raise UnstableFilterError(_UNSTABLE.format(what=what))


def _check_stable_on_pattern(expected: FloatArray, counts: FloatArray, n_samples: int) -> None:
    """Refuse a gain whose filter diverges on the gap pattern (its expected covariances
    overflow or explode): no estimate can come from innovations that grow without bound."""
    with np.errstate(invalid="ignore"):
        worst = float(np.max(np.abs(expected), initial=0.0))
    if np.isfinite(worst) and worst <= MAX_EXPECTED * max(float(counts.max(initial=1.0)), 1.0):
        return
    what = (
        "its expected covariance overflows"
        if not np.isfinite(worst)
        else f"its expected covariance reaches {worst:.3g} over {n_samples} samples"
    )
    raise UnstableFilterError(_UNSTABLE.format(what=what))


def _pattern_design(
    model: LinearModel,
    gain: FloatArray,
    expected: FloatArray,
    counts: FloatArray,
    structure: ResolvedStructure,
    lags: int,
    rtol: float,
    n_samples: int,
    gap_free_bounds: FloatArray | None,
) -> CMDesign:
    """The rank-tested design of one gap pattern from its expected lag sums (the columns
    of the basis, then the known parts of Q and R last of each block)."""
    k_q = structure.Q.basis.shape[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(counts > 0, expected / np.maximum(counts, 1.0), 0.0)
    matrix = np.delete(mean, [k_q, mean.shape[0] - 1], axis=0).reshape(mean.shape[0] - 2, -1).T
    offset = mean[k_q] + mean[-1]
    # A column at round-off level next to what the same parameter shows without gaps is a
    # parameter the pattern hides (e.g. R[0,1] of sensors never observed together).
    norms = np.linalg.norm(matrix, axis=0)
    if gap_free_bounds is None:  # no stable gap-free filter to compare with
        bounds = np.full(matrix.shape[1], float(norms.max(initial=0.0)))
    else:
        bounds = np.maximum(gap_free_bounds, norms)
    report, factor = factored_rank_test(
        matrix, structure.names, rtol, bounds, symmetric_block=lag_zero_block(model.n_outputs)
    )
    if not report.identifiable:
        raise _pattern_unidentifiable(report, structure, n_samples)
    L0 = gain if gain.ndim == 2 else gain[0]
    return CMDesign(matrix, offset, structure, L0, lags, report, model, factor)


def _gap_free_bounds(
    model: LinearModel, gain: FloatArray, structure: ResolvedStructure, lags: int
) -> FloatArray | None:
    """Per column, the size the gap-free design of step 0 says the column could have
    (None when that filter is not stable)."""
    base = first_steps(model)
    L0 = gain if gain.ndim == 2 else gain[0]
    if spectral_radius(base.F - base.F @ L0 @ base.H) >= 1.0:
        return None
    _, bounds = AutocovarianceMap(base, L0, lags).stacked(structure.Q.basis, structure.R.basis)
    return np.asarray(bounds)


def _pattern_groups(obs: np.ndarray) -> list[np.ndarray]:
    """Runs sharing one gap pattern share one design: the groups of equal patterns."""
    if obs.shape[0] == 1 or bool(np.all(obs == obs[:1])):
        return [np.arange(obs.shape[0])]
    flat = np.packbits(obs.reshape(obs.shape[0], -1), axis=1)
    _, which = np.unique(flat, axis=0, return_inverse=True)
    which = which.reshape(-1)
    return [np.flatnonzero(which == g) for g in range(int(which.max()) + 1)]


def _pattern_unidentifiable(
    report: Any, structure: ResolvedStructure, n_samples: int
) -> IdentifiabilityError:
    null = np.asarray(report.null_space)
    combos = []
    for v in null.T[:3]:
        big = np.argsort(-np.abs(v))[:3]
        combos.append(
            " + ".join(f"{v[i]:.2g} {structure.names[i]}" for i in big if abs(v[i]) > 1e-3)
        )
    listed = "; ".join(combos) if combos else "(see report.null_space)"
    return IdentifiabilityError(
        f"with this gap pattern the autocovariances determine only {report.rank} of the "
        f"{report.n_parameters} parameters ({n_samples} samples); invisible combinations: "
        f"{listed}. Fix known entries or use a diagonal/scaled structure, add lags "
        "(n_lags=...), or use a log where every output is observed often enough.",
        report=report,
        hints=(),
        context={},  # the adapters reword only the errors of the gap-free design
    )


def _reissue_summary(caught: list[warnings.WarningMessage], runs: int) -> None:
    """Warnings of the per-pattern solves, once per kind, with how many solves raised them."""
    kinds: Counter[type[Warning]] = Counter()
    first: dict[type[Warning], str] = {}
    for w in caught:
        kinds[w.category] += 1
        first.setdefault(w.category, str(w.message))
    for category, count in kinds.items():
        if count > 1:  # the figures in the message are those of the first such pattern
            warn(
                f"{count} of the gap patterns of the {runs} run(s) raised this; the first: "
                + first[category],
                category,
            )
        else:
            warn(first[category], category)


#: Per-run fields of a CMEstimate (stacked along the runs of a batch): its array fields
#: but the filter gain, which every run shares.
_RUN_FIELDS = tuple(
    name
    for name in NoiseCovEstimate._array_fields + CMEstimate._array_fields
    if name != "filter_gain"
)


def _stacked(results: list[tuple[np.ndarray, CMEstimate]], runs: int) -> CMEstimate:
    """One batched estimate from the (batched) estimates of groups of runs."""
    fields: dict[str, Any] = {}
    for name in _RUN_FIELDS:
        parts = [(members, np.asarray(getattr(est, name))) for members, est in results]
        out = np.empty((runs, *parts[0][1].shape[1:]), dtype=parts[0][1].dtype)
        for members, value in parts:
            out[members] = value
        fields[name] = out
    weakest = max((est for _, est in results), key=lambda e: e.identifiability.condition_number)
    notes = tuple(dict.fromkeys(n for _, est in results for n in est.notes))
    return replace(results[0][1], **fields, identifiability=weakest.identifiability, notes=notes)


def cm_from_gapped_innovations(
    model: LinearModel,
    innovations: FloatArray,
    filter_gain: FloatArray,
    n_lags: int,
    burn_in: int,
    structure: ResolvedStructure,
    constraint: str,
    rank_rtol: float,
    recorded: dict[str, Any],
) -> CMEstimate:
    """CM from logged innovations of a fixed-gain filter that ran through gaps (NaN rows or
    entries: the steps, or entries, it did not correct with)."""
    pattern = ObservedPattern.of(innovations)
    scale = data_scale(pattern.filled, observed_rms(pattern))
    e = pattern.filled / scale
    n_samples = e.shape[-2]
    _observed_checks(pattern, n_lags, burn_in)
    closed0 = _closed_loop_at0(model, filter_gain)  # stable: the caller checked the gain
    memory = burn_in_for(closed0, n_samples, cap=n_samples)
    n_batches = max(n_batches_for(memory, n_samples - burn_in, n_lags), 1)
    sums = masked_lag_sums(e, pattern.observed, n_lags, burn_in, n_batches)
    used = recorded | {"burn_in": burn_in, "n_lags": n_lags, "rank_rtol": rank_rtol}
    return estimate_from_sums(
        model,
        filter_gain,
        pattern.observed,
        sums,
        n_lags,
        burn_in,
        structure,
        constraint,
        used,
        scale**2,
        batch_errors=n_batches >= MIN_BATCHES,
    )
