"""Identifiability of a correlation-method design: the rank test, the invisible
directions, and fixes that are checked before they are suggested.

The rank test has two parts, because each alone can be fooled:

* a parameter whose design column is negligible against the size the column
  would have if nothing cancelled (see
  :meth:`~filterpy_noisecov._autocovariance.AutocovarianceMap.contributions`)
  has no effect on the measurements, whatever its units: column scaling alone
  would blow such a round-off column up to unit norm and call it identifiable;
* the remaining columns are scaled to unit norm (so the test does not depend
  on the units of the parameters) and their singular values decide the rank.

The directions the data cannot see are returned as an orthonormal basis of the
null space, and every suggested fix is a structure that passed the same test.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.linalg.blas
import scipy.linalg.lapack
from numpy.typing import NDArray

from ._linalg import FloatArray
from ._model import CovarianceStructure, LinearModel, ResolvedStructure
from ._result import IdentifiabilityReport

__all__ = [
    "CHOLESKY_QR_MAX_CONDITION",
    "CONDITION_BOUND_MARGIN",
    "MAX_DIRECTIONS_SHOWN",
    "DeferredSpectrumReport",
    "Hint",
    "ScaledQR",
    "Vocabulary",
    "candidate_fixes",
    "condition_bound",
    "counting_bound",
    "describe_unidentifiable",
    "factored_rank_test",
    "merged_rows",
    "n_merged_rows",
    "rank_test",
]

#: At most this many invisible directions are written out in an error message.
MAX_DIRECTIONS_SHOWN = 4
#: At most this many verified fixes are suggested.
MAX_HINTS = 4
#: Candidate structures with more parameters than this are not built to be checked.
MAX_CANDIDATE_PARAMETERS = 400


def counting_bound(n_states: int, n_outputs: int) -> int:
    """``n p + p (p + 1) / 2``: the most parameters the measurements can determine."""
    return n_states * n_outputs + n_outputs * (n_outputs + 1) // 2


#: CholeskyQR2 is used (and trusted) only below this condition number of the scaled
#: design (backward stable there: the first Gram matrix keeps ~ cond^2 eps << 1).
CHOLESKY_QR_MAX_CONDITION = 1e6


@dataclass(frozen=True, eq=False)
class ScaledQR:
    """QR ``A / norms = Q R`` of a column-scaled design, shared by the rank test (the
    singular values of ``R`` are those of the scaled design) and the least squares.

    Well-conditioned designs are factored by CholeskyQR2 (two Gram matrices, two
    Cholesky factors, one triangular solve: matrix-matrix products throughout,
    several times faster than Householder QR for tall designs), keeping
    ``Q = Q1 R2^-1`` as ``q = Q1`` and ``correction = R2``; others by Householder
    QR in LAPACK's compact form (``reflectors``).
    """

    r: FloatArray
    norms: FloatArray
    q: FloatArray | None = None
    correction: FloatArray | None = None
    reflectors: tuple[FloatArray, FloatArray] | None = None
    #: ``p`` when the first ``p * p`` rows are a symmetric block factored merged (see
    #: :func:`merged_rows`); 0 when every row was factored as it is.
    symmetric_block: int = 0

    @classmethod
    def of(
        cls,
        matrix: FloatArray,
        norms: FloatArray,
        *,
        householder: bool = False,
        symmetric_block: int = 0,
    ) -> ScaledQR:
        """Factor ``matrix / norms`` (needs at least as many rows as columns, merged).

        ``symmetric_block = p`` factors the rows of the leading symmetric ``p x p``
        block merged in pairs (:func:`merged_rows`): the same least squares on
        ``p (p - 1) / 2`` fewer rows.
        """
        scaled = _scaled_rows(matrix, norms, symmetric_block)
        if not householder:
            factor = _cholesky_qr2(scaled, norms, symmetric_block)
            if factor is not None:
                return factor
            scaled = _scaled_rows(matrix, norms, symmetric_block)  # CholeskyQR2 overwrote it
        (qr, tau), _ = scipy.linalg.qr(scaled, mode="raw", overwrite_a=True, check_finite=False)
        k = qr.shape[1]
        return cls(
            np.triu(qr[:k]),
            np.asarray(norms),
            reflectors=(np.asarray(qr), tau),
            symmetric_block=symmetric_block,
        )

    def solve(self, rhs: FloatArray) -> FloatArray:
        """Least-squares ``theta`` (unscaled) of each row of a ``(n_runs, n_rows)`` array."""
        k = self.r.shape[0]
        rhs = merged_rows(rhs, self.symmetric_block)
        if self.q is not None and self.correction is not None:
            qtb = _upper_triangular_solve(self.correction, self.q.T @ rhs.T, transpose=True)
        elif self.reflectors is None:
            raise ValueError("a ScaledQR needs either q and correction or reflectors")
        else:
            qr, tau = self.reflectors
            c = np.array(rhs.T, dtype=np.float64, order="F")  # a copy: dormqr overwrites it
            ormqr = scipy.linalg.lapack.dormqr
            lwork = int(ormqr("L", "T", qr, tau, c, -1)[1][0])
            qtb, _, info = ormqr("L", "T", qr, tau, c, max(lwork, 1), overwrite_c=1)
            if info != 0:  # pragma: no cover - LAPACK argument errors only
                raise np.linalg.LinAlgError(f"dormqr failed (info = {info})")
        theta = _upper_triangular_solve(self.r, qtb[:k])
        return np.asarray(theta.T / self.norms)


def _upper_triangular_solve(r: FloatArray, b: FloatArray, *, transpose: bool = False) -> FloatArray:
    """``r^-1 b`` (or ``r^-T b``) for an upper-triangular ``r``: LAPACK's ``trtrs`` called as
    ``scipy.linalg.solve_triangular`` calls it (a C-ordered ``r`` as its Fortran-ordered
    transpose), without that function's checks and conversions, which cost several times
    the solve of a small system."""
    if r.flags.f_contiguous:
        x, info = scipy.linalg.lapack.dtrtrs(r, b, lower=0, trans=int(transpose))
    else:
        x, info = scipy.linalg.lapack.dtrtrs(r.T, b, lower=1, trans=int(not transpose))
    if info != 0:
        raise np.linalg.LinAlgError(f"singular triangular factor (trtrs info = {info})")
    return np.asarray(x)


def n_merged_rows(n_rows: int, symmetric_block: int) -> int:
    """Rows left after :func:`merged_rows` merges the pairs of a symmetric ``p x p`` block."""
    p = symmetric_block
    return n_rows - p * (p - 1) // 2


def _pair_weights(p: int) -> FloatArray:
    """Weights of the merged rows ``(i, i..p-1)`` of a symmetric block: the sum of a row
    and its twin times ``1/2`` on the diagonal (the row itself, exactly) and ``1/sqrt 2``
    off it, so the merging operator has orthonormal rows."""
    weights = np.full(p, np.sqrt(0.5))
    weights[0] = 0.5
    return weights


def merged_rows(rhs: FloatArray, symmetric_block: int) -> FloatArray:
    """Right-hand sides ``(n_runs, n_rows)`` with the symmetric block's pairs merged.

    The first ``p * p`` entries (``p = symmetric_block``) are a symmetric ``p x p``
    block in C order: entry ``(i, j)``, ``i < j``, and its twin ``(j, i)`` become one
    entry ``(b_ij + b_ji) / sqrt 2`` and ``(i, i)`` stays; the order is that of
    ``numpy.triu_indices(p)``, then the other entries unchanged. When the design's
    rows are merged the same way (their pairs are equal rows ``a``, merged to
    ``sqrt 2 a``), the normal equations, hence the least-squares solution, are those
    of the unmerged problem: the merging is a projection with orthonormal rows onto
    a subspace that holds every column of the design.
    """
    p = symmetric_block
    if p <= 1:  # no block, or a 1 x 1 one: no pairs to merge
        return rhs
    block = rhs[:, : p * p].reshape(len(rhs), p, p)
    upper = np.triu_indices(p)
    weights = np.where(upper[0] == upper[1], 0.5, np.sqrt(0.5))
    pairs = (block + np.swapaxes(block, 1, 2))[:, upper[0], upper[1]] * weights
    return np.concatenate([pairs, rhs[:, p * p :]], axis=1)


def _scaled_rows(matrix: FloatArray, norms: FloatArray, symmetric_block: int) -> FloatArray:
    """``matrix / norms`` in Fortran order, the symmetric block's pairs of rows merged as
    in :func:`merged_rows` (one row ``i`` of the block at a time: no full-size temporary)."""
    p = symmetric_block
    if p == 0:
        return np.asfortranarray(matrix / norms)
    n_rows, k = matrix.shape
    scaled = np.empty((n_merged_rows(n_rows, p), k), order="F")
    weights, start = _pair_weights(p), 0
    for i in range(p):
        out = scaled[start : start + p - i]
        # rows (i, i..p-1) are contiguous, their twins (i..p-1, i) every p-th row
        np.add(matrix[i * p + i : (i + 1) * p], matrix[i * p + i : p * p : p], out=out)
        np.multiply(out, weights[: p - i, None], out=out)
        np.divide(out, norms, out=out)
        start += p - i
    np.divide(matrix[p * p :], norms, out=scaled[start:])
    return scaled


def _cholesky_qr2(
    scaled: FloatArray, norms: FloatArray, symmetric_block: int = 0
) -> ScaledQR | None:
    """CholeskyQR2 of a Fortran-ordered tall matrix (overwritten by ``Q``), or None when
    the matrix is too ill-conditioned for it."""
    blas, lapack = scipy.linalg.blas, scipy.linalg.lapack
    r1, info = lapack.dpotrf(blas.dsyrk(1.0, scaled, trans=1), lower=0, clean=1)
    if info != 0:
        return None
    rcond, info = lapack.dtrcon(r1, norm="1", uplo="U")
    if info != 0 or not rcond * CHOLESKY_QR_MAX_CONDITION > 1.0:
        return None
    q = blas.dtrsm(1.0, r1, scaled, side=1, lower=0, overwrite_b=1)  # A R1^-1
    r2, info = lapack.dpotrf(blas.dsyrk(1.0, q, trans=1), lower=0, clean=1)
    if info != 0:  # pragma: no cover - Q1 is orthonormal to ~cond^2 eps here
        return None
    r = blas.dtrmm(1.0, r2, r1, lower=0)  # R2 R1; Q = Q1 R2^-1 is applied, never formed
    return ScaledQR(
        np.asarray(r),
        np.asarray(norms),
        q=np.asarray(q),
        correction=np.asarray(r2),
        symmetric_block=symmetric_block,
    )


def rank_test(
    matrix: FloatArray,
    names: tuple[str, ...],
    rtol: float,
    column_bounds: FloatArray | None = None,
) -> IdentifiabilityReport:
    """Rank of a design matrix, invariant to the scaling of each parameter.

    Parameters
    ----------
    matrix : (n_rows, k) array
        Design matrix ``A`` (autocovariances = ``A theta + offset``).
    names : tuple of str
        Parameter names, one per column.
    rtol : float
        Relative threshold: singular values of the column-scaled design below
        ``rtol`` times the largest count as zero, and so does a column whose
        norm is below ``rtol`` times its bound.
    column_bounds : (k,) array, optional
        The norm each column would have without cancellation (``None``: only
        exactly zero columns count as negligible).
    """
    return factored_rank_test(matrix, names, rtol, column_bounds)[0]


def factored_rank_test(
    matrix: FloatArray,
    names: tuple[str, ...],
    rtol: float,
    column_bounds: FloatArray | None = None,
    *,
    symmetric_block: int = 0,
) -> tuple[IdentifiabilityReport, ScaledQR | None]:
    """:func:`rank_test` and, for a full-rank design, the QR it was decided with.

    A tall design with no negligible column is factored once (``A / norms = Q R``)
    and its singular values are those of ``R``; only a rank-deficient one is
    decomposed by the SVD of the scaled design itself, for its null space.
    ``symmetric_block = p`` says the first ``p * p`` rows are a symmetric block in
    C order (the lag-0 autocovariance): its pairs of equal rows are factored merged
    (:func:`merged_rows`), which changes neither ``R^T R`` nor the solution.

    When a cheap upper bound on the condition number of ``R``
    (:func:`condition_bound`) already settles both decisions the singular values
    would make (the factorisation is in its trusted range, and no singular value is
    below ``rtol`` times the largest), the report computes its singular values only
    when they are first read, from the same ``R`` and by the same routine.
    """
    k = matrix.shape[1]
    norms = np.linalg.norm(matrix, axis=0)
    bounds = norms if column_bounds is None else np.maximum(column_bounds, norms)
    negligible = norms <= rtol * bounds
    negligible |= norms == 0.0
    tall = n_merged_rows(matrix.shape[0], symmetric_block) >= k
    if k and not np.any(negligible) and tall:
        factor = ScaledQR.of(matrix, norms, symmetric_block=symmetric_block)
        limit = 1.0 / rtol if factor.q is None else min(1.0 / rtol, CHOLESKY_QR_MAX_CONDITION)
        if CONDITION_BOUND_MARGIN * condition_bound(factor.r) < limit:
            return DeferredSpectrumReport.of(factor.r, names, rtol), factor
        sing = _singular_values(factor.r)
        if factor.q is not None and not sing[0] <= CHOLESKY_QR_MAX_CONDITION * sing[-1]:
            # past CholeskyQR2's range
            factor = ScaledQR.of(matrix, norms, householder=True, symmetric_block=symmetric_block)
            sing = _singular_values(factor.r)
        top = float(sing[0])
        if top > 0 and np.all(sing > rtol * top):
            report = IdentifiabilityReport(
                identifiable=True,
                rank=k,
                n_parameters=k,
                condition_number=float(top / sing[-1]),
                singular_values=np.asarray(sing),
                parameter_names=names,
                null_space=np.zeros((k, 0)),
                rtol=rtol,
                negligible=(),
            )
            return report, factor
    return _svd_rank_test(matrix, names, rtol, norms, negligible), None


#: A condition bound settles the rank test only this far inside the thresholds, so that
#: the singular values, computed later, certainly make the same decisions (their
#: rounding errors and those of the bound are orders of magnitude smaller).
CONDITION_BOUND_MARGIN = 2.0


def condition_bound(r: FloatArray) -> float:
    """An upper bound on the 2-norm condition number of a triangular matrix (``inf``
    when it is singular): ``||X||_2 <= min(||X||_F, sqrt(||X||_1 ||X||_inf))`` for
    ``X = R`` and ``X = R^-1`` (one triangular inverse, ``k^3 / 3`` flops against
    the SVD's ``8 k^3 / 3``, most of those in memory-bound matrix-vector products)."""
    inverse, info = scipy.linalg.lapack.dtrtri(r, lower=0)
    if info != 0:
        return float("inf")
    with np.errstate(all="ignore"):
        bound = _norm_bound(r) * _norm_bound(inverse)
    return bound if np.isfinite(bound) else float("inf")


def _norm_bound(x: FloatArray) -> float:
    """``min(||x||_F, sqrt(||x||_1 ||x||_inf)) >= ||x||_2``."""
    magnitude = np.abs(x)
    one, inf = magnitude.sum(axis=0).max(), magnitude.sum(axis=1).max()
    return float(min(np.linalg.norm(x), np.sqrt(one * inf)))


class DeferredSpectrumReport(IdentifiabilityReport):
    """An identifiable :class:`IdentifiabilityReport` whose singular values (and
    condition number) are computed from the triangular factor when first read.

    The estimators never read them; the SVD of a ``k x k`` factor costs more than
    the QR itself for thousands of parameters. Read, copied or pickled, the report
    is indistinguishable from one computed eagerly (pickling stores the plain
    report); it keeps the factor only until then.
    """

    #: The triangular factor until the singular values are computed, then they.
    _spectrum: FloatArray
    _computed: bool

    @classmethod
    def of(cls, r: FloatArray, names: tuple[str, ...], rtol: float) -> DeferredSpectrumReport:
        """The report of a full-rank design with triangular factor ``r``."""
        k = r.shape[0]
        report = cls.__new__(cls)
        fields = {
            "identifiable": True,
            "rank": k,
            "n_parameters": k,
            "parameter_names": names,
            "null_space": np.zeros((k, 0)),
            "rtol": rtol,
            "negligible": (),
            "_spectrum": r,
            "_computed": False,
        }
        for name, value in fields.items():
            object.__setattr__(report, name, value)  # frozen: the dataclass way
        return report

    @property
    def singular_values(self) -> FloatArray:
        """Singular values of the column-scaled design, largest first."""
        if not self._computed:  # the factor is no longer needed after this: it is let go
            object.__setattr__(self, "_spectrum", _singular_values(self._spectrum))
            object.__setattr__(self, "_computed", True)
        return self._spectrum

    @singular_values.setter
    def singular_values(self, value: FloatArray) -> None:
        # Only the dataclass __init__ (dataclasses.replace) sets it, via object.__setattr__.
        object.__setattr__(self, "_spectrum", value)
        object.__setattr__(self, "_computed", True)

    @property
    def condition_number(self) -> float:
        """Largest over smallest singular value."""
        sing = self.singular_values
        top = float(sing[0])
        return float(top / sing[-1])  # as the eager report computes it

    @condition_number.setter
    def condition_number(self, value: float) -> None:
        pass  # it follows from the singular values

    def __reduce__(self) -> tuple[type[IdentifiabilityReport], tuple[object, ...]]:
        """Pickled (and copied) as the plain report, singular values computed."""
        values = tuple(getattr(self, f.name) for f in dataclasses.fields(IdentifiabilityReport))
        return IdentifiabilityReport, values


def _singular_values(r: FloatArray) -> FloatArray:
    """Singular values of a triangular factor, largest first (values only: gesvd is the
    faster driver for them)."""
    return np.asarray(
        scipy.linalg.svd(r, compute_uv=False, check_finite=False, lapack_driver="gesvd")
    )


def _svd_rank_test(
    matrix: FloatArray,
    names: tuple[str, ...],
    rtol: float,
    norms: FloatArray,
    negligible: NDArray[np.bool_],
) -> IdentifiabilityReport:
    """The rank test by the SVD of the scaled design (its null space for the report)."""
    k = matrix.shape[1]
    kept = np.nonzero(~negligible)[0]
    scaled = matrix[:, kept] / norms[kept]
    if kept.size:
        # Thin SVD unless there are fewer rows than columns (then vt must be square).
        _, sing, vt = np.linalg.svd(scaled, full_matrices=scaled.shape[0] < kept.size)
    else:
        sing, vt = np.zeros(0), np.zeros((0, 0))
    sing_kept = np.zeros(kept.size)
    sing_kept[: sing.size] = sing
    top = float(sing_kept.max()) if kept.size else 0.0
    rank = int(np.count_nonzero(sing_kept > rtol * top)) if top > 0 else 0
    singular_values = np.zeros(k)
    singular_values[kept] = np.sort(sing_kept)[::-1]
    singular_values = np.sort(singular_values)[::-1]
    null = np.zeros((k, k - rank))
    null[kept, : kept.size - rank] = vt[rank:].T / norms[kept, None]
    null[np.nonzero(negligible)[0], kept.size - rank :] = np.eye(int(negligible.sum()))
    if null.size:
        null = _orthonormal(null)
    full = rank == k
    cond = float(top / sing_kept[-1]) if full and k else float("inf")
    return IdentifiabilityReport(
        identifiable=full,
        rank=rank,
        n_parameters=k,
        condition_number=cond if k else 1.0,
        singular_values=singular_values,
        parameter_names=names,
        null_space=null,
        rtol=rtol,
        negligible=tuple(names[i] for i in np.nonzero(negligible)[0]),
    )


def _orthonormal(directions: FloatArray) -> FloatArray:
    """Orthonormal basis of the span of the columns (distinct directions only)."""
    u, s, _ = np.linalg.svd(directions, full_matrices=False)
    keep = s > 1e-12 * max(float(s.max()), 1e-300)
    return np.asarray(u[:, keep])


@dataclass(frozen=True)
class Hint:
    """A change of structure that was checked to make the problem identifiable.

    Attributes
    ----------
    kind : str
        ``"more_lags"``, ``"diagonal"``, ``"drop_inputs"``, ``"fix"``, ``"known"``
        (a whole matrix known) or ``"custom"`` (an adapter's own wording in ``text``).
    symbol : str
        ``"Q"``, ``"R"`` or ``"QR"`` (both diagonal); empty for lags.
    names : tuple of str
        The parameters to fix, or the noise inputs to drop (as ``"0"``, ``"1"``...).
    n_lags : int or None
        For ``"more_lags"``: the number of lags that works.
    text : str
        For ``"custom"``: the whole suggestion.
    """

    kind: str
    symbol: str = ""
    names: tuple[str, ...] = ()
    n_lags: int | None = None
    text: str = ""


@dataclass(frozen=True)
class Vocabulary:
    """How each kind of fix is spelled for one interface (Python API, filterpy, CLI...)."""

    more_lags: str = "more lags (n_lags={n_lags})"
    diagonal: str = "a diagonal {symbol} (NoiseStructure({symbol}='diagonal'))"
    diagonal_both: str = "diagonal Q and R (NoiseStructure(Q='diagonal', R='diagonal'))"
    drop_inputs: str = (
        "a noise input matrix G with one column fewer ({names}; Q then covers the other "
        "noise inputs)"
    )
    fix: str = (
        "{names} fixed at {values} (NoiseStructure({symbol}=<matrix with those numbers and "
        "NaN marking the free entries>))"
    )
    known: str = "{symbol} known (NoiseStructure({symbol}=<the known matrix>))"
    drop_item: str = "without column {i}"
    #: Where an interface takes what it hands the estimator itself (option -> its spelling).
    sources: tuple[tuple[str, str], ...] = ()

    def render(self, hint: Hint) -> str:
        """The text of one hint."""
        names = ", ".join(hint.names)
        values = "a known value" if len(hint.names) == 1 else "known values"
        if hint.kind == "custom":
            return hint.text
        if hint.kind == "more_lags":
            return self.more_lags.format(n_lags=hint.n_lags)
        if hint.kind == "diagonal":
            if hint.symbol == "QR":
                return self.diagonal_both
            return self.diagonal.format(symbol=hint.symbol, lower=hint.symbol.lower())
        if hint.kind == "drop_inputs":
            dropped = " or ".join(self.drop_item.format(i=i) for i in hint.names)
            return self.drop_inputs.format(names=dropped)
        if hint.kind == "known":
            return self.known.format(symbol=hint.symbol)
        symbol = hint.symbol if len(hint.symbol) == 1 else "Q=..., R"
        return self.fix.format(names=names, values=values, symbol=symbol)


#: A candidate fix: the hint, the model and structure it implies, and the lags to use.
Candidate = tuple[Hint, LinearModel, ResolvedStructure, int]


def _without(structure: CovarianceStructure, drop: Sequence[int]) -> CovarianceStructure:
    """The same parametrisation with some parameters fixed (their basis removed)."""
    keep = [i for i in range(structure.n_parameters) if i not in set(drop)]
    kind = "known entries" if structure.kind in ("full", "diagonal") else structure.kind
    return CovarianceStructure(
        np.asarray(structure.basis[keep]),
        structure.offset,
        tuple(structure.names[i] for i in keep),
        kind,
    )


def _restricted_to_inputs(structure: CovarianceStructure, keep: list[int]) -> CovarianceStructure:
    """A full or diagonal structure of Q on a subset of the noise inputs."""
    if structure.kind == "full":
        return CovarianceStructure.full(len(keep), "Q")
    return CovarianceStructure.diagonal(len(keep), "Q")


def candidate_fixes(
    model: LinearModel,
    structure: ResolvedStructure,
    report: IdentifiabilityReport | None,
    n_lags: int,
    *,
    more_lags: int | None,
) -> list[Candidate]:
    """Structures derived from the null space of an unidentifiable design, to be checked.

    In order of preference: more lags (nothing is given up), diagonal
    covariances, fewer noise inputs (a thinner ``G``), known ``R``, and fixing
    the parameters that carry the invisible directions (chosen by a pivoted QR
    of the null-space basis, so that fixing them removes every direction).
    """
    out: list[Candidate] = []
    if more_lags is not None and more_lags > n_lags:
        out.append((Hint("more_lags", n_lags=more_lags), model, structure, more_lags))
    out += _diagonal_candidates(model, structure, n_lags)
    out += _thinner_g_candidates(model, structure, n_lags)
    Qs, Rs = structure.Q, structure.R
    if Rs.n_parameters and Qs.n_parameters:
        known_r = ResolvedStructure(Qs, _without(Rs, range(Rs.n_parameters)))
        out.append((Hint("known", "R"), model, known_r, n_lags))
    if report is not None and report.null_space.size:
        out += _fix_candidates(model, structure, report.null_space, n_lags)
    return out


def _diagonal_candidates(
    model: LinearModel, structure: ResolvedStructure, n_lags: int
) -> list[Candidate]:
    """A diagonal Q, a diagonal R, and both, where the matrix is full now."""
    Qs, Rs = structure.Q, structure.R
    full_q = Qs.kind == "full" and Qs.size > 1
    full_r = Rs.kind == "full" and Rs.size > 1
    out: list[Candidate] = []
    if full_q:
        diagonal_q = ResolvedStructure(CovarianceStructure.diagonal(Qs.size, "Q"), Rs)
        out.append((Hint("diagonal", "Q"), model, diagonal_q, n_lags))
    if full_r:
        diagonal_r = ResolvedStructure(Qs, CovarianceStructure.diagonal(Rs.size, "R"))
        out.append((Hint("diagonal", "R"), model, diagonal_r, n_lags))
    if full_q and full_r:
        both = ResolvedStructure(
            CovarianceStructure.diagonal(Qs.size, "Q"), CovarianceStructure.diagonal(Rs.size, "R")
        )
        out.append((Hint("diagonal", "QR"), model, both, n_lags))
    return out


def _thinner_g_candidates(
    model: LinearModel, structure: ResolvedStructure, n_lags: int
) -> list[Candidate]:
    """The same model without one noise input (one column of G fewer)."""
    Qs, Rs = structure.Q, structure.R
    if Qs.kind not in ("full", "diagonal") or Qs.size < 2 or model.is_time_varying:
        return []
    m = Qs.size - 1
    count = (m * (m + 1) // 2 if Qs.kind == "full" else m) + Rs.n_parameters
    if count > counting_bound(model.n_states, model.n_outputs):
        return []  # still too many for any design: not built (full Q is O(m^4) to build)
    out: list[Candidate] = []
    for dropped in range(Qs.size):
        keep = [i for i in range(Qs.size) if i != dropped]
        thinner = LinearModel(model.F, model.H, G=model.G[:, keep], B=model.B, D=model.D)
        restricted = ResolvedStructure(_restricted_to_inputs(Qs, keep), Rs)
        out.append((Hint("drop_inputs", "Q", (str(dropped),)), thinner, restricted, n_lags))
    return out


def _fix_candidates(
    model: LinearModel, structure: ResolvedStructure, null: FloatArray, n_lags: int
) -> list[Candidate]:
    """Fix as many parameters as there are invisible directions, chosen so that none is left."""
    d = null.shape[1]
    k_q = structure.Q.n_parameters
    choices = []
    _, _, pivots = scipy.linalg.qr(null.T, pivoting=True, mode="economic")
    choices.append(sorted(int(i) for i in pivots[:d]))
    r_rows = np.arange(k_q, structure.n_parameters)
    if r_rows.size >= d:  # the same, among the R parameters only (a sensor datasheet)
        _, _, pr = scipy.linalg.qr(null[r_rows].T, pivoting=True, mode="economic")
        chosen = sorted(int(r_rows[i]) for i in pr[:d])
        if chosen not in choices:
            choices.append(chosen)
    out: list[Candidate] = []
    for chosen in choices:
        q_drop = [i for i in chosen if i < k_q]
        r_drop = [i - k_q for i in chosen if i >= k_q]
        if not q_drop and len(r_drop) == structure.R.n_parameters:
            continue  # the same as "R known", already a candidate
        fixed = ResolvedStructure(_without(structure.Q, q_drop), _without(structure.R, r_drop))
        names = tuple(structure.names[i] for i in chosen)
        symbol = "".join(sorted({n[0] for n in names}))
        out.append((Hint("fix", symbol, names), model, fixed, n_lags))
    return out


def verified(
    candidates: list[Candidate], is_identifiable: Callable[[Candidate], bool], bound: int
) -> list[Hint]:
    """The hints of the candidates that pass the rank test (and the counting bound)."""
    hints: list[Hint] = []
    for candidate in candidates:
        hint, _, structure, _ = candidate
        k = structure.n_parameters
        if k == 0 or k > bound or k > MAX_CANDIDATE_PARAMETERS or not is_identifiable(candidate):
            continue
        if hint.kind == "drop_inputs" and hints and hints[-1].kind == "drop_inputs":
            # the thinner-G candidates come one after the other: one hint lists them all
            hints[-1] = Hint("drop_inputs", "Q", hints[-1].names + hint.names)
        elif len(hints) < MAX_HINTS:
            hints.append(hint)
    return hints


def describe_unidentifiable(
    report: IdentifiabilityReport | None,
    k: int,
    hints: Sequence[Hint],
    vocabulary: Vocabulary,
    *,
    bound: int,
) -> str:
    """The message of an :class:`~filterpy_noisecov.IdentifiabilityError`.

    ``report`` is None when only the counting bound was checked.
    """
    if report is None:
        parts = [f"Q and R are not identifiable with this structure of {k} parameters."]
    else:
        parts = [
            f"Q and R are not identifiable with this structure: the design matrix has rank "
            f"{report.rank} for {k} parameters."
        ]
    if report is None:
        pass
    elif report.negligible:
        listed = ", ".join(report.negligible)
        parts.append(
            f"{listed} {'has' if len(report.negligible) == 1 else 'have'} no effect on the "
            "measurements (design column at round-off level)."
        )
    directions = [] if report is None else report.describe_null_space()
    if directions:
        shown = "; ".join(directions[:MAX_DIRECTIONS_SHOWN])
        more = len(directions) - MAX_DIRECTIONS_SHOWN
        parts.append(
            f"The autocovariances do not change along {shown}"
            + (f" (and {more} more direction(s))." if more > 0 else ".")
        )
    if k > bound:
        parts.append(
            f"At most n*p + p(p+1)/2 = {bound} parameters are identifiable from z alone; "
            f"this structure has {k}."
        )
    if hints:
        parts.append(
            "Fix (each checked to be identifiable): "
            + "; or ".join(vocabulary.render(h) for h in hints)
            + "."
        )
    else:
        parts.append(
            "None of the simpler structures tried (diagonal Q or R, fewer noise inputs, known "
            "R, fixed entries, more lags) is identifiable: the model itself (F, H, G) cannot "
            "separate these noise sources; describe the noise with fewer, better-placed inputs G."
        )
    return " ".join(parts)
