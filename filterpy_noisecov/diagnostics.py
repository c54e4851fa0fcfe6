"""Innovation diagnostics: whiteness (autocorrelation, portmanteau test) and NIS.

A filter whose Q and R are right produces innovations that are white with
covariance ``S = H P H^T + R``. :func:`whiteness` measures both properties on
a log of innovations; the tuning adapters report it before and after tuning.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.stats
from numpy.typing import ArrayLike

from ._autocovariance import lagged_products
from ._linalg import FloatArray
from ._result import jsonable
from ._validation import as_covariance, as_float_array, check_count, data_scale
from .exceptions import DataError, DimensionError

__all__ = ["WhitenessReport", "plot_autocorrelation", "whiteness"]


@dataclass(frozen=True, eq=False)
class WhitenessReport:
    """Whiteness and consistency of one innovation log.

    Attributes
    ----------
    n_samples : int
        Innovations used (after the burn-in).
    autocorrelation : (n_lags, p, p) ndarray
        Normalised autocorrelation ``C[j][a, b] / sqrt(C[0][a, a] C[0][b, b])``
        at lags ``1 .. n_lags``.
    band : float
        ``1.96 / sqrt(N)``: the 95 % band of a white sequence.
    fraction_outside : float
        Fraction of the autocorrelation entries outside the band (about 5 %
        for white innovations).
    portmanteau : float
        Hosking's multivariate Ljung-Box statistic
        ``N^2 sum_j tr(C_j^T C_0^-1 C_j C_0^-1) / (N - j)``.
    dof : int
        Its degrees of freedom, ``p^2 n_lags``.
    p_value : float
        ``P(chi2(dof) > portmanteau)``: small values reject whiteness.
    nis_mean : float or None
        Mean normalised innovation squared ``e^T S^-1 e`` (``p`` when S is right).
    nis_interval : (float, float) or None
        Its 95 % interval, ``chi2(N p)`` quantiles divided by ``N``.
    """

    n_samples: int
    autocorrelation: FloatArray
    band: float
    fraction_outside: float
    portmanteau: float
    dof: int
    p_value: float
    nis_mean: float | None
    nis_interval: tuple[float, float] | None

    @property
    def white(self) -> bool:
        """True when the portmanteau test does not reject whiteness at the 5 % level."""
        return self.p_value > 0.05

    @property
    def nis_consistent(self) -> bool | None:
        """True when the mean NIS lies in its 95 % interval (None without S)."""
        if self.nis_mean is None or self.nis_interval is None:
            return None
        return self.nis_interval[0] <= self.nis_mean <= self.nis_interval[1]

    def summary(self) -> str:
        """One line: the test result and the NIS check."""
        text = (
            f"whiteness: portmanteau {self.portmanteau:.1f} on {self.dof} dof, "
            f"p = {self.p_value:.3g} "
            f"({'white' if self.white else 'NOT white'}); {100 * self.fraction_outside:.1f} % of "
            f"autocorrelations outside +-{self.band:.3f}"
        )
        if self.nis_mean is not None and self.nis_interval is not None:
            lo, hi = self.nis_interval
            text += f"; mean NIS {self.nis_mean:.3f} (95 % interval {lo:.3f} .. {hi:.3f})"
        return text

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dictionary."""
        return dict(
            jsonable(
                {
                    "n_samples": self.n_samples,
                    "band": self.band,
                    "fraction_outside": self.fraction_outside,
                    "portmanteau": self.portmanteau,
                    "dof": self.dof,
                    "p_value": self.p_value,
                    "white": self.white,
                    "nis_mean": self.nis_mean,
                    "nis_interval": self.nis_interval,
                    "nis_consistent": self.nis_consistent,
                    "autocorrelation": self.autocorrelation,
                }
            )
        )


