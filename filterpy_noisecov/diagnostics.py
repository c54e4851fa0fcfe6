"""Innovation diagnostics: whiteness (autocorrelation, portmanteau test) and NIS.

A filter whose Q and R are right produces innovations that are white with
covariance ``S = H P H^T + R``. :func:`whiteness` measures both properties on
a log of innovations; the tuning adapters report it before and after tuning.

Missing innovations (NaN) are left out: the autocovariance at lag ``j`` of
outputs ``(a, b)`` averages the ``n_j[a, b]`` products whose two entries were
both observed, the portmanteau statistic weighs each lag by the exact
covariance of those averages under whiteness (which needs the counts of the
pairs of pairs), and the NIS counts the observed entries only. Without a
missing value the computation is the gap-free one, unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.stats
from numpy.typing import ArrayLike

from ._autocovariance import lagged_products, lagged_sums
from ._linalg import FloatArray
from ._result import jsonable
from ._validation import TIME_BLOCK, as_covariance, as_float_array, check_count, data_scale
from .exceptions import DataError, DimensionError

__all__ = ["WhitenessReport", "plot_autocorrelation", "whiteness"]


@dataclass(frozen=True, eq=False)
class WhitenessReport:
    """Whiteness and consistency of one innovation log.

    Attributes
    ----------
    n_samples : int
        Innovations in the log after the burn-in (missing ones included).
    autocorrelation : (n_lags, p, p) ndarray
        Normalised autocorrelation ``C[j][a, b] / sqrt(C[0][a, a] C[0][b, b])``
        at lags ``1 .. n_lags`` (with gaps each ``C[j][a, b]`` averages the
        ``pair_counts[j, a, b]`` observed pairs; NaN where there is none).
    band : float
        ``1.96 / sqrt(N)``: the 95 % band of a white sequence. With gaps the
        band of the entry with the fewest pairs, ``1.96 / sqrt(min n_j[a, b])``
        (each entry's own band, ``1.96 / sqrt(n_j[a, b])``, lies inside it).
    fraction_outside : float
        Fraction of the autocorrelation entries outside the band (about 5 %
        for white innovations; with gaps, outside each entry's own band).
    portmanteau : float
        Hosking's multivariate Ljung-Box statistic
        ``N^2 sum_j tr(C_j^T C_0^-1 C_j C_0^-1) / (N - j)``. With gaps
        ``sum_j c_j^T V_j^-1 c_j``, ``c_j`` the entries of ``C_j`` with pairs and
        ``V_j`` their covariance under whiteness,
        ``V_j[ab, cd] = n_j[ab, cd] C_0[a, c] C_0[b, d] / (n_j[a, b] n_j[c, d])``
        (``n_j[ab, cd]``: the steps where all four entries were observed).
    dof : int
        Its degrees of freedom, ``p^2 n_lags`` (with gaps: the entries with pairs).
    p_value : float
        ``P(chi2(dof) > portmanteau)``: small values reject whiteness.
    nis_mean : float or None
        Mean normalised innovation squared ``e^T S^-1 e`` (``p`` when S is right).
        With gaps ``p`` times the mean over the observed scalars:
        ``p sum_k e_o^T S_oo^-1 e_o / n_observed_values`` (``o`` the observed
        entries of step ``k``), again ``p`` when ``S`` is right.
    nis_interval : (float, float) or None
        Its 95 % interval, ``chi2(N p)`` quantiles divided by ``N`` (with gaps
        ``p chi2(n_observed_values) / n_observed_values``).
    n_observed : int
        Innovations with at least one observed entry (``n_samples`` without gaps).
    n_observed_values : int
        Observed scalar innovations (``n_samples * p`` without gaps).
    pair_counts : (n_lags + 1, p, p) ndarray of int
        ``n_j[a, b]``: steps ``k`` with ``e[k + j, a]`` and ``e[k, b]`` both
        observed, lag 0 first (``N - j`` without gaps).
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
    n_observed: int
    n_observed_values: int
    pair_counts: np.ndarray[Any, np.dtype[np.int64]]

    @property
    def has_gaps(self) -> bool:
        """True when some innovations were missing."""
        return bool(self.n_observed_values < self.n_samples * self.autocorrelation.shape[-1])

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
        if self.has_gaps:
            p = self.autocorrelation.shape[-1]
            text += f"; {self.n_observed} of {self.n_samples} innovations observed" + (
                f" ({self.n_observed_values} of {self.n_samples * p} values)" if p > 1 else ""
            )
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
                    "n_observed": self.n_observed,
                    "n_observed_values": self.n_observed_values,
                    "pair_counts": self.pair_counts,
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
    e = as_float_array(innovations, "innovations", allow_missing=True)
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
    if np.isinf(e).any():
        raise DataError(
            f"innovations contain {int(np.isinf(e).sum())} infinite value(s); mark a missing "
            "innovation as NaN, not as infinity."
        )
    if np.isnan(e).any():
        return _whiteness_with_gaps(e, innovation_covariance, lags)
    unit = data_scale(e)  # a power of two: products of data near 1e154 stay finite
    C = lagged_products(e / unit, lags + 1)
    variances = np.diag(C[0])
    if np.any(variances <= 1e-300) or np.linalg.cond(C[0]) > 1e15:
        raise _degenerate(variances)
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
    counts = np.broadcast_to((n - np.arange(lags + 1))[:, None, None], (lags + 1, p, p))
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
        n_observed=n,
        n_observed_values=n * p,
        pair_counts=np.array(counts, dtype=np.int64),
    )


def _degenerate(variances: FloatArray) -> DataError:
    flat = int(np.argmin(variances))
    return DataError(
        f"the innovations are degenerate (output {flat} has variance {variances[flat]:.3g} "
        "relative to the others, or the outputs are linearly dependent): whiteness is not "
        "defined for a channel without noise."
    )


def _whiteness_with_gaps(
    e: FloatArray, innovation_covariance: ArrayLike | None, lags: int
) -> WhitenessReport:
    """:func:`whiteness` of innovations with missing (NaN) entries, from the observed pairs."""
    n, p = e.shape
    observed = ~np.isnan(e)
    rows = observed.any(axis=1)
    n_rows, n_values = int(rows.sum()), int(observed.sum())
    if n_rows < 2 * lags:
        raise DataError(
            f"{n_rows} of {n} innovations are observed, too few for a whiteness test with "
            f"{lags} lags (at least {2 * lags} are needed); use fewer lags or a longer log."
        )
    unseen = np.flatnonzero(~observed.any(axis=0))
    if unseen.size:
        raise DataError(
            f"output {int(unseen[0])} has no observed innovation after the burn-in: whiteness "
            "is not defined for it; drop that output or use a log where it is measured."
        )
    unit = data_scale(np.where(observed, e, 0.0))
    x = np.where(observed, e / unit, 0.0)
    mask = observed.astype(np.float64)
    counts = np.rint(lagged_sums(mask, 0, lags + 1))  # exact: integers in float64
    with np.errstate(invalid="ignore", divide="ignore"):
        C = np.where(counts > 0, lagged_sums(x, 0, lags + 1) / np.maximum(counts, 1.0), np.nan)
    variances = np.diag(C[0]).copy()
    C0 = np.nan_to_num(C[0])  # outputs never observed together: only zero counts meet them
    if np.any(variances <= 1e-300) or np.linalg.cond(C0) > 1e15:
        raise _degenerate(variances)
    scale = np.sqrt(variances)
    rho = C[1:] / np.outer(scale, scale)
    paired = counts[1:] > 0
    with np.errstate(divide="ignore"):
        bands = 1.96 / np.sqrt(counts[1:])
    band = float(1.96 / np.sqrt(counts[1:][paired].min())) if paired.any() else float("nan")
    stat, dof = _gapped_portmanteau(observed, C, counts, C0, lags)
    nis_mean = nis_interval = None
    if innovation_covariance is not None:
        S = as_covariance(innovation_covariance, "innovation_covariance", p, positive_definite=True)
        total = _nis_sum(x, observed, S / unit**2)
        nis_mean = float(p * total / n_values)
        lo, hi = p * scipy.stats.chi2.ppf([0.025, 0.975], n_values) / n_values
        nis_interval = (float(lo), float(hi))
    return WhitenessReport(
        n_samples=n,
        autocorrelation=rho,
        band=band,
        fraction_outside=float(np.mean(np.abs(rho[paired]) > bands[paired])),
        portmanteau=stat,
        dof=dof,
        p_value=float(scipy.stats.chi2.sf(stat, dof)) if dof else float("nan"),
        nis_mean=nis_mean,
        nis_interval=nis_interval,
        n_observed=n_rows,
        n_observed_values=n_values,
        pair_counts=counts.astype(np.int64),
    )


def _gapped_portmanteau(
    observed: np.ndarray[Any, np.dtype[np.bool_]],
    C: FloatArray,
    counts: FloatArray,
    C0: FloatArray,
    lags: int,
) -> tuple[float, int]:
    """``sum_j c_j^T V_j^-1 c_j`` over the lags ``1 .. lags`` and the entries with pairs.

    Under whiteness ``Cov(C_j[a, b], C_j[c, d]) = n_j[ab, cd] C_0[a, c] C_0[b, d] /
    (n_j[a, b] n_j[c, d])`` (only products at the same step are correlated), with
    ``n_j[ab, cd] = sum_k m[k+j, a] m[k+j, c] m[k, b] m[k, d]`` (``m``: observed), from
    :func:`_quadruple_counts`. Without gaps this is ``sum_j (N - j) tr(C_j^T C_0^-1 C_j
    C_0^-1)``. A singular ``V_j`` (entries observed only together) keeps its range.
    """
    p = observed.shape[1]
    quads = _quadruple_counts(observed, lags)  # [j, (a, c), (b, d)]
    quads = quads.reshape(lags, p, p, p, p).transpose(0, 1, 3, 2, 4).reshape(lags, p * p, p * p)
    kron = np.einsum("ac,bd->abcd", C0, C0).reshape(p * p, p * p)
    stat, dof = 0.0, 0
    for j in range(1, lags + 1):
        n_j = counts[j].reshape(-1)
        keep = n_j > 0
        if not keep.any():
            continue
        c = C[j].reshape(-1)[keep]
        V = quads[j - 1][np.ix_(keep, keep)] * kron[np.ix_(keep, keep)]
        V /= np.outer(n_j[keep], n_j[keep])
        try:
            stat += float(c @ np.linalg.solve(V, c))
            dof += int(keep.sum())
        except np.linalg.LinAlgError:
            w, v = np.linalg.eigh(0.5 * (V + V.T))
            good = w > 1e-12 * max(float(w.max()), 0.0)
            stat += float(np.sum((v[:, good].T @ c) ** 2 / w[good]))
            dof += int(good.sum())
    return stat, dof


#: Largest number of (later, earlier) pairs of observation patterns counted in one table.
MAX_PATTERN_PAIRS = 2**22


def _quadruple_counts(observed: np.ndarray[Any, np.dtype[np.bool_]], lags: int) -> FloatArray:
    """``sum_k o[k+j] o[k]^T`` for ``j = 1 .. lags``, ``o[k]`` the outer product of step
    ``k``'s observed entries (flattened ``(a, c)``): shape ``(lags, p^2, p^2)``.

    The steps have few patterns of observed entries, so per lag the pairs of patterns are
    counted (one ``bincount``) and mapped through the patterns' outer products; with too
    many patterns for that table, the products are summed in time blocks. No ``(N, p^2)``
    array either way; the counts are exact integers in float64.
    """
    n, p = observed.shape
    patterns, which = np.unique(observed, axis=0, return_inverse=True)
    which = np.asarray(which).reshape(-1)
    u = patterns.shape[0]
    outer = (patterns[:, :, None] & patterns[:, None, :]).reshape(u, p * p).astype(np.float64)
    out = np.zeros((lags, p * p, p * p))
    for j in range(1, lags + 1):
        later, earlier = which[j:], which[: n - j]
        if u * u <= MAX_PATTERN_PAIRS:
            table = np.bincount(later * u + earlier, minlength=u * u).reshape(u, u)
            out[j - 1] = outer.T @ table.astype(np.float64) @ outer
            continue
        for start in range(0, n - j, TIME_BLOCK):
            stop = start + TIME_BLOCK
            out[j - 1] += outer[later[start:stop]].T @ outer[earlier[start:stop]]
    return np.rint(out)


def _nis_sum(x: FloatArray, observed: np.ndarray[Any, np.dtype[np.bool_]], S: FloatArray) -> float:
    """``sum_k e_o^T S_oo^-1 e_o`` over the steps, one pattern of observed entries at a time."""
    patterns, which = np.unique(observed, axis=0, return_inverse=True)
    which = np.asarray(which).reshape(-1)
    total = 0.0
    for i, pattern in enumerate(patterns):
        if not pattern.any():
            continue
        rows = x[which == i][:, pattern]
        inverse = np.linalg.inv(S[np.ix_(pattern, pattern)])
        total += float(np.einsum("ka,ab,kb->", rows, inverse, rows))
    return total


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
