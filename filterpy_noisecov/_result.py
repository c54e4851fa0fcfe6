"""Immutable result records returned by the estimators."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from ._linalg import FloatArray

BoolArray = np.ndarray[Any, np.dtype[np.bool_]]


def _jsonable(value: Any) -> Any:
    """Convert numpy values (recursively) into plain JSON-compatible Python values."""
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        number = float(value)
        return number if np.isfinite(number) else None
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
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
        Unit directions in parameter space that the data cannot see
        (``d = k - rank``); empty when identifiable.
    rtol : float
        Relative singular-value threshold used for the rank.
    """

    identifiable: bool
    rank: int
    n_parameters: int
    condition_number: float
    singular_values: FloatArray
    parameter_names: tuple[str, ...]
    null_space: FloatArray
    rtol: float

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
            _jsonable(
                {
                    "identifiable": self.identifiable,
                    "rank": self.rank,
                    "n_parameters": self.n_parameters,
                    "condition_number": self.condition_number,
                    "singular_values": self.singular_values,
                    "parameter_names": list(self.parameter_names),
                    "null_space": self.describe_null_space(),
                    "rtol": self.rtol,
                }
            )
        )


@dataclass(frozen=True, eq=False)
class NoiseCovEstimate:
    """Estimated noise covariances and everything needed to judge them.

    Arrays are read-only. For a batch of logs every per-run field carries a
    leading ``n_runs`` axis (``Q`` is ``(n_runs, g, g)``).

    Attributes
    ----------
    Q : (g, g) or (n_runs, g, g) ndarray
        Process-noise covariance in the coordinates of the model's ``G``.
    R : (p, p) or (n_runs, p, p) ndarray
        Measurement-noise covariance.
    method : str
        Estimator name, e.g. ``"cm"``.
    variant : str
        Human-readable variant, e.g. ``"filter gain"`` or ``"K = 0 predictor"``.
    options : Mapping
        The options actually used (defaults filled in).
    parameter_names : tuple of str
        Names of the free parameters ``theta``.
    theta : (k,) or (n_runs, k) ndarray
        Free parameters of the returned ``Q``, ``R``.
    Q_unconstrained, R_unconstrained : ndarray
        Unconstrained least-squares solution (equal to ``Q``, ``R`` when it is PSD
        or when ``constraint="none"``).
    min_eigenvalues : (2,) or (n_runs, 2) ndarray
        Smallest eigenvalues of the unconstrained ``Q`` and ``R``.
    constraint_active : bool or (n_runs,) ndarray
        True where the PSD constraint changed the answer.
    converged : bool or (n_runs,) ndarray
        False where the constrained solver hit its iteration limit.
    n_samples : int
        Samples per log.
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
    """

    Q: FloatArray
    R: FloatArray
    method: str
    variant: str
    options: Mapping[str, Any]
    parameter_names: tuple[str, ...]
    theta: FloatArray
    Q_unconstrained: FloatArray
    R_unconstrained: FloatArray
    min_eigenvalues: FloatArray
    constraint_active: BoolArray
    converged: BoolArray
    n_samples: int
    n_used: int
    burn_in: int
    n_lags: int
    filter_gain: FloatArray
    sample_autocovariance: FloatArray
    fitted_autocovariance: FloatArray
    identifiability: IdentifiabilityReport

    def __post_init__(self) -> None:
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))
        for name in (
            "Q",
            "R",
            "theta",
            "Q_unconstrained",
            "R_unconstrained",
            "min_eigenvalues",
            "constraint_active",
            "converged",
            "filter_gain",
            "sample_autocovariance",
            "fitted_autocovariance",
        ):
            array = np.array(getattr(self, name), copy=True)
            array.flags.writeable = False
            object.__setattr__(self, name, array)

    @property
    def batched(self) -> bool:
        """True when the estimate holds one result per run."""
        return self.Q.ndim == 3

    @property
    def n_runs(self) -> int | None:
        """Number of runs of a batched estimate (``None`` for a single log)."""
        return int(self.Q.shape[0]) if self.batched else None

    def summary(self) -> str:
        """Readable multi-line report of the estimate and its diagnostics."""
        ident = self.identifiability
        lines = [
            f"Noise covariance estimate: {self.method} ({self.variant})",
            f"  samples per log {self.n_samples}, burn-in {self.burn_in}, used {self.n_used}, "
            f"lags 0..{self.n_lags - 1}",
            f"  identifiability: rank {ident.rank}/{ident.n_parameters}, "
            f"condition number {ident.condition_number:.3g}",
            f"  constraint: {self.options.get('constraint')}",
        ]
        theta = np.atleast_2d(self.theta)
        if self.batched:
            lines.append(f"  runs: {theta.shape[0]}; parameter mean (std) across runs:")
            spread = theta.std(axis=0, ddof=1) if theta.shape[0] > 1 else np.zeros(theta.shape[1])
            for i, name in enumerate(self.parameter_names):
                lines.append(f"    {name:>12s} = {theta[:, i].mean():.6g} ({spread[i]:.3g})")
        else:
            for i, name in enumerate(self.parameter_names):
                lines.append(f"    {name:>12s} = {theta[0, i]:.6g}")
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
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dictionary of every field (arrays as nested lists)."""
        data = {
            "method": self.method,
            "variant": self.variant,
            "options": dict(self.options),
            "Q": self.Q,
            "R": self.R,
            "parameter_names": list(self.parameter_names),
            "theta": self.theta,
            "Q_unconstrained": self.Q_unconstrained,
            "R_unconstrained": self.R_unconstrained,
            "min_eigenvalues": self.min_eigenvalues,
            "constraint_active": self.constraint_active,
            "converged": self.converged,
            "n_samples": self.n_samples,
            "n_used": self.n_used,
            "burn_in": self.burn_in,
            "n_lags": self.n_lags,
            "filter_gain": self.filter_gain,
            "sample_autocovariance": self.sample_autocovariance,
            "fitted_autocovariance": self.fitted_autocovariance,
            "identifiability": self.identifiability.to_dict(),
        }
        return dict(_jsonable(data))
