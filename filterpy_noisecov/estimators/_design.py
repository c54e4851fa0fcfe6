"""The correlation method's design matrix ``vec C = A theta + offset`` and its rank test.

Shared by the estimators: identifiability is a property of the model, so 3-OM
checks it with the same design as CM.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .._arguments import check_filter_gain, closed_loop_matrix
from .._autocovariance import AutocovarianceMap
from .._gain import burn_in_for
from .._identifiability import (
    Candidate,
    ScaledQR,
    Vocabulary,
    candidate_fixes,
    counting_bound,
    describe_unidentifiable,
    factored_rank_test,
    rank_test,
    verified,
)
from .._linalg import FloatArray
from .._model import LinearModel, NoiseStructure, ResolvedStructure, resolve_noise_structure
from .._result import IdentifiabilityReport
from ..exceptions import (
    IdentifiabilityError,
    ModelError,
)

__all__ = [
    "API_VOCABULARY",
    "DEFAULT_RANK_RTOL",
    "CMDesign",
    "check_rank_rtol",
    "cm_design",
    "default_burn_in",
    "default_n_lags",
    "identifiability_report",
    "identifiable_design",
    "lag_zero_block",
    "observability_index",
    "unidentifiable_error",
]

#: Singular values below this fraction of the largest (column-scaled design) count as zero.
DEFAULT_RANK_RTOL = 1e-9


def observability_index(model: LinearModel) -> int | None:
    """Smallest ``nu`` with ``rank [H; H F; ...; H F^(nu-1)] = n`` (``None`` if unobservable)."""
    n, p = model.n_states, model.n_outputs
    blocks = [model.H]
    for _ in range(n - 1):
        blocks.append(blocks[-1] @ model.F)
    stacked = np.vstack(blocks)

    def full_rank(nu: int) -> bool:
        return bool(np.linalg.matrix_rank(stacked[: nu * p]) == n)

    if not full_rank(n):
        return None
    # The rank grows with nu, and nu p < n rows cannot have rank n: gallop up from there
    # (small stacks first), then bisect; O(log nu) rank tests, none of a needlessly tall stack.
    low, high = max(0, -(-n // max(p, 1)) - 1), n
    step = 1
    while low + step < high and not full_rank(low + step):
        low, step = low + step, 2 * step
    high = min(high, low + step)
    while high - low > 1:
        mid = (low + high) // 2
        low, high = (low, mid) if full_rank(mid) else (mid, high)
    return high


def default_n_lags(model: LinearModel) -> int:
    """Default number of autocovariance lags for the correlation method.

    ``nu + 1`` with ``nu`` the observability index of ``(F, H)``, at least 2.
    Lags ``1 .. nu`` determine ``Fbar P H^T - K_p R`` and lag 0 the rest, so by
    Cayley-Hamilton no further lag adds identifiable information in the
    population; unweighted least squares gets noisier with many lags, so the
    default stays at this minimum. Unobservable models get ``n + 1``.

    Parameters
    ----------
    model : LinearModel

    Returns
    -------
    int

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, default_n_lags
    >>> default_n_lags(LinearModel([[0.9]], [[1.0]]))
    2
    >>> default_n_lags(LinearModel([[1.0, 1.0], [0.0, 1.0]], [[1.0, 0.0]]))  # nu = 2
    3
    """
    model.require_time_invariant("default_n_lags")
    nu = observability_index(model)
    return max(2, (model.n_states if nu is None else nu) + 1)


def default_burn_in(model: LinearModel, filter_gain: ArrayLike, n_samples: int) -> int:
    """Default number of innovations dropped at the start of each log.

    The smallest ``b`` with ``||Fbar^b||_2 <= 0.01`` (``Fbar = F - F L H``),
    capped at 10 % of the log. After ``b`` steps the start-up transient of the
    prediction-error covariance, ``Fbar^b (P0 - P) Fbar^bT``, is below 1e-4 of
    its initial size, and an initial-state error below 1 % of its size.

    Parameters
    ----------
    model : LinearModel
    filter_gain : (n, p) array_like
        Filter-form gain of the innovation filter.
    n_samples : int
        Samples per log.

    Returns
    -------
    int

    Examples
    --------
    >>> from filterpy_noisecov import LinearModel, default_burn_in
    >>> default_burn_in(LinearModel([[0.9]], [[1.0]]), [[0.2]], 401)  # 0.72^15 < 0.01
    15
    """
    L = check_filter_gain(model, filter_gain)
    return burn_in_for(closed_loop_matrix(model, L), int(n_samples))


@dataclass(frozen=True, eq=False)
class CMDesign:
    """Linear model ``vec C = A theta + offset`` of the autocovariances for one gain.

    Rows are the ``n_lags * p * p`` entries of ``C[0..n_lags-1]`` in C order
    (every entry of every lag, as in the reference ALS implementation).
    """

    matrix: FloatArray
    offset: FloatArray
    structure: ResolvedStructure
    filter_gain: FloatArray
    n_lags: int
    identifiability: IdentifiabilityReport
    model: LinearModel
    #: QR of the column-scaled matrix from the rank test (None when it was not full rank),
    #: of its rows with lag 0's duplicates merged (``factor.solve`` takes full-layout rows).
    factor: ScaledQR | None = None


def identifiability_report(
    matrix: FloatArray,
    names: tuple[str, ...],
    rtol: float = DEFAULT_RANK_RTOL,
    column_bounds: FloatArray | None = None,
) -> IdentifiabilityReport:
    """Rank test of a design matrix (see :func:`filterpy_noisecov._identifiability.rank_test`)."""
    return rank_test(matrix, names, rtol, column_bounds)


def lag_zero_block(n_outputs: int) -> int:
    """The ``symmetric_block`` of a CM design for :func:`factored_rank_test`.

    Its first ``p * p`` rows, lag 0, are a symmetric matrix, so rows ``(i, j)`` and
    ``(j, i)`` are equal and the QR factors them merged (``p (p - 1) / 2`` rows
    fewer, the same least squares); with one output there is nothing to merge.
    """
    return n_outputs if n_outputs >= 2 else 0


def cm_design(
    model: LinearModel,
    filter_gain: FloatArray,
    n_lags: int,
    structure: ResolvedStructure,
    *,
    rank_rtol: float = DEFAULT_RANK_RTOL,
) -> CMDesign:
    """Build the design matrix by Stein solves (one Schur form) and test its rank.

    The columns are computed straight into one ``(k, rows)`` array (the design
    is its transpose, no copy), and the QR the rank test factors is kept for
    the least squares (with lag 0's duplicate rows merged, :func:`lag_zero_block`).
    """
    mapping = AutocovarianceMap(model, filter_gain, n_lags)
    columns, column_bounds = mapping.stacked(structure.Q.basis, structure.R.basis)
    offsets, _ = mapping.stacked(structure.Q.offset[None], structure.R.offset[None])
    matrix = columns.T
    p = model.n_outputs
    offset = (offsets[0] + offsets[1]).reshape(n_lags, p, p)
    report, factor = factored_rank_test(
        matrix, structure.names, rank_rtol, column_bounds, symmetric_block=lag_zero_block(p)
    )
    return CMDesign(matrix, offset, structure, filter_gain, n_lags, report, model, factor)


#: How the fixes of an unidentifiable structure are spelled for Python callers.
API_VOCABULARY = Vocabulary()


def unidentifiable_error(
    model: LinearModel,
    filter_gain: FloatArray,
    n_lags: int,
    structure: ResolvedStructure,
    report: IdentifiabilityReport | None,
    rank_rtol: float,
    vocabulary: Vocabulary = API_VOCABULARY,
) -> IdentifiabilityError:
    """The error for an unidentifiable structure, with fixes that were checked to work.

    ``report`` is None when the counting bound already rules the structure out
    (its design is then never built). Identifiability does not depend on the
    (stabilising) gain, so every candidate is checked with the same one.
    """
    full_lags = model.n_states + 1
    candidates = candidate_fixes(
        model, structure, report, n_lags, more_lags=full_lags if n_lags < full_lags else None
    )
    bound = counting_bound(model.n_states, model.n_outputs)

    def works(candidate: Candidate) -> bool:
        _, cand_model, cand_structure, lags = candidate
        design = cm_design(cand_model, filter_gain, lags, cand_structure, rank_rtol=rank_rtol)
        return design.identifiability.identifiable

    hints = tuple(verified(candidates, works, bound))
    message = describe_unidentifiable(
        report, structure.n_parameters, hints, vocabulary, bound=bound
    )
    context = {
        "model": model,
        "filter_gain": filter_gain,
        "n_lags": n_lags,
        "structure": structure,
        "rank_rtol": rank_rtol,
    }
    return IdentifiabilityError(message, report=report, hints=hints, context=context)


def check_rank_rtol(rank_rtol: object) -> float:
    if isinstance(rank_rtol, bool) or not isinstance(rank_rtol, (int, float, np.floating)):
        raise ModelError(f"rank_rtol must be a number in (0, 1), got {rank_rtol!r}.")
    value = float(rank_rtol)
    if not 0.0 < value < 1.0:
        raise ModelError(f"rank_rtol must be in (0, 1), got {rank_rtol!r}.")
    return value


def identifiable_design(
    model: LinearModel,
    filter_gain: FloatArray,
    n_lags: int,
    structure: NoiseStructure | ResolvedStructure | None,
    rank_rtol: float,
) -> CMDesign:
    resolved = (  # a resolved one as it is: resolving again would hold its basis twice
        structure
        if isinstance(structure, ResolvedStructure)
        else resolve_noise_structure(structure, model.n_noise, model.n_outputs)
    )
    resolved.require_free_parameters()
    rtol = check_rank_rtol(rank_rtol)
    bound = counting_bound(model.n_states, model.n_outputs)
    if resolved.n_parameters > bound:
        # No design can have full rank: say so before building it (it may be huge).
        raise unidentifiable_error(model, filter_gain, n_lags, resolved, None, rtol)
    design = cm_design(model, filter_gain, n_lags, resolved, rank_rtol=rtol)
    if not design.identifiability.identifiable:
        raise unidentifiable_error(
            model, filter_gain, n_lags, resolved, design.identifiability, rtol
        )
    return design