def whiteness(
    innovations: ArrayLike,
    innovation_covariance: ArrayLike | None = None,
    *,
    n_lags: int | None = None,
    burn_in: int = 0,
) -> WhitenessReport:
    """Test a log of innovations for whiteness and (given ``S``) consistency.

    Parameters
    ----------
    innovations : (N, p) array_like
    innovation_covariance : (p, p) array_like, optional
        The filter's own ``S = H P H^T + R``; enables the NIS check.
    n_lags : int, optional
        Lags of the portmanteau test (default ``min(20, N // 10)``).
    burn_in : int, default 0
        Innovations dropped at the start.

    Returns
    -------
    WhitenessReport

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov.diagnostics import whiteness
    >>> e = np.random.default_rng(0).standard_normal((5000, 2))
    >>> report = whiteness(e, np.eye(2))
    >>> report.white, report.nis_consistent
    (True, True)
    >>> whiteness(np.cumsum(e, axis=0) * 0.1, np.eye(2)).white  # a random walk is not white
    False
    """
    e = as_float_array(innovations, "innovations")
    if e.ndim == 1:
        e = e[:, None]
    if e.ndim != 2:
        raise DimensionError(f"innovations has shape {e.shape} but should be (n_samples, p).")
    e = e[check_count(burn_in, "burn_in", minimum=0) :]
    n, p = e.shape
    lags = min(20, n // 10) if n_lags is None else check_count(n_lags, "n_lags")
    if lags < 1 or n < 2 * lags:
        raise DataError(
            f"{n} innovations are too few for a whiteness test with {max(lags, 1)} lags."
        )
    if not np.all(np.isfinite(e)):
        raise DataError("innovations contain NaN or infinite values.")
    unit = data_scale(e)  # a power of two: products of data near 1e154 stay finite
    C = lagged_products(e / unit, lags + 1)
    variances = np.diag(C[0])
    if np.any(variances <= 1e-300) or np.linalg.cond(C[0]) > 1e15:
        flat = int(np.argmin(variances))
        raise DataError(
            f"the innovations are degenerate (output {flat} has variance {variances[flat]:.3g} "
            "relative to the others, or the outputs are linearly dependent): whiteness is not "
            "defined for a channel without noise."
        )
    C0_inv = np.linalg.inv(C[0])
    scale = np.sqrt(np.diag(C[0]))
    rho = C[1:] / np.outer(scale, scale)
    band = 1.96 / np.sqrt(n)
    terms = np.einsum("jba,bc,jcd,da->j", C[1:], C0_inv, C[1:], C0_inv)
    stat = float(n**2 * np.sum(terms / (n - np.arange(1, lags + 1))))
    dof = p * p * lags
    nis_mean = nis_interval = None
    if innovation_covariance is not None:
        S = as_covariance(innovation_covariance, "innovation_covariance", p, positive_definite=True)
        nis_mean = float(
            np.einsum("ka,ab,kb->k", e / unit, np.linalg.inv(S / unit**2), e / unit).mean()
        )
        lo, hi = scipy.stats.chi2.ppf([0.025, 0.975], n * p) / n
        nis_interval = (float(lo), float(hi))
    return WhitenessReport(
        n_samples=n,
        autocorrelation=rho,
        band=float(band),
        fraction_outside=float(np.mean(np.abs(rho) > band)),
        portmanteau=stat,
        dof=dof,
        p_value=float(scipy.stats.chi2.sf(stat, dof)),
        nis_mean=nis_mean,
        nis_interval=nis_interval,
    )


def plot_autocorrelation(reports: Mapping[str, WhitenessReport], path: str | None = None) -> Any:
    """Plot the normalised innovation autocorrelation of several reports (e.g. before/after).

    matplotlib is imported only here (its object API: no global state or backend
    change). Returns the figure; with ``path`` it is
    also saved there.
    """
    from matplotlib.figure import Figure  # the object API: no global backend change

    fig = Figure(figsize=(7, 3.5))
    ax = fig.subplots()
    for offset, (label, report) in enumerate(reports.items()):
        rho = report.autocorrelation
        lags = np.arange(1, rho.shape[0] + 1)
        diag = np.einsum("jaa->ja", rho)
        width = 0.8 / max(len(reports), 1)
        for a in range(diag.shape[1]):
            ax.bar(
                lags + offset * width - 0.4 + width / 2,
                diag[:, a],
                width=width,
                label=f"{label}, output {a}" if diag.shape[1] > 1 else label,
                alpha=0.8,
            )
        ax.axhline(report.band, color="k", ls=":", lw=1)
        ax.axhline(-report.band, color="k", ls=":", lw=1)
    ax.set_xlabel("lag")
    ax.set_ylabel("normalised autocorrelation")
    ax.set_title("Innovation autocorrelation (dotted: 95 % band of white noise)")
    ax.legend(fontsize="small")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig
