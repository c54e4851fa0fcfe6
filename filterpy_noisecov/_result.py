"""Immutable result records returned by the estimators."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np
from scipy.special import ndtri

from ._linalg import FloatArray, boundary_mask

__all__ = [
    "BoolArray",
    "CMEstimate",
    "IdentifiabilityReport",
    "MLEEstimate",
    "NoiseCovEstimate",
    "ThreeOMEstimate",
    "Trajectory",
    "fields_dict",
    "freeze_arrays",
    "indented_matrix",
    "jsonable",
]

BoolArray = np.ndarray[Any, np.dtype[np.bool_]]


def indented_matrix(matrix: Any) -> str:
    """A matrix printed at 6 digits, every line indented by four spaces (for summaries)."""
    return "\n".join(
        "    " + line for line in np.array2string(np.asarray(matrix), precision=6).splitlines()
    )


def fields_dict(record: Any) -> dict[str, Any]:
    """JSON-safe dictionary of a dataclass's fields (a field with ``to_dict`` gives its own)."""
    data: dict[str, Any] = {}
    for f in fields(record):
        value = getattr(record, f.name)
        data[f.name] = value.to_dict() if hasattr(value, "to_dict") else value
    return dict(jsonable(data))


def jsonable(value: Any) -> Any:
    """Convert numpy values (recursively) into plain JSON-compatible Python values."""
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        number = float(value)
        return number if np.isfinite(number) else None
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value


