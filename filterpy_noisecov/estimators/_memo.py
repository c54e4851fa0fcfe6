"""What the correlation method derives from a model and a gain alone, kept across calls.

Estimating many logs of one model with one gain (a fleet, a Monte Carlo study,
a monitoring loop) rebuilt the same design, rank test, innovation filter,
burn-in and Bartlett pieces on every call: for a scalar model that fixed cost
was several times the data pass itself. The pieces are pure functions of the model's
arrays, the gain and the options, so they are kept in small LRU caches keyed by
the *bytes* of those arrays (never by object identity: a different array with
equal values hits, any changed entry misses). Only successful builds are
kept, so errors and their messages are raised afresh every time; warnings are
never cached either, their callers still decide them per call.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import replace
from functools import cached_property
from typing import Generic, TypeVar

import numpy as np

from .._arguments import closed_loop_matrix
from .._filters import InnovationFilter, innovation_filter
from .._gain import burn_in_for, transient_left
from .._linalg import FloatArray, spectral_radius
from .._model import LinearModel, NoiseStructure, ResolvedStructure, resolve_noise_structure
from .._result import IdentifiabilityReport
from ._bartlett import BARTLETT_DECAY, BARTLETT_MAX_TAIL, BartlettBasis
from ._design import CMDesign, default_n_lags, identifiable_design

__all__ = [
    "MAX_CACHED_BYTES",
    "MAX_DEFAULT_SIZE",
    "MAX_ENTRIES",
    "MAX_ENTRIES_PER_GAIN",
    "MAX_KEY_BYTES",
    "GainFacts",
    "cached_design",
    "clear_caches",
    "default_lags",
    "gain_facts",
]

#: Entries per cache (least recently used dropped first).
MAX_ENTRIES = 32
#: Entries per gain of the pieces that also depend on the lags or the structure.
MAX_ENTRIES_PER_GAIN = 4
#: Models and structures whose arrays are larger than this are not cached at all (the
#: keys hold a copy of their bytes; the work of such problems dwarfs the call overhead).
MAX_KEY_BYTES = 2**17
#: The default (full) structure is kept for noise and output counts up to this.
MAX_DEFAULT_SIZE = 16
#: Designs, maps and matrices larger than this are rebuilt per call: their build cost
#: dwarfs the call overhead anyway, and holding them would keep large memory alive.
MAX_CACHED_BYTES = 2**18

_K = TypeVar("_K", bound=Hashable)
_V = TypeVar("_V")


class _LRU(Generic[_K, _V]):
    """A bounded, thread-safe least-recently-used mapping filled on demand."""

    def __init__(self, size: int) -> None:
        self._size = size
        self._items: OrderedDict[_K, _V] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: _K, make: Callable[[], _V]) -> _V:
        """The value for ``key``, made (outside the lock: it may be slow) when missing."""
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        value = make()  # an exception leaves the cache as it was
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return value

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def __len__(self) -> int:
        return len(self._items)


def array_key(array: FloatArray) -> tuple[str, tuple[int, ...], bytes]:
    """Dtype, shape and bytes: equal exactly when the arrays are (bitwise) equal."""
    array = np.asarray(array)
    return array.dtype.str, array.shape, array.tobytes()


def model_key(model: LinearModel) -> tuple[Hashable, ...]:
    """Everything of a model the correlation method reads (its arrays' bytes, read on every
    call: a read-only flag proves nothing, since an array can be made writeable, changed and
    frozen again)."""
    return (
        *(array_key(a) for a in (model.F, model.H, model.G, model.B, model.D)),
        model.dt,
    )


def structure_key(structure: ResolvedStructure) -> tuple[Hashable, ...]:
    """Bases, offsets, names and kinds of both parts of a resolved structure."""
    return tuple(
        (array_key(part.basis), array_key(part.offset), part.names, part.kind)
        for part in (structure.Q, structure.R)
    )


class GainFacts:
    """The pieces of one ``(model, gain)`` pair, each computed on first use.

    Parameters
    ----------
    model : LinearModel
    filter_gain : (n, p) array
        Validated filter-form gain.
    """

    def __init__(self, model: LinearModel, filter_gain: FloatArray) -> None:
        self.model = model
        self.filter_gain = filter_gain
        self._burn_ins: _LRU[int, int] = _LRU(MAX_ENTRIES)
        self._left: _LRU[int, float] = _LRU(MAX_ENTRIES)
        self._bases: _LRU[int, BartlettBasis] = _LRU(MAX_ENTRIES_PER_GAIN)
        self._pinvs: _LRU[tuple[Hashable, ...], FloatArray] = _LRU(MAX_ENTRIES_PER_GAIN)

    @cached_property
    def closed_loop(self) -> FloatArray:
        """``Fbar = F - K_p H`` (read-only: it is shared)."""
        return _readonly(closed_loop_matrix(self.model, self.filter_gain))

    @cached_property
    def spectral_radius(self) -> float:
        """``rho(Fbar)``, for the stability check."""
        return spectral_radius(self.closed_loop)

    @cached_property
    def kernel(self) -> InnovationFilter:
        """The innovation filter :func:`~filterpy_noisecov._filters.innovation_filter` picks."""
        return innovation_filter(self.model, self.filter_gain)

    @cached_property
    def bartlett_tail(self) -> int:
        """Lags of the innovation autocovariance summed in Bartlett's formula."""
        return burn_in_for(self.closed_loop, 0, decay=BARTLETT_DECAY, cap=BARTLETT_MAX_TAIL)

    def burn_in(self, n_samples: int) -> int:
        """:func:`~filterpy_noisecov._gain.burn_in_for` a log of ``n_samples``."""
        return self._burn_ins.get(n_samples, lambda: burn_in_for(self.closed_loop, n_samples))

    def transient_left(self, steps: int) -> float:
        """:func:`~filterpy_noisecov._gain.transient_left` after ``steps``."""
        return self._left.get(steps, lambda: transient_left(self.closed_loop, steps))

    def bartlett_basis(self, n_lags: int) -> BartlettBasis:
        """The :class:`~filterpy_noisecov.estimators._bartlett.BartlettBasis` of ``n_lags``
        and :attr:`bartlett_tail` (not kept when its pieces are large)."""
        basis = BartlettBasis(self.model, self.filter_gain, n_lags, self.bartlett_tail)
        if basis.nbytes() > MAX_CACHED_BYTES:
            return basis
        return self._bases.get(n_lags, lambda: basis)

    def pseudo_inverse(self, matrix: FloatArray) -> FloatArray:
        """``np.linalg.pinv(matrix)`` of a design of this gain (a fresh one when large)."""
        if not _small(matrix):  # keyed by its bytes
            return np.asarray(np.linalg.pinv(matrix))
        return self._pinvs.get(
            array_key(matrix), lambda: _readonly(np.asarray(np.linalg.pinv(matrix)))
        )


