"""The internals the project's tests reach for, in one documented place.

These are implementation details (kernels, oracles, file readers) exposed so
that tests need no private imports; unlike the package's top-level API they
carry no stability promise.
"""

from __future__ import annotations

from .. import _autocovariance as autocovariance_module
from .. import _innovations as innovations_module
from .._autocovariance import lagged_products, streamed_autocovariance
from .._files import read_data, read_model
from .._filters import SchurFilter, TransferFilter, innovation_filter
from .._identifiability import rank_test
from .._innovations import filtered_innovations
from .._linalg import SchurForm, inverse_and_logdet, project_psd, psd_factor, symmetric_basis
from .._validation import as_time_series

__all__ = [
    "SchurFilter",
    "SchurForm",
    "TransferFilter",
    "as_time_series",
    "autocovariance_module",
    "filtered_innovations",
    "innovation_filter",
    "innovations_module",
    "inverse_and_logdet",
    "lagged_products",
    "project_psd",
    "psd_factor",
    "rank_test",
    "read_data",
    "read_model",
    "streamed_autocovariance",
    "symmetric_basis",
]