@dataclass(frozen=True, eq=False)
class IdentifiabilityReport:
    """Rank test of the estimation problem, done before solving.

    Attributes
    ----------
    identifiable : bool
        True when the design matrix has full column rank.
    rank : int
        Numerical rank of the column-scaled design matrix.
    n_parameters : int
        Number of free parameters.
    condition_number : float
        Ratio of largest to smallest singular value (column-scaled); ``inf``
        when rank deficient.
    singular_values : (k,) ndarray
        Singular values of the column-scaled design matrix.
    parameter_names : tuple of str
        Names of the free parameters, in ``theta`` order.
    null_space : (k, d) ndarray
        Orthonormal basis of the directions in parameter space that the data
        cannot see (``d = k - rank``); empty when identifiable.
    rtol : float
        Relative singular-value threshold used for the rank.
    negligible : tuple of str
        Parameters whose design column is at round-off level: they have no
        effect on the measurements at all.
    """

    identifiable: bool
    rank: int
    n_parameters: int
    condition_number: float
    singular_values: FloatArray
    parameter_names: tuple[str, ...]
    null_space: FloatArray
    rtol: float
    negligible: tuple[str, ...] = ()

    def describe_null_space(self, max_terms: int = 6) -> list[str]:
        """Each invisible direction as a readable combination, e.g. ``'0.71*Q[0,0] - 0.71*R[0,0]'``.

        Moving the parameters along such a direction leaves every
        autocovariance unchanged, so the data cannot fix that combination.
        """
        lines = []
        for direction in self.null_space.T:
            direction = direction * np.sign(direction[np.argmax(np.abs(direction))])
            order = [
                i for i in np.argsort(-np.abs(direction), kind="stable") if abs(direction[i]) > 1e-3
            ]
            text = ""
            for rank, i in enumerate(order[:max_terms]):
                sign = "-" if direction[i] < 0 else "+"
                size = f"{abs(direction[i]):.2g}*{self.parameter_names[i]}"
                text += (f"-{size}" if sign == "-" else size) if rank == 0 else f" {sign} {size}"
            lines.append(text + (" ..." if len(order) > max_terms else ""))
        return lines

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dictionary."""
        return dict(
            jsonable(
                {
                    "identifiable": self.identifiable,
                    "rank": self.rank,
                    "n_parameters": self.n_parameters,
                    "condition_number": self.condition_number,
                    "singular_values": self.singular_values,
                    "parameter_names": list(self.parameter_names),
                    "null_space": self.describe_null_space(),
                    "rtol": self.rtol,
                    "negligible": list(self.negligible),
                }
            )
        )


def freeze_arrays(array: Any) -> Any:
    """A read-only copy of an array (None stays None): result records never share memory."""
    if array is None:
        return None
    out = np.array(array, copy=True)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class NoiseCovEstimate:
    """Estimated noise covariances: the fields every estimator fills.

    Arrays are read-only. For a batch of logs every per-run field carries a
    leading ``n_runs`` axis (``Q`` is ``(n_runs, g, g)``). Method-specific
    results (:class:`CMEstimate`, :class:`ThreeOMEstimate`) add diagnostics.

    Attributes
    ----------
    Q : (g, g) or (n_runs, g, g) ndarray
        Process-noise covariance in the coordinates of the model's ``G``.
    R : (p, p) or (n_runs, p, p) ndarray
        Measurement-noise covariance.
    method : str
        Estimator name: ``"cm"``, ``"threeom"`` or ``"ekf"``.
    variant : str
        Human-readable variant, e.g. ``"K = 0 predictor"``.
    options : Mapping
        The options actually used (defaults filled in).
    parameter_names : tuple of str
        Names of the free parameters ``theta``.
    theta : (k,) or (n_runs, k) ndarray
        Free parameters of the returned ``Q``, ``R`` (in the estimator's
        coordinates, e.g. log-variances for 3-OM).
    n_samples : int
        Samples per log.
    entry_names : tuple of str
        Names of the free entries of ``Q`` and ``R`` (for basis structures: the
        basis coefficients), the same for every method.
    entries : (k,) or (n_runs, k) ndarray
        Their values (equal to ``theta`` for the correlation method).
    parameter_covariance : (k, k) or (n_runs, k, k) ndarray
        Covariance of ``entries`` (NaN where it was not computed; see
        ``notes``): CM from Bartlett's formula, 3-OM from its own ``P_theta``.
    on_boundary : bool or (n_runs,) ndarray
        True where ``Q`` or ``R`` has a zero eigenvalue (the PSD constraint was
        active); :meth:`boundary_directions` gives the eigenvectors.
    notes : tuple of str
        Anything the caller should know that is not an error (e.g. skipped
        standard errors).
    structure : ResolvedStructure
        The parametrisation of ``Q`` and ``R`` that was fitted (linear
        coordinates: the ``entries``).
    """

    Q: FloatArray
    R: FloatArray
    method: str
    variant: str
    options: Mapping[str, Any]
    parameter_names: tuple[str, ...]
    theta: FloatArray
    n_samples: int
    entry_names: tuple[str, ...]
    entries: FloatArray
    parameter_covariance: FloatArray
    on_boundary: Any
    notes: tuple[str, ...]
    structure: Any = field(repr=False)

    _array_fields: ClassVar[tuple[str, ...]] = (
        "Q",
        "R",
        "theta",
        "entries",
        "parameter_covariance",
        "on_boundary",
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))
        for cls in type(self).__mro__:
            for name in vars(cls).get("_array_fields", ()):
                object.__setattr__(self, name, freeze_arrays(getattr(self, name)))

    @property
    def batched(self) -> bool:
        """True when the estimate holds one result per run."""
        return self.Q.ndim == 3

    @property
    def n_runs(self) -> int | None:
        """Number of runs of a batched estimate (``None`` for a single log)."""
        return int(self.Q.shape[0]) if self.batched else None

    @property
    def standard_errors(self) -> FloatArray:
        """Standard errors of ``entries``: the square roots of the covariance's diagonal."""
        diag = np.diagonal(self.parameter_covariance, axis1=-2, axis2=-1)
        return np.asarray(np.sqrt(np.maximum(diag, 0.0)))

    def boundary_directions(self, run: int | None = None) -> dict[str, FloatArray]:
        """Unit eigenvectors of ``Q`` and ``R`` whose eigenvalues sit at zero.

        Parameters
        ----------
        run : int, optional
            Which run of a batched estimate.

        Returns
        -------
        dict
            ``{"Q": (g, d_q) array, "R": (p, d_r) array}`` (``d = 0``: none).
        """
        if self.batched and run is None:
            raise ValueError("pass run=... for a batched estimate.")
        Q = self.Q if run is None else self.Q[run]
        R = self.R if run is None else self.R[run]
        se = self.standard_errors if run is None else self.standard_errors[run]
        out = {}
        for name, matrix in (("Q", Q), ("R", R)):
            entries = [i for i, n in enumerate(self.entry_names) if n.startswith(name)]
            scale = np.array(float(np.nanmax(se[entries], initial=0.0)))
            mask = boundary_mask(matrix, scale)
            out[name] = np.asarray(np.linalg.eigh(matrix)[1][:, mask])
        return out

    def _parameter_lines(self) -> list[str]:
        entries = np.atleast_2d(self.entries)
        se = np.atleast_2d(self.standard_errors)
        lines = []
        if self.batched:
            finite = entries[np.all(np.isfinite(entries), axis=1)]
            lines.append(
                f"  runs: {entries.shape[0]}; mean (std across runs) [mean standard error]:"
            )
            spread = (
                finite.std(axis=0, ddof=1) if finite.shape[0] > 1 else np.zeros(entries.shape[1])
            )
            mean = finite.mean(axis=0) if finite.shape[0] else np.full(entries.shape[1], np.nan)
            mean_se = np.nanmean(se, axis=0) if np.any(np.isfinite(se)) else se[0]
            for i, name in enumerate(self.entry_names):
                lines.append(
                    f"    {name:>16s} = {mean[i]:.6g} ({spread[i]:.3g}) [{mean_se[i]:.3g}]"
                )
        else:
            lines.append("  estimate (standard error):")
            for i, name in enumerate(self.entry_names):
                lines.append(f"    {name:>16s} = {entries[0, i]:.6g} ({se[0, i]:.3g})")
        return lines

    def _extra_lines(self) -> list[str]:
        return []

    def _boundary_lines(self) -> list[str]:
        flags = np.atleast_1d(self.on_boundary)
        if not np.any(flags):
            return []
        if self.batched:
            return [f"  ON THE BOUNDARY (a zero eigenvalue of Q or R) in {int(flags.sum())} run(s)"]
        dirs = self.boundary_directions()
        described = "; ".join(
            f"{name} along {np.array2string(v[:, i], precision=3)}"
            for name, v in dirs.items()
            for i in range(v.shape[1])
        )
        return [f"  ON THE BOUNDARY: zero eigenvalue of {described}"]

    def summary(self) -> str:
        """Readable multi-line report of the estimate and its diagnostics."""
        lines = [f"Noise covariance estimate: {self.method} ({self.variant})"]
        lines += self._extra_lines()
        lines += self._parameter_lines()
        lines += self._boundary_lines()
        lines += [f"  note: {note}" for note in self.notes]
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dictionary of every field (arrays as nested lists, NaN as None)."""
        data: dict[str, Any] = {}
        for f in fields(self):
            if f.name == "structure":
                continue  # described by parameter_names and options
            value = getattr(self, f.name)
            if isinstance(value, tuple) and value and all(hasattr(v, "to_dict") for v in value):
                value = [v.to_dict() for v in value]  # e.g. a fleet's per-log estimates
            data[f.name] = value.to_dict() if hasattr(value, "to_dict") else value
        data["standard_errors"] = self.standard_errors
        return dict(jsonable(data))


@dataclass(frozen=True, eq=False)
class CMEstimate(NoiseCovEstimate):
    """Result of the correlation method (:func:`estimate_cm`).

    Attributes
    ----------
    Q_unconstrained, R_unconstrained : ndarray
        Unconstrained least-squares solution (equal to ``Q``, ``R`` when it is PSD
        or when ``constraint="none"``).
    min_eigenvalues : (2,) or (n_runs, 2) ndarray
        Smallest eigenvalues of the unconstrained ``Q`` and ``R``.
    constraint_active : bool or (n_runs,) ndarray
        True where the PSD constraint changed the answer.
    converged : bool or (n_runs,) ndarray
        False where the constrained solver hit its iteration limit.
    n_used : int
        Innovations used after the burn-in.
    burn_in : int
        Innovations dropped at the start.
    n_lags : int
        Autocovariance lags ``0 .. n_lags - 1`` fitted.
    filter_gain : (n, p) ndarray
        Filter-form gain of the innovation filter.
    sample_autocovariance, fitted_autocovariance : ndarray
        ``(n_lags, p, p)`` (or batched) sample and fitted autocovariances.
    identifiability : IdentifiabilityReport
    passes : int
        Estimation passes (more than one when refined).
    refinement_converged : bool or None
        True when the last pass moved no parameter by more than the tolerance
        (in standard errors); None when not refined.
    pass_history : tuple of ndarray
        ``theta`` after each pass.
    per_log : tuple of CMEstimate
        Each log's own estimate, for a pooled fleet estimated with
        ``per_log=True`` (empty otherwise).
    """

    Q_unconstrained: FloatArray
    R_unconstrained: FloatArray
    min_eigenvalues: FloatArray
    constraint_active: BoolArray
    converged: BoolArray
    n_used: int
    burn_in: int
    n_lags: int
    filter_gain: FloatArray
    sample_autocovariance: FloatArray
    fitted_autocovariance: FloatArray
    identifiability: IdentifiabilityReport
    passes: int = 1
    refinement_converged: bool | None = None
    pass_history: tuple[FloatArray, ...] = ()
    per_log: tuple[CMEstimate, ...] = ()

    _array_fields: ClassVar[tuple[str, ...]] = (
        "Q_unconstrained",
        "R_unconstrained",
        "min_eigenvalues",
        "constraint_active",
        "converged",
        "filter_gain",
        "sample_autocovariance",
        "fitted_autocovariance",
    )

    def _extra_lines(self) -> list[str]:
        ident = self.identifiability
        logs = int(self.options.get("n_logs", 1))
        lines = [
            f"  samples per log {self.n_samples}, burn-in {self.burn_in}, used {self.n_used}, "
            f"lags 0..{self.n_lags - 1}"
            if logs <= 1
            else f"  pooled over {logs} logs: {self.n_samples} samples, {self.burn_in} dropped "
            f"by the burn-ins, {self.n_used} used, lags 0..{self.n_lags - 1}",
        ]
        if self.refinement_converged is not None:
            state = "converged" if self.refinement_converged else "NOT converged"
            lines.append(f"  refined: {self.passes} estimation pass(es), {state}")
        lines += [
            f"  identifiability: rank {ident.rank}/{ident.n_parameters}, "
            f"condition number {ident.condition_number:.3g}",
            f"  constraint: {self.options.get('constraint')}",
        ]
        mins = np.atleast_2d(self.min_eigenvalues)
        n_indef = int(np.count_nonzero(np.any(mins < 0, axis=-1)))
        lines.append(
            f"  unconstrained min eigenvalues Q {mins[:, 0].min():.3g}, R {mins[:, 1].min():.3g}"
            + (f" (indefinite in {n_indef} of {mins.shape[0]} runs)" if self.batched else "")
        )
        active = int(np.count_nonzero(self.constraint_active))
        if active:
            lines.append(f"  PSD constraint active in {active} run(s)")
        if not np.all(self.converged):
            lines.append(
                f"  WARNING: constrained solver did not converge in "
                f"{int(np.count_nonzero(~self.converged))} run(s)"
            )
        return lines


@dataclass(frozen=True, eq=False)
class Trajectory:
    """``theta_hat`` and ``P_theta`` after every measurement update.

    Attributes
    ----------
    theta : (N, k) or (n_runs, N, k) ndarray
    P_theta : (N, k, k) or (n_runs, N, k, k) ndarray
    """

    theta: FloatArray
    P_theta: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "theta", freeze_arrays(self.theta))
        object.__setattr__(self, "P_theta", freeze_arrays(self.P_theta))

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dictionary."""
        return dict(jsonable({"theta": self.theta, "P_theta": self.P_theta}))


