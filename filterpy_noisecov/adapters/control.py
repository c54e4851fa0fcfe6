"""Estimate Q and R for a python-control ``StateSpace`` model from a recorded response.

The system's inputs are split into known inputs ``u`` and disturbance inputs
``w`` (chosen by index or label, the convention of
``control.create_estimator_iosystem``): ``x[k+1] = A x + B_u u + B_w w``,
``y = C x + D_u u + v``. ``Q`` is the covariance of ``w`` (disturbance
coordinates), ``R`` that of ``v``. A continuous system needs a sampling time;
its noise is then discretised exactly (Van Loan), so ``Q`` is the continuous
intensity. The system is never modified.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from .._identifiability import Vocabulary
from .._linalg import FloatArray, project_psd
from .._model import (
    CovarianceStructure,
    LinearModel,
    NoiseStructure,
    StructureSpec,
    resolve_structure,
)
from .._result import NoiseCovEstimate, freeze_arrays
from .._tuning import TuningReport
from .._validation import as_covariance, as_float_array
from ..exceptions import DataError, DimensionError, ModelError
from ._common import TuningJob

__all__ = [
    "STATESPACE_VOCABULARY",
    "StateSpaceEstimate",
    "StatespaceModel",
    "estimate_statespace",
    "model_from_statespace",
]

#: How the fixes of an unidentifiable structure are spelled for estimate_statespace().
STATESPACE_VOCABULARY = Vocabulary(
    diagonal="a diagonal {symbol} ({lower}_structure='diagonal')",
    diagonal_both="diagonal Q and R (q_structure='diagonal', r_structure='diagonal')",
    drop_inputs="one disturbance input fewer (disturbance_inputs without {names})",
    drop_item="the disturbance input at position {i} of those chosen",
    fix=(
        "{names} fixed at {values} (q_structure / r_structure=<matrix with those numbers and "
        "NaN marking the free entries>)"
    ),
    known="{symbol} known (r_structure=<the known R, no NaN>)",
    sources=(
        ("structure", "q_structure=... and r_structure=..."),
        ("P0", "nothing: the filter starts from its steady state"),
    ),
)

InputSpec = int | slice | Sequence[int | str] | None


@dataclass(frozen=True, eq=False)
class StatespaceModel:
    """A ``StateSpace`` as the estimators see it (see :func:`model_from_statespace`)."""

    model: LinearModel
    control_indices: tuple[int, ...]
    disturbance_indices: tuple[int, ...]
    dt: float
    continuous: bool
    noise_basis: FloatArray | None  # continuous: Van Loan image of each Qc basis matrix


def _resolve_indices(sys: Any, spec: InputSpec) -> tuple[int, ...]:
    m = sys.ninputs
    if spec is None:
        return tuple(range(m))
    if isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
        if not 0 <= spec <= m:
            raise DimensionError(f"disturbance_inputs = {spec} but the system has {m} inputs.")
        return tuple(range(m - int(spec), m))
    if isinstance(spec, slice):
        return tuple(range(m))[spec]
    if isinstance(spec, (bool, str)):
        raise DimensionError(
            "disturbance_inputs must be an int, a slice or a list of indices or labels, "
            f"got {spec!r}."
        )
    out = []
    labels = list(sys.input_labels)
    for item in spec:
        if not isinstance(item, (str, int, np.integer)) or isinstance(item, bool):
            raise DimensionError(
                f"disturbance_inputs lists {item!r}; each entry must be an input index (int) or "
                f"label (str) of the system, whose inputs are {labels}."
            )
        if isinstance(item, str):
            if item not in labels:
                raise DimensionError(
                    f"disturbance input {item!r} is not an input of the system; its inputs "
                    f"are {labels}."
                )
            out.append(labels.index(item))
        else:
            if not 0 <= int(item) < m:
                raise DimensionError(
                    f"disturbance input index {item} is out of range (0..{m - 1})."
                )
            out.append(int(item))
    if len(set(out)) != len(out):
        raise DimensionError(f"disturbance_inputs lists an input twice: {list(spec)}.")
    return tuple(out)


def van_loan(A: FloatArray, W: FloatArray, dt: float) -> FloatArray:
    """``integral_0^dt e^{A t} W e^{A^T t} dt`` (Van Loan, 1978) for a symmetric ``W``."""
    n = A.shape[0]
    block = np.zeros((2 * n, 2 * n))
    block[:n, :n] = -A
    block[:n, n:] = W
    block[n:, n:] = A.T
    E = scipy.linalg.expm(block * dt)
    Fd = E[n:, n:].T
    Qd = Fd @ E[:n, n:]
    return np.asarray(0.5 * (Qd + Qd.T))


def model_from_statespace(
    sys: Any,
    *,
    disturbance_inputs: InputSpec = None,
    dt: float | None = None,
    q_structure: StructureSpec = "full",
) -> StatespaceModel:
    """Split a ``StateSpace`` into known and disturbance inputs and build the model.

    Parameters
    ----------
    sys : control.StateSpace
        Discrete (``dt > 0`` or ``True``) or, with ``dt``, continuous.
    disturbance_inputs : int, slice, list of int or str, optional
        The unknown white-noise inputs; an integer ``m`` means the last ``m``
        inputs. Default: all inputs.
    dt : float, optional
        Sampling time for a continuous system (ignored otherwise).
    q_structure : structure spec
        Free elements of ``Q`` (for a continuous system: of the intensity).
    """
    import control

    if not isinstance(sys, control.StateSpace):
        raise ModelError(f"sys must be a control.StateSpace, got {type(sys).__name__}.")
    A, B, C, D = (np.asarray(a, dtype=np.float64) for a in (sys.A, sys.B, sys.C, sys.D))
    dist = _resolve_indices(sys, disturbance_inputs)
    known = tuple(i for i in range(sys.ninputs) if i not in dist)
    if not dist:
        raise ModelError("no disturbance inputs were chosen; Q would have nothing to describe.")
    if np.any(D[:, list(dist)]):
        raise ModelError(
            "a disturbance input feeds through D to the outputs; that correlates process and "
            "measurement noise, which is not supported: model such noise through v instead."
        )
    G = B[:, list(dist)]
    Bu, Du = B[:, list(known)], D[:, list(known)]
    if control.isdtime(sys, strict=True):
        period = 1.0 if sys.dt is True else float(sys.dt)
        model = LinearModel(A, C, G=G, B=Bu if known else None, D=Du if known else None, dt=period)
        return StatespaceModel(model, known, dist, period, False, None)
    if dt is None or not dt > 0:
        raise ModelError(
            "sys is continuous-time (or has an unspecified dt): pass the sampling time of the "
            "data, e.g. dt=0.01; the noise is then discretised exactly (Van Loan), not by c2d."
        )
    period = float(dt)
    F = scipy.linalg.expm(A * period)
    Bd = Dd = None
    if known:
        sampled = control.sample_system(control.ss(A, Bu, C, Du), period, method="zoh")
        Bd, Dd = np.asarray(sampled.B), np.asarray(sampled.D)
    resolved = resolve_structure(q_structure, G.shape[1], "Qc")
    basis = np.array([van_loan(A, G @ E @ G.T, period) for E in resolved.basis])
    offset = van_loan(A, G @ resolved.offset @ G.T, period)
    model = LinearModel(F, C, B=Bd, D=Dd, dt=period)
    return StatespaceModel(model, known, dist, period, True, np.concatenate([basis, offset[None]]))


@dataclass(frozen=True, eq=False)
class StateSpaceEstimate:
    """Noise covariances for a ``StateSpace`` and the Kalman filter they imply.

    Attributes
    ----------
    Q : (g, g) ndarray
        Disturbance covariance (discrete systems) or intensity (continuous).
    R : (p, p) ndarray
        Measurement-noise covariance of the sampled outputs.
    filter_gain : (n, p) ndarray
        ``P H^T S^-1`` of the (sampled) model.
    predictor_gain : (n, p) ndarray
        ``F P H^T S^-1``: what ``control.dlqe`` returns.
    prior_covariance : (n, n) ndarray
        Steady-state prior covariance ``P`` (``dlqe``'s ``P``).
    report : TuningReport
        Passes, standard errors, before/after whiteness.
    model : LinearModel
        The sampled model the estimate refers to.
    control_indices, disturbance_indices : tuple of int
    sampled_Q : (g, g) or (n, n) ndarray
        ``Q`` of the sampled model: equal to ``Q`` for a discrete system, the
        Van Loan discretisation of the intensity for a continuous one.
    """

    Q: FloatArray
    R: FloatArray
    filter_gain: FloatArray
    predictor_gain: FloatArray
    prior_covariance: FloatArray
    report: TuningReport
    model: LinearModel
    control_indices: tuple[int, ...]
    disturbance_indices: tuple[int, ...]
    sampled_Q: FloatArray
    _sys: Any
    _continuous: bool

    def __post_init__(self) -> None:
        for name in ("Q", "R", "filter_gain", "predictor_gain", "prior_covariance", "sampled_Q"):
            object.__setattr__(self, name, freeze_arrays(getattr(self, name)))

    @property
    def estimate(self) -> NoiseCovEstimate:
        """The underlying estimator result."""
        return self.report.estimate

    def summary(self) -> str:
        """Readable report."""
        return self.report.summary()

    def estimator(self, **kwargs: Any) -> Any:
        """``control.create_estimator_iosystem`` for the estimated covariances, with ``P0`` passed.

        Its inputs are the measurements, then the known controls; it outputs
        ``x[k|k-1]`` (python-control's discrete estimator is a predictor). For
        a continuous system the sampled model is used (``G = I``, ``Q`` the
        discrete covariance). Extra keyword arguments go to
        ``create_estimator_iosystem``.
        """
        import control

        if self._continuous:
            m = self.model
            n = m.n_states
            B = np.hstack([m.B, np.eye(n)])
            D = np.hstack([m.D, np.zeros((m.n_outputs, n))])
            sys_d = control.ss(m.F, B, m.H, D, m.dt)
            return control.create_estimator_iosystem(
                sys_d,
                self.sampled_Q,
                self.R,
                P0=self.prior_covariance,
                control_indices=list(range(m.n_inputs)),
                disturbance_indices=list(range(m.n_inputs, m.n_inputs + n)),
                **kwargs,
            )
        return control.create_estimator_iosystem(
            self._sys,
            self.Q,
            self.R,
            P0=self.prior_covariance,
            control_indices=list(self.control_indices),
            disturbance_indices=list(self.disturbance_indices),
            **kwargs,
        )


def _as_response(
    outputs: Any, inputs: ArrayLike | None, n_in: int, n_out: int
) -> tuple[FloatArray, FloatArray | None]:
    """One log of outputs ``(N, p)`` (and the given inputs), from arrays or a TimeResponseData."""
    u = None if inputs is None else as_float_array(inputs, "inputs")
    if hasattr(outputs, "outputs") and hasattr(outputs, "time"):
        y = np.atleast_2d(as_float_array(outputs.outputs, "outputs.outputs", allow_missing=True)).T
        _refuse_infinite(y, "outputs.outputs")
        if u is None and getattr(outputs, "inputs", None) is not None:
            u = np.atleast_2d(as_float_array(outputs.inputs, "outputs.inputs")).T
            if u.shape[1] != n_in:
                u = None
        return y, u
    y = as_float_array(outputs, "outputs", allow_missing=True)  # NaN, None, masked: missing
    _refuse_infinite(y, "outputs")
    if y.ndim == 1 and n_out == 1:
        y = y[:, None]  # a SISO log as a plain vector
    if y.ndim == 3 and y.shape[1:] == (n_out, 1):
        y = y[:, :, 0]  # a list of (p, 1) columns
    if y.ndim != 2:
        raise DimensionError(
            f"outputs has shape {y.shape} but should be one log (n_samples, {n_out}); for a "
            "batch of logs call estimate(model, outputs, ...) with model = "
            "filterpy_noisecov.adapters.control.model_from_statespace(sys).model: one estimate "
            "per run."
        )
    return y, u


def _refuse_infinite(y: FloatArray, name: str) -> None:
    """Infinite outputs are refused (a missing sample is NaN, None or masked)."""
    infinite = np.isinf(y)
    if infinite.any():
        raise DataError(
            f"{name} contains {int(infinite.sum())} infinite value(s) (first at index "
            f"{tuple(int(i) for i in np.argwhere(infinite)[0])}); outputs must be finite: mark "
            "a missing sample as NaN (or None, or masked), not as infinity."
        )


def estimate_statespace(
    sys: Any,
    outputs: Any,
    *,
    inputs: ArrayLike | None = None,
    disturbance_inputs: InputSpec = None,
    method: str = "cm",
    Q0: ArrayLike | None = None,
    R0: ArrayLike | None = None,
    dt: float | None = None,
    q_structure: StructureSpec = "full",
    r_structure: StructureSpec = "full",
    x0: ArrayLike | None = None,
    **options: Any,
) -> StateSpaceEstimate:
    """Estimate the disturbance covariance Q and measurement noise R of a ``StateSpace``.

    Parameters
    ----------
    sys : control.StateSpace
        Discrete system, or continuous with ``dt``. Never modified.
    outputs : (N, p) array_like or control.TimeResponseData
        Measured outputs, time-first (a ``TimeResponseData`` is transposed;
        its ``inputs`` are used as known inputs when ``inputs`` is None and
        there are known inputs). NaN, ``None`` or masked entries are missing
        samples, passed on to the method (``method="mle"`` takes them); known
        inputs cannot be missing.
    inputs : (N, m_u) or (N, m) array_like, optional
        Known inputs: either just the control inputs, or all system inputs
        (the disturbance columns are then ignored).
    disturbance_inputs : int, slice, list of int or str, optional
        Unknown white-noise inputs (default: all inputs).
    method : str, default "cm"
        A registered method, as in :func:`filterpy_noisecov.tune`.
    Q0, R0 : array_like, optional
        Starting guesses (identity by default).
    dt : float, optional
        Sampling time of a continuous system.
    q_structure, r_structure : structure specs
    x0 : (n,) array_like, optional
        Prior state at the first sample (zeros).
    **options
        Options of the method (e.g. ``max_iterations``, ``n_lags``,
        ``constraint`` for CM), as in :func:`filterpy_noisecov.tune`.

    Returns
    -------
    StateSpaceEstimate

    Examples
    --------
    >>> import numpy as np, control
    >>> from filterpy_noisecov import LinearModel, simulate, estimate_statespace
    >>> sys = control.ss([[0.9, 0.1], [0.0, 0.8]], [[1.0, 0.0], [0.0, 1.0]], [[1.0, 0.0]], 0,
    ...                  dt=1, inputs=["u", "w"])
    >>> truth = LinearModel(sys.A, sys.C, G=sys.B[:, [1]], B=sys.B[:, [0]])
    >>> u = np.random.default_rng(0).standard_normal((20_000, 1))
    >>> y = simulate(truth, [[0.3]], [[0.5]], 20_000, inputs=u, rng=1)
    >>> est = estimate_statespace(sys, y, inputs=u, disturbance_inputs=["w"])
    >>> round(float(est.Q[0, 0]), 1), round(float(est.R[0, 0]), 1)
    (0.3, 0.5)
    """
    sm = model_from_statespace(
        sys, disturbance_inputs=disturbance_inputs, dt=dt, q_structure=q_structure
    )
    model = sm.model
    y, u = _known_inputs(sm, sys, outputs, inputs)
    structure, Qd0, qc_structure = _structure_and_start(sm, sys, Q0, q_structure, r_structure)
    R0_arr = np.eye(model.n_outputs) if R0 is None else as_covariance(R0, "R0", model.n_outputs)
    start_x = None if x0 is None else np.asarray(x0, dtype=np.float64)
    if method == "threeom" and sm.continuous:
        raise ModelError("method='threeom' needs a discrete system; sample it first.")
    job = TuningJob(
        model, y, method, Qd0, R0_arr, structure, u, start_x, None, options, STATESPACE_VOCABULARY
    )
    est = job.estimate()

    def to_caller(Q_model: FloatArray) -> FloatArray:
        """Disturbance coordinates; for a continuous system the intensity (the sampled
        covariance the filter uses, floors included, is ``sampled_Q``)."""
        if qc_structure is None:
            return Q_model
        theta_q = np.asarray(est.entries)[: qc_structure.n_parameters]
        return np.asarray(project_psd(qc_structure.matrix(theta_q)))

    report = job.report(est, to_caller)
    return StateSpaceEstimate(
        Q=report.Q,
        R=report.R,
        filter_gain=report.filter_gain,
        predictor_gain=report.predictor_gain,
        prior_covariance=report.prior_covariance,
        report=report,
        model=model,
        control_indices=sm.control_indices,
        disturbance_indices=sm.disturbance_indices,
        sampled_Q=report.Q if report.model_Q is None else report.model_Q,
        _sys=sys,
        _continuous=sm.continuous,
    )


def _known_inputs(
    sm: StatespaceModel, sys: Any, outputs: Any, inputs: ArrayLike | None
) -> tuple[FloatArray, FloatArray | None]:
    """The outputs and, for systems with known inputs, those inputs (time-first)."""
    y, u_all = _as_response(outputs, inputs, sys.ninputs, sys.noutputs)
    if not sm.control_indices:
        return y, None
    if u_all is None:
        raise DimensionError(
            f"the system has {len(sm.control_indices)} known input(s) (not disturbances) but "
            "inputs is None; pass them, time-first."
        )
    if u_all.ndim == 1:
        u_all = u_all[:, None]
    if u_all.shape[-1] == sys.ninputs and sys.ninputs != len(sm.control_indices):
        u_all = u_all[:, list(sm.control_indices)]
    return y, u_all


def _structure_and_start(
    sm: StatespaceModel,
    sys: Any,
    Q0: ArrayLike | None,
    q_structure: StructureSpec,
    r_structure: StructureSpec,
) -> tuple[NoiseStructure, FloatArray, CovarianceStructure | None]:
    """The sampled model's noise structure, its starting Q, and (continuous) the intensity's."""
    g = len(sm.disturbance_indices)
    Q0_arr = np.eye(g) if Q0 is None else as_covariance(Q0, "Q0", g)
    if sm.noise_basis is None:  # discrete: Q in disturbance coordinates as it is
        return NoiseStructure(Q=q_structure, R=r_structure), Q0_arr, None
    basis = CovarianceStructure.from_basis(sm.noise_basis[:-1], "Qc", offset=sm.noise_basis[-1])
    Bw = np.asarray(sys.B, dtype=float)[:, list(sm.disturbance_indices)]
    Qd0 = van_loan(np.asarray(sys.A, dtype=float), Bw @ Q0_arr @ Bw.T, sm.dt)
    qc_structure = resolve_structure(q_structure, g, "Qc")
    return NoiseStructure(Q=basis, R=r_structure), Qd0, qc_structure