_GAINS: _LRU[tuple[Hashable, ...], GainFacts] = _LRU(MAX_ENTRIES)
_DESIGNS: _LRU[tuple[Hashable, ...], CMDesign] = _LRU(MAX_ENTRIES)
_LAGS: _LRU[tuple[Hashable, ...], int] = _LRU(MAX_ENTRIES)
_STRUCTURES: _LRU[tuple[int, int], ResolvedStructure] = _LRU(MAX_ENTRIES)


def _small(*arrays: FloatArray) -> bool:
    """Whether arrays are small enough to key a cache by their bytes (keys are copies)."""
    return sum(np.asarray(a).nbytes for a in arrays) <= MAX_KEY_BYTES


def _model_is_small(model: LinearModel) -> bool:
    return _small(model.F, model.H, model.G, model.B, model.D)


def gain_facts(model: LinearModel, filter_gain: FloatArray) -> GainFacts:
    """The (shared) :class:`GainFacts` of a model and a validated filter-form gain
    (fresh ones, not kept, for a large model)."""
    gain = _readonly(np.array(filter_gain, dtype=np.float64))  # a copy: the caller's may change
    if not _model_is_small(model):
        return GainFacts(model, gain)
    return _GAINS.get((model_key(model), array_key(gain)), lambda: GainFacts(model, gain))


def default_lags(model: LinearModel) -> int:
    """:func:`~filterpy_noisecov.estimators._design.default_n_lags`, once per model."""
    if not _model_is_small(model):
        return default_n_lags(model)
    return _LAGS.get(model_key(model), lambda: default_n_lags(model))


def _resolved(structure: NoiseStructure | None, n_noise: int, n_outputs: int) -> ResolvedStructure:
    """The resolved structure; the default (full) one is resolved once per small size
    (its arrays are read-only, so estimates may share it)."""
    if structure is not None or max(n_noise, n_outputs) > MAX_DEFAULT_SIZE:
        return resolve_noise_structure(structure, n_noise, n_outputs)
    return _STRUCTURES.get(
        (n_noise, n_outputs), lambda: resolve_noise_structure(None, n_noise, n_outputs)
    )


def cached_design(
    model: LinearModel,
    filter_gain: FloatArray,
    n_lags: int,
    structure: NoiseStructure | None,
    rank_rtol: float,
) -> CMDesign:
    """:func:`~filterpy_noisecov.estimators._design.identifiable_design`, built once per
    model, gain, lags, structure and threshold (small problems only).

    The returned design carries the caller's model, gain and structure and its
    own copy of the identifiability report, so nothing a caller holds can reach
    the cached arrays.
    """
    resolved = _resolved(structure, model.n_noise, model.n_outputs)
    parts = (resolved.Q, resolved.R)
    design_bytes = 8 * n_lags * model.n_outputs**2 * resolved.n_parameters
    small = _model_is_small(model) and _small(*(a for s in parts for a in (s.basis, s.offset)))
    if not small or design_bytes > MAX_CACHED_BYTES:
        return identifiable_design(model, filter_gain, n_lags, resolved, rank_rtol)
    key = (
        model_key(model),
        array_key(np.asarray(filter_gain, dtype=np.float64)),
        n_lags,
        structure_key(resolved),
        rank_rtol,
    )

    def build() -> CMDesign:
        design = identifiable_design(model, filter_gain, n_lags, resolved, rank_rtol)
        return replace(
            design,
            matrix=_readonly(design.matrix),  # shared from now on: a write would be a bug
            offset=_readonly(design.offset),
            identifiability=_copied_report(design.identifiability),
        )

    design = _DESIGNS.get(key, build)
    return replace(
        design,
        model=model,
        filter_gain=filter_gain,
        structure=resolved,
        identifiability=_copied_report(design.identifiability),
    )


def clear_caches() -> None:
    """Forget every cached design and gain (for tests and memory-conscious callers)."""
    for cache in (_GAINS, _DESIGNS, _LAGS, _STRUCTURES):
        cache.clear()


def _copied_report(report: IdentifiabilityReport) -> IdentifiabilityReport:
    """The report with its own arrays (callers may write to theirs)."""
    return replace(
        report,
        singular_values=np.array(report.singular_values, copy=True),
        null_space=np.array(report.null_space, copy=True),
    )


def _readonly(array: FloatArray) -> FloatArray:
    array.flags.writeable = False
    return array