@dataclass(frozen=True, eq=False)
class ThreeOMEstimate(NoiseCovEstimate):
    """Result of the recursive estimators (:func:`estimate_threeom`, plain EKF).

    Attributes
    ----------
    theta_covariance : (k, k) or (n_runs, k, k) ndarray
        ``P_theta`` after the last sample (in ``theta`` coordinates).
    diverged : bool or (n_runs,) ndarray
        True where the recursion produced NaN/inf or an indefinite
        ``P_theta``; those runs have NaN ``Q`` and ``R``.
    diverged_at : int or (n_runs,) ndarray
        Sample index of the divergence (-1 where none).
    log_likelihood : float or (n_runs,) ndarray
        Gaussian log-likelihood of the innovations along the run (with the
        changing ``theta_hat``; a diagnostic, not the exact likelihood).
    trajectory : Trajectory or None
        ``theta_hat`` and ``P_theta`` after every measurement, on request.
    innovation_covariance : (p, p) or (n_runs, p, p) ndarray
        ``S = H P_x H^T + R`` at the last measurement (NaN for diverged runs).
    """

    theta_covariance: FloatArray
    diverged: BoolArray
    diverged_at: np.ndarray[Any, np.dtype[np.int64]]
    log_likelihood: FloatArray
    trajectory: Trajectory | None
    innovation_covariance: FloatArray

    _array_fields: ClassVar[tuple[str, ...]] = (
        "theta_covariance",
        "diverged",
        "diverged_at",
        "log_likelihood",
        "innovation_covariance",
    )

    @property
    def theta_standard_errors(self) -> FloatArray:
        """``sqrt(diag(P_theta))``: the estimator's own uncertainty of ``theta``."""
        return np.asarray(
            np.sqrt(np.maximum(np.diagonal(self.theta_covariance, axis1=-2, axis2=-1), 0.0))
        )

    def _extra_lines(self) -> list[str]:
        lines = [
            f"  samples per log {self.n_samples}, parametrisation "
            f"{self.options.get('parametrisation')}",
        ]
        n_div = int(np.count_nonzero(self.diverged))
        if n_div:
            lines.append(f"  WARNING: diverged in {n_div} run(s) (Q, R set to NaN there)")
        return lines


