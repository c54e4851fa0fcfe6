"""Estimate the noise covariances Q and R of linear Kalman filter models from data.

The public API is re-exported here; the implementation lives in private
modules. See the documentation for the theory and the conventions (time-first
arrays, ``C[j] = E[e[k+j] e[k]^T]``, filter-form versus predictor-form gains).
"""

from __future__ import annotations

from . import exceptions
from ._autocovariance import sample_autocovariance, theoretical_autocovariance
from ._crlb import cramer_rao_bound, exact_cramer_rao_bound
from ._estimate import METHODS, estimate
from ._gain import SteadyStateGain, steady_state_gain
from ._innovations import innovations
from ._model import CovarianceStructure, LinearModel, NoiseStructure
from ._nonlinear_result import NonlinearMLEEstimate, NonlinearTuningReport
from ._result import (
    CMEstimate,
    IdentifiabilityReport,
    MLEEstimate,
    NoiseCovEstimate,
    ThreeOMEstimate,
    Trajectory,
)
from ._simulate import simulate
from ._stream_files import dask_log
from ._tuning import TuningReport
from .adapters._nonlinear_tune import estimate_nonlinear
from .adapters.control import StateSpaceEstimate, estimate_statespace
from .adapters.filterpy import Tuned, apply_tuning, tune, tune_from_innovations
from .estimators._statistics import CMStatistics
from .estimators.cm import (
    cm_parameter_covariance,
    default_burn_in,
    default_n_lags,
    estimate_cm,
    estimate_cm_from_autocovariance,
)
from .estimators.mle import estimate_mle, likelihood_ratio_test, log_likelihood
from .estimators.threeom import estimate_threeom
from .exceptions import *  # noqa: F403 - the exception classes, listed once there

__version__ = "0.1.0"

__all__ = [
    "METHODS",
    "CMEstimate",
    "CMStatistics",
    "CovarianceStructure",
    "IdentifiabilityReport",
    "LinearModel",
    "MLEEstimate",
    "NoiseCovEstimate",
    "NoiseStructure",
    "NonlinearMLEEstimate",
    "NonlinearTuningReport",
    "StateSpaceEstimate",
    "SteadyStateGain",
    "ThreeOMEstimate",
    "Trajectory",
    "Tuned",
    "TuningReport",
    "__version__",
    "apply_tuning",
    "cm_parameter_covariance",
    "cramer_rao_bound",
    "dask_log",
    "default_burn_in",
    "default_n_lags",
    "estimate",
    "estimate_cm",
    "estimate_cm_from_autocovariance",
    "estimate_mle",
    "estimate_nonlinear",
    "estimate_statespace",
    "estimate_threeom",
    "exact_cramer_rao_bound",
    "innovations",
    "likelihood_ratio_test",
    "log_likelihood",
    "sample_autocovariance",
    "simulate",
    "steady_state_gain",
    "theoretical_autocovariance",
    "tune",
    "tune_from_innovations",
]
__all__ += exceptions.__all__
