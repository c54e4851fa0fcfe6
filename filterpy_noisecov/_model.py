"""The linear model and the parametrisation (structure) of its noise covariances."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any, Literal, Union

import numpy as np
from numpy.typing import ArrayLike

from ._linalg import FloatArray, symmetric_basis
from ._validation import as_float_array, as_matrix, readonly, short_repr
from .exceptions import DataError, DimensionError, ModelError

__all__ = [
    "MAX_BASIS_BYTES",
    "MAX_MODEL_ENTRY",
    "CovarianceStructure",
    "LinearModel",
    "NoiseStructure",
    "ResolvedStructure",
    "StructureSpec",
    "check_model",
    "resolve_noise_structure",
    "resolve_structure",
]


#: The largest basis of a full structure built: beyond, the CM design cannot fit in memory.
MAX_BASIS_BYTES = 2**29


@dataclass(frozen=True, eq=False, init=False)
class LinearModel:
    r"""Immutable discrete-time linear state-space model.

    .. math::

        x_{k+1} = F x_k + B u_k + G w_k, \qquad w_k \sim (0, Q) \\
        z_k = H x_k + D u_k + v_k, \qquad v_k \sim (0, R)

    All arrays are copied and frozen (read-only), so a model can be shared
    freely and the caller's arrays are never touched.

    Parameters
    ----------
    F : (n, n) array_like
        State transition matrix.
    H : (p, n) array_like
        Measurement matrix.
    G : (n, g) array_like, optional
        Noise input matrix; ``Q`` is the covariance of ``w`` in these
        coordinates. Defaults to the identity (``g = n``). A thin ``G`` is how
        a model says "Q has few free parameters".
    B : (n, m) array_like, optional
        Known-input matrix of the state equation.
    D : (p, m) array_like, optional
        Known-input feedthrough. If only one of ``B``/``D`` is given the other
        is zero.
    dt : float, optional
        Sampling period. ``None`` (or ``True``) means discrete time with an
        unspecified period; ``0`` means continuous time, which the estimators
        refuse (discretise the model first).

    Notes
    -----
    Any matrix may carry a leading time axis, ``F`` of shape ``(N, n, n)``
    and so on (the same ``N`` for all), making the model time-varying:
    ``x[k+1] = F_k x[k] + B_k u[k] + G_k w[k]``, ``z[k] = H_k x[k] + D_k u[k] + v[k]``.
    Maximum likelihood, the 3-OM estimator and :func:`simulate` accept such
    models (the correlation method does not); see also :meth:`from_callables`.

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import LinearModel
    >>> model = LinearModel([[0.9]], [[1.0]])
    >>> model.n_states, model.n_outputs, model.n_noise
    (1, 1, 1)
    >>> LinearModel(np.eye(2), [[1.0, 0.0, 0.0]])
    Traceback (most recent call last):
    ...
    filterpy_noisecov.exceptions.DimensionError: H has shape (1, 3) but should be (any, 2).
    """

    F: FloatArray
    H: FloatArray
    G: FloatArray
    B: FloatArray
    D: FloatArray
    dt: float | None
    n_steps: int | None

    def __init__(
        self,
        F: ArrayLike,
        H: ArrayLike,
        *,
        G: ArrayLike | None = None,
        B: ArrayLike | None = None,
        D: ArrayLike | None = None,
        dt: float | bool | None = None,
    ) -> None:
        F_arr = _system_matrix(F, "F", (None, None))
        n = F_arr.shape[-1]
        if F_arr.shape[-2] != n:
            raise DimensionError(f"F has shape {F_arr.shape} but should be square (n, n).")
        if n == 0:
            raise DimensionError("F is 0 x 0: the model needs at least one state.")
        H_arr = _system_matrix(H, "H", (None, n))
        p = H_arr.shape[-2]
        if p == 0:
            raise DimensionError(f"H has shape {H_arr.shape}: the model needs at least one output.")
        G_arr = np.eye(n) if G is None else _system_matrix(G, "G", (n, None))
        if B is None:
            D_arr = np.zeros((p, 0)) if D is None else _system_matrix(D, "D", (p, None))
            B_arr = np.zeros((n, D_arr.shape[-1]))
        else:
            B_arr = _system_matrix(B, "B", (n, None))
            m = B_arr.shape[-1]
            D_arr = np.zeros((p, m)) if D is None else _system_matrix(D, "D", (p, m))
        steps = {
            name: a.shape[0]
            for name, a in zip("FHGBD", (F_arr, H_arr, G_arr, B_arr, D_arr), strict=True)
            if a.ndim == 3
        }
        if len(set(steps.values())) > 1:
            listed = ", ".join(f"{k} has {v}" for k, v in steps.items())
            raise DimensionError(
                f"time-varying matrices disagree on the number of time steps ({listed}); "
                "give every time-varying matrix the same leading axis (n_samples, ...)."
            )
        for name, array in zip("FHGBD", (F_arr, H_arr, G_arr, B_arr, D_arr), strict=True):
            object.__setattr__(self, name, _owned_readonly(array))
        object.__setattr__(self, "dt", _check_dt(dt))
        object.__setattr__(self, "n_steps", next(iter(steps.values()), None))

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickled and deep-copied models keep read-only arrays (pickle makes them writeable)."""
        for name, value in state.items():
            if isinstance(value, np.ndarray):
                value = _owned_readonly(value)
            object.__setattr__(self, name, value)

    @classmethod
    def from_callables(
        cls,
        F: Callable[[int], ArrayLike] | ArrayLike,
        H: Callable[[int], ArrayLike] | ArrayLike,
        n_samples: int,
        *,
        G: Callable[[int], ArrayLike] | ArrayLike | None = None,
        B: Callable[[int], ArrayLike] | ArrayLike | None = None,
        D: Callable[[int], ArrayLike] | ArrayLike | None = None,
        dt: float | bool | None = None,
    ) -> LinearModel:
        """Time-varying model from per-step callables ``k -> matrix`` (``k = 0 .. N-1``).

        Arguments that are not callable are used as they are (constant or
        already stacked).

        Parameters
        ----------
        F, H, G, B, D : callable or array_like
            ``F(k)`` returns ``F_k``, and so on.
        n_samples : int
            Number of time steps ``N`` to evaluate.
        dt : float, optional
            As in :class:`LinearModel`.

        Examples
        --------
        >>> import numpy as np
        >>> from filterpy_noisecov import LinearModel
        >>> model = LinearModel.from_callables(
        ...     lambda k: [[0.9]], lambda k: [[1.0 + 0.5 * np.sin(0.1 * k)]], 50)
        >>> model.is_time_varying, model.H.shape
        (True, (50, 1, 1))
        """

        def stack(value: Callable[[int], ArrayLike] | ArrayLike | None) -> ArrayLike | None:
            if callable(value):
                return np.stack([np.asarray(value(k), dtype=np.float64) for k in range(n_samples)])
            return value

        return cls(stack(F), stack(H), G=stack(G), B=stack(B), D=stack(D), dt=dt)  # type: ignore[arg-type]

    @property
    def is_time_varying(self) -> bool:
        """True when some matrix carries a leading time axis."""
        return self.n_steps is not None

    def require_time_invariant(self, purpose: str) -> None:
        """Raise :class:`ModelError` if the model is time-varying."""
        if self.is_time_varying:
            raise ModelError(
                f"{purpose} needs a time-invariant model, but this one is time-varying "
                f"({self.n_steps} steps); use method='threeom', which handles F_k, H_k, G_k."
            )

    def at(self, k: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(F_k, H_k, G_k, B_k, D_k)`` at step ``k`` (constant matrices are returned as is)."""
        return tuple(  # type: ignore[return-value]
            a[k] if a.ndim == 3 else a for a in (self.F, self.H, self.G, self.B, self.D)
        )

    @property
    def n_states(self) -> int:
        """Number of states ``n``."""
        return int(self.F.shape[-1])

    @property
    def n_outputs(self) -> int:
        """Number of measured outputs ``p``."""
        return int(self.H.shape[-2])

    @property
    def n_noise(self) -> int:
        """Number of process-noise inputs ``g`` (columns of ``G``)."""
        return int(self.G.shape[-1])

    @property
    def n_inputs(self) -> int:
        """Number of known inputs ``m`` (columns of ``B`` and ``D``)."""
        return int(self.B.shape[-1])

    @property
    def is_continuous(self) -> bool:
        """True when ``dt == 0`` (continuous time)."""
        return self.dt == 0.0

    def require_noise_inputs(self, purpose: str) -> None:
        """Raise :class:`ModelError` if ``G`` has no columns (there is no Q to estimate)."""
        if self.n_noise == 0:
            raise ModelError(
                f"{purpose} needs at least one process-noise input, but G has 0 columns; a model "
                "without process noise has Q = 0: give G a column and fix Q at zero "
                "(NoiseStructure(Q=[[0.0]])) to estimate R alone."
            )

    def require_discrete(self, purpose: str) -> None:
        """Raise :class:`ModelError` if the model is continuous-time."""
        if self.is_continuous:
            raise ModelError(
                f"model.dt = 0 (continuous time) but {purpose} needs a discrete-time model; "
                "discretise F, G and Q first (e.g. Van Loan's method) and pass dt > 0 or None."
            )

    def __repr__(self) -> str:
        steps = f", n_steps={self.n_steps}" if self.is_time_varying else ""
        return (
            f"LinearModel(n_states={self.n_states}, n_outputs={self.n_outputs}, "
            f"n_noise={self.n_noise}, n_inputs={self.n_inputs}, dt={self.dt}{steps})"
        )


#: Model matrices with entries beyond this are refused: their products leave float64.
MAX_MODEL_ENTRY = 1e100


def _owned_readonly(array: FloatArray) -> FloatArray:
    """``array`` read-only and owning its memory (a view's writeable base, such as the 0-d
    array a scalar is read into, could otherwise still change it)."""
    return readonly(array if array.base is None else array.copy())


def _system_matrix(value: ArrayLike, name: str, shape: tuple[int | None, int | None]) -> FloatArray:
    """A constant ``(rows, cols)`` matrix or a time-varying ``(n_steps, rows, cols)`` stack."""
    arr = as_float_array(value, name)
    if arr.ndim != 3:
        return _in_range(as_matrix(arr, name, shape, allow_scalar=True), name)
    want = ", ".join("any" if s is None else str(s) for s in shape)
    if (
        any(w is not None and arr.shape[1 + i] != w for i, w in enumerate(shape))
        or not arr.shape[0]
    ):
        raise DimensionError(
            f"{name} has shape {arr.shape} but should be ({want}) or, time-varying, "
            f"(n_steps, {want})."
        )
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{name} contains NaN or infinite values; all entries must be finite.")
    return _in_range(arr, name)


def _in_range(arr: FloatArray, name: str) -> FloatArray:
    """Refuse entries so large that Q, R or the state would leave float64."""
    big = float(np.abs(arr).max(initial=0.0))
    if big > MAX_MODEL_ENTRY:
        raise ModelError(
            f"{name} has an entry of size {big:.3g}, above {MAX_MODEL_ENTRY:.0e}: covariances in "
            "these units leave the range of float64; rescale the model (e.g. change the units "
            "of the states or outputs) so that its entries are moderate."
        )
    return arr


def _check_dt(dt: float | bool | None) -> float | None:
    if dt is None or dt is True:
        return None
    if dt is False:
        return 0.0
    try:
        value = float(dt)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"dt must be None, True, 0 or a positive float, got {dt!r}.") from exc
    if not np.isfinite(value) or value < 0:
        raise ModelError(f"dt must be None, True, 0 or a positive float, got {dt!r}.")
    return value


StructureSpec = Union[Literal["full", "diagonal"], ArrayLike, "CovarianceStructure"]


@dataclass(frozen=True, eq=False)
class CovarianceStructure:
    """Affine parametrisation ``M(theta) = offset + sum_i theta_i basis[i]``.

    Build one with :meth:`full`, :meth:`diagonal`, :meth:`known_entries` or
    :meth:`from_basis`; :func:`NoiseStructure` does it from short specs.

    Attributes
    ----------
    basis : (k, m, m) array
        Symmetric, linearly independent basis matrices.
    offset : (m, m) array
        Known part of the matrix (zero unless entries are fixed).
    names : tuple of str
        One readable name per free parameter, e.g. ``"Q[1,0]"``.
    kind : str
        ``"full"``, ``"diagonal"``, ``"known entries"`` or ``"basis"``.
    """

    basis: FloatArray
    offset: FloatArray
    names: tuple[str, ...]
    kind: str

    @property
    def size(self) -> int:
        """Side ``m`` of the matrix."""
        return int(self.offset.shape[0])

    @property
    def n_parameters(self) -> int:
        """Number of free parameters ``k``."""
        return int(self.basis.shape[0])

    def matrix(self, theta: FloatArray) -> FloatArray:
        """Evaluate ``M(theta)`` for ``theta`` of shape ``(..., k)``."""
        theta = np.asarray(theta, dtype=np.float64)
        k, m = self.basis.shape[0], self.basis.shape[-1]
        # np.tensordot's own reshape-and-dot, without its per-call bookkeeping (hot path)
        lead = theta.shape[:-1]
        flat = np.dot(theta.reshape(math.prod(lead), k), self.basis.reshape(k, m * m))
        return np.asarray(self.offset + flat.reshape(*lead, m, m))

    def parameters(self, matrix: FloatArray) -> FloatArray:
        """Least-squares ``theta`` with ``M(theta)`` closest to ``matrix`` (``(..., m, m)``)."""
        if self.n_parameters == 0:
            return np.zeros((*np.shape(matrix)[:-2], 0))
        flat = self.basis.reshape(self.n_parameters, -1)
        target = (np.asarray(matrix) - self.offset).reshape(*np.shape(matrix)[:-2], -1)
        solution = np.linalg.lstsq(
            flat.T, np.moveaxis(target, -1, 0).reshape(flat.shape[1], -1), rcond=None
        )[0]
        return np.asarray(
            np.moveaxis(solution.reshape(self.n_parameters, *np.shape(matrix)[:-2]), 0, -1)
        )

    @cached_property  # the basis is read-only: computed once per structure
    def off_diagonal_entries(self) -> tuple[tuple[int, int, int], ...]:
        """``(index, i, j)`` of each parameter that is one off-diagonal entry ``(i, j)``,
        ``i < j`` (none for kind ``"basis"``: its coefficients are not entries)."""
        if self.kind == "basis":
            return ()
        entries = []
        for index, basis in enumerate(self.basis):
            nonzero = np.argwhere(basis)
            if len(nonzero) == 2:
                entries.append((index, int(nonzero[0][0]), int(nonzero[0][1])))
        return tuple(entries)

    @property
    def psd_projection_keeps_structure(self) -> bool:
        """True when projecting ``M(theta)`` onto the PSD cone stays inside the structure."""
        return self.kind in ("full", "diagonal")

    @classmethod
    def full(cls, size: int, symbol: str) -> CovarianceStructure:
        """Every entry of the symmetric matrix is free (``m(m+1)/2`` parameters)."""
        k = size * (size + 1) // 2
        if k * size * size * 8 > MAX_BASIS_BYTES:
            raise ModelError(
                f"a full {size} x {size} {symbol} has {k} parameters; its basis alone would take "
                f"{k * size * size * 8 / 2**30:.1f} GiB (limit {MAX_BASIS_BYTES / 2**30:.1f} "
                f"GiB), and its design far more: use a diagonal {symbol} "
                f"(NoiseStructure({symbol}='diagonal'); {symbol.lower()}_structure='diagonal' in "
                "the adapters) or a few basis matrices."
            )
        basis, pairs = symmetric_basis(size)
        names = tuple(f"{symbol}[{i},{j}]" for i, j in pairs)
        return cls(readonly(basis), readonly(np.zeros((size, size))), names, "full")

    @classmethod
    def diagonal(cls, size: int, symbol: str) -> CovarianceStructure:
        """Only the diagonal is free; off-diagonal entries are zero."""
        basis = np.zeros((size, size, size))
        basis[np.arange(size), np.arange(size), np.arange(size)] = 1.0
        names = tuple(f"{symbol}[{i},{i}]" for i in range(size))
        return cls(readonly(basis), readonly(np.zeros((size, size))), names, "diagonal")

    @classmethod
    def known_entries(cls, known: ArrayLike, symbol: str) -> CovarianceStructure:
        """Entries given as numbers are fixed, NaN entries are free.

        ``known`` must be symmetric, NaNs included.
        """
        arr = as_float_array(known, f"{symbol} structure")
        if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
            raise DimensionError(
                f"{symbol} structure has shape {arr.shape} but should be square (m, m) with NaN "
                "marking the free entries."
            )
        free = np.isnan(arr)
        if not np.array_equal(free, free.T) or not np.allclose(
            np.where(free, 0, arr), np.where(free, 0, arr).T
        ):
            raise DimensionError(
                f"{symbol} structure must be symmetric (NaN pattern included); "
                f"mirror each known entry of {symbol} across the diagonal."
            )
        fixed = arr[~free]
        if not np.all(np.isfinite(fixed)):
            raise DimensionError(
                f"{symbol} structure fixes an entry at {fixed[~np.isfinite(fixed)][0]}; known "
                "entries must be finite numbers (NaN marks the free ones)."
            )
        _check_feasible(arr, free, symbol)
        basis_all, pairs = symmetric_basis(arr.shape[0])
        keep = [k for k, (i, j) in enumerate(pairs) if free[i, j]]
        basis = basis_all[keep]
        names = tuple(f"{symbol}[{pairs[k][0]},{pairs[k][1]}]" for k in keep)
        offset = np.where(free, 0.0, arr)
        offset = 0.5 * (offset + offset.T)  # mirrored entries equal to allclose: make them exact
        # Nothing fixed, or only zero off-diagonals: the full or diagonal structure under
        # another name (its PSD projection stays inside, so the estimate is snapped exactly).
        kind = "known entries"
        if free.all():
            kind = "full"
        elif np.array_equal(free, np.eye(len(arr), dtype=bool)) and not np.any(offset):
            kind = "diagonal"
        return cls(readonly(basis), readonly(offset), names, kind)

    @classmethod
    def from_basis(
        cls,
        basis: ArrayLike,
        symbol: str,
        *,
        offset: ArrayLike | None = None,
    ) -> CovarianceStructure:
        """``M = offset + sum_i theta_i basis[i]`` with user-given symmetric basis matrices."""
        arr = as_float_array(basis, f"{symbol} basis")
        if arr.ndim != 3 or arr.shape[1] != arr.shape[2]:
            raise DimensionError(
                f"{symbol} basis has shape {arr.shape} but should be (k, m, m): a stack of "
                "k symmetric m x m matrices."
            )
        if not np.allclose(arr, np.swapaxes(arr, 1, 2)):
            raise DimensionError(f"every {symbol} basis matrix must be symmetric.")
        size = arr.shape[1]
        flat = arr.reshape(arr.shape[0], size * size)
        if arr.shape[0] and np.linalg.matrix_rank(flat) < arr.shape[0]:
            raise DimensionError(
                f"the {arr.shape[0]} {symbol} basis matrices are linearly dependent; "
                "remove the redundant ones."
            )
        off = (
            np.zeros((size, size))
            if offset is None
            else as_matrix(offset, f"{symbol} offset", (size, size))
        )
        names = tuple(f"{symbol}:basis[{i}]" for i in range(arr.shape[0]))
        return cls(readonly(arr), readonly(0.5 * (off + off.T)), names, "basis")


def _check_feasible(arr: FloatArray, free: np.ndarray, symbol: str) -> None:
    """Refuse known entries that no choice of the free ones can make a covariance.

    Checked: known variances are >= 0; a known zero variance has known zero
    covariances in its row; every 2 x 2 principal block that is fully known is
    PSD; a fully known matrix is PSD.
    """
    size = arr.shape[0]
    for i in range(size):
        if not free[i, i] and arr[i, i] < 0:
            raise DimensionError(
                f"{symbol} structure fixes the variance {symbol}[{i},{i}] at {arr[i, i]:g}: a "
                "variance cannot be negative, so no covariance has it; fix it at a value >= 0 "
                "or leave it free (NaN)."
            )
    for i in range(size):
        for j in range(i):
            if free[i, i] or free[j, j] or free[i, j]:
                continue
            if arr[i, j] ** 2 > arr[i, i] * arr[j, j] * (1 + 1e-12):
                raise DimensionError(
                    f"{symbol} structure fixes {symbol}[{i},{j}] = {arr[i, j]:g} with variances "
                    f"{arr[i, i]:g} and {arr[j, j]:g}: a correlation above 1, so no covariance has "
                    "these entries; fix consistent values or leave some free (NaN)."
                )
    if not np.any(free) and size and np.linalg.eigvalsh(arr)[0] < -1e-12 * np.abs(arr).max():
        raise DimensionError(
            f"{symbol} structure fixes every entry, but the matrix is not positive semidefinite; "
            "pass a covariance matrix."
        )


def resolve_structure(spec: StructureSpec, size: int, symbol: str) -> CovarianceStructure:
    """Turn a user spec ("full", "diagonal", NaN pattern, basis, object) into a structure."""
    if isinstance(spec, CovarianceStructure):
        if spec.size != size:
            raise DimensionError(
                f"{symbol} structure is for {spec.size} x {spec.size} matrices but "
                f"{symbol} is {size} x {size}."
            )
        return spec
    if isinstance(spec, str):
        if spec == "full":
            return CovarianceStructure.full(size, symbol)
        if spec == "diagonal":
            return CovarianceStructure.diagonal(size, symbol)
        raise ModelError(
            f"{symbol} structure {spec!r} is not known; use 'full', 'diagonal', a matrix with "
            "NaN marking free entries, or a (k, m, m) stack of basis matrices."
        )
    arr = as_float_array(spec, f"{symbol} structure")
    result = (
        CovarianceStructure.from_basis(arr, symbol)
        if arr.ndim == 3
        else CovarianceStructure.known_entries(arr, symbol)
    )
    if result.size != size:
        raise DimensionError(
            f"{symbol} structure is for {result.size} x {result.size} matrices but "
            f"{symbol} is {size} x {size}."
        )
    return result


@dataclass(frozen=True, eq=False)
class NoiseStructure:
    """Which elements of ``Q`` and ``R`` are estimated.

    Parameters
    ----------
    Q, R : spec
        ``"full"`` (default), ``"diagonal"``, a square matrix with NaN marking
        the free entries and numbers fixing the known ones, a ``(k, m, m)``
        stack of symmetric basis matrices, or a :class:`CovarianceStructure`.
        ``Q`` is in the noise coordinates of the model's ``G``.

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import NoiseStructure
    >>> s = NoiseStructure(Q="diagonal", R=np.array([[np.nan, 0.0], [0.0, np.nan]]))
    >>> s.resolve(n_noise=2, n_outputs=2).names
    ('Q[0,0]', 'Q[1,1]', 'R[0,0]', 'R[1,1]')
    """

    Q: StructureSpec = "full"
    R: StructureSpec = "full"

    def resolve(self, n_noise: int, n_outputs: int) -> ResolvedStructure:
        """Build the concrete parametrisation for a model's sizes."""
        return ResolvedStructure(
            resolve_structure(self.Q, n_noise, "Q"), resolve_structure(self.R, n_outputs, "R")
        )


def resolve_noise_structure(
    structure: NoiseStructure | None, n_noise: int, n_outputs: int
) -> ResolvedStructure:
    """The concrete parametrisation of an optional :class:`NoiseStructure` (default: full)."""
    if structure is None:
        structure = NoiseStructure()
    if not isinstance(structure, NoiseStructure):
        raise ModelError(
            f"structure must be a NoiseStructure, got {structure!r}; e.g. "
            "NoiseStructure(Q='diagonal') or NoiseStructure(Q='diagonal', R='diagonal')."
        )
    return structure.resolve(n_noise, n_outputs)


@dataclass(frozen=True, eq=False)
class ResolvedStructure:
    """Concrete parametrisation ``theta = [theta_Q; theta_R]`` of ``(Q, R)``."""

    Q: CovarianceStructure
    R: CovarianceStructure
    names: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "names", self.Q.names + self.R.names)

    @property
    def n_parameters(self) -> int:
        """Total number of free parameters."""
        return self.Q.n_parameters + self.R.n_parameters

    def require_free_parameters(self) -> None:
        """Refuse a structure that fixes every entry: there is nothing to estimate."""
        if self.n_parameters == 0:
            raise ModelError(
                "the structure has no free parameters: every entry of Q and R is fixed; mark "
                "the unknown entries NaN (e.g. NoiseStructure(R=[[np.nan]])) or use 'full'."
            )

    def split(self, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Evaluate ``(Q(theta), R(theta))`` for ``theta`` of shape ``(..., k)``."""
        k_q = self.Q.n_parameters
        return self.Q.matrix(theta[..., :k_q]), self.R.matrix(theta[..., k_q:])

    def scaled(self, factor: float) -> ResolvedStructure:
        """The same parametrisation for data in units scaled so covariances are ``factor`` times
        as large (the known offsets scale, the basis does not)."""
        if factor == 1.0:
            return self
        return ResolvedStructure(
            replace(self.Q, offset=readonly(self.Q.offset * factor)),
            replace(self.R, offset=readonly(self.R.offset * factor)),
        )


def check_model(model: object) -> None:
    """Refuse anything that is not a :class:`~filterpy_noisecov.LinearModel`."""
    if not isinstance(model, LinearModel):
        raise ModelError(
            f"model must be a LinearModel, got {type(model).__name__} ({short_repr(model)}); build "
            "one with LinearModel(F, H, G=..., B=..., D=...)."
        )