@dataclass(frozen=True, eq=False)
class MLEEstimate(NoiseCovEstimate):
    """Result of maximum likelihood (:func:`estimate_mle`).

    ``parameter_covariance`` is the inverse information in the free entries of
    ``Q`` and ``R``: observed, or expected for long gap-free logs
    (``options["information"]`` says which; NaN where the likelihood is flat).

    Attributes
    ----------
    log_likelihood : float or (n_runs,) ndarray
        The exact log-likelihood at the estimate (constants included).
    aic, bic : float or (n_runs,) ndarray
        ``2 k - 2 log L`` and ``k log(N_obs) - 2 log L`` (``k`` free parameters,
        ``N_obs`` samples with at least one measured value).
    converged : bool or (n_runs,) ndarray
        False where the optimiser stopped before its tolerance.
    iterations : int or (n_runs,) ndarray
        Newton iterations.
    at_zero : (k,) or (n_runs, k) bool ndarray
        Entries whose maximum is at zero (on the boundary, reached exactly).
    variances : (k,) bool ndarray
        Entries that are variances (diagonal entries, coefficients of PSD basis
        matrices): positive, with log-scale intervals.
    information : (k, k) or (n_runs, k, k) ndarray
        The information in the entries: observed (negative Hessian of the
        log-likelihood) or, for long gap-free logs, expected.
    n_observed : int or (n_runs,) ndarray
        Scalar measurements in the likelihood (missing ones excluded).
    n_evaluations : int
        Filter passes (each with its score) the whole estimate took.
    """

    log_likelihood: Any
    aic: Any
    bic: Any
    converged: Any
    iterations: Any
    at_zero: BoolArray
    variances: BoolArray
    information: FloatArray
    n_observed: Any
    n_evaluations: int

    _array_fields: ClassVar[tuple[str, ...]] = (
        "log_likelihood",
        "aic",
        "bic",
        "converged",
        "iterations",
        "at_zero",
        "variances",
        "information",
        "n_observed",
    )

    def confidence_intervals(
        self, level: float = 0.95, *, scale: str = "log"
    ) -> tuple[FloatArray, FloatArray]:
        """Wald intervals of ``entries`` at ``level`` from the observed information.

        ``scale="log"`` (default): a variance (see :attr:`variances`) whose
        standard error is below its value gets the interval ``v exp(+-z se / v)``
        of its logarithm, which covers better in short logs, where a variance's
        sampling distribution is skewed; other entries ``+-z se``, a variance's
        lower limit at least 0. ``scale="linear"``: ``+-z se`` for all (variances
        clipped at 0). An entry at zero gets the one-sided ``[0, z_level se]``.

        Returns
        -------
        (lower, upper) : ndarrays shaped like ``entries``
        """
        if not 0.0 < float(level) < 1.0:
            raise ValueError(f"level must lie strictly between 0 and 1, got {level!r}.")
        if scale not in ("log", "linear"):
            raise ValueError(f"scale must be 'log' or 'linear', got {scale!r}.")
        se = self.standard_errors
        z = float(ndtri(0.5 + 0.5 * level))
        lower, upper = self.entries - z * se, self.entries + z * se
        if self.variances.any():  # a variance's interval cannot reach below zero
            lower = np.where(self.variances, np.maximum(lower, 0.0), lower)
        if scale == "log":
            # the log scale where the variance is well away from zero (se < v); nearer
            # zero its Wald interval in the log is meaningless (v exp(z se / v) explodes)
            logs = self.variances & (self.entries > 0) & (se < self.entries)
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                spread = np.exp(z * se / np.where(logs, self.entries, 1.0))
            lower = np.where(logs, self.entries / spread, lower)
            upper = np.where(logs, self.entries * spread, upper)
        lower = np.where(self.at_zero, 0.0, lower)
        upper = np.where(self.at_zero, float(ndtri(level)) * se, upper)
        return np.asarray(lower), np.asarray(upper)

    def _extra_lines(self) -> list[str]:
        ll = np.atleast_1d(self.log_likelihood)
        lines = [
            f"  samples per log {self.n_samples}; {self.n_evaluations} filter passes; "
            + (
                f"log-likelihood {float(ll[0]):.6g}, AIC {float(np.atleast_1d(self.aic)[0]):.6g}, "
                f"BIC {float(np.atleast_1d(self.bic)[0]):.6g}"
                if not self.batched
                else f"mean log-likelihood {float(np.mean(ll)):.6g}"
            )
        ]
        unconverged = int(np.count_nonzero(~np.atleast_1d(self.converged)))
        if unconverged:
            lines.append(f"  WARNING: not converged in {unconverged} run(s)")
        return lines
