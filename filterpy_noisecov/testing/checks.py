"""A conformance suite every estimator passes (the scikit-learn "estimator checks" idea).

:func:`check_estimator` runs each check on small seeded problems and raises
``AssertionError`` naming the failed check. Downstream projects can run it on
their own estimator wrappers::

    from filterpy_noisecov.testing.checks import check_estimator
    check_estimator(lambda model, z: my_estimate(model, z), name="mine")

An estimator here is a callable ``(model, measurements) -> NoiseCovEstimate``
(anything with ``Q``, ``R``, ``method``, ``parameter_names``, ``theta``,
``n_samples``, ``summary()`` and ``to_dict()``).
"""

from __future__ import annotations

import contextlib
import io
import json
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from .._model import LinearModel
from .._simulate import simulate
from ..exceptions import NoiseCovError, NoiseCovWarning

__all__ = ["CHECKS", "check_estimator"]

Estimator = Callable[[LinearModel, np.ndarray], Any]


def _problem() -> tuple[LinearModel, np.ndarray, np.ndarray, np.ndarray]:
    model = LinearModel([[0.8, 0.2], [0.0, 0.6]], [[1.0, 0.0], [0.0, 1.0]])
    Q, R = np.diag([0.3, 0.2]), np.diag([0.5, 0.4])
    z = simulate(model, Q, R, 1500, rng=20240)
    return model, Q, R, z


def check_shapes_and_symmetry(estimator: Estimator) -> None:
    """Q is (g, g), R is (p, p), both finite and symmetric; batches add a run axis."""
    model, _, _, z = _problem()
    est = estimator(model, z)
    g, p = model.n_noise, model.n_outputs
    assert np.shape(est.Q) == (g, g), f"Q has shape {np.shape(est.Q)}, expected {(g, g)}"
    assert np.shape(est.R) == (p, p), f"R has shape {np.shape(est.R)}, expected {(p, p)}"
    for name in ("Q", "R"):
        M = np.asarray(getattr(est, name))
        assert np.all(np.isfinite(M)), f"{name} is not finite"
        assert np.allclose(M, M.T, rtol=1e-12, atol=1e-14), f"{name} is not symmetric"
    batch = estimator(model, np.stack([z, z[::-1]]))
    assert np.shape(batch.Q) == (2, g, g), f"batched Q has shape {np.shape(batch.Q)}"
    assert np.allclose(batch.Q[0], est.Q), "run 0 of a batch differs from the single-log estimate"


def check_result_fields(estimator: Estimator) -> None:
    """The result names its method and parameters, counts samples and serialises to JSON."""
    model, _, _, z = _problem()
    est = estimator(model, z)
    assert isinstance(est.method, str) and est.method, "method is not set"
    assert len(est.parameter_names) == np.shape(est.theta)[-1], "parameter_names and theta disagree"
    assert est.n_samples == z.shape[0], f"n_samples is {est.n_samples}, expected {z.shape[0]}"
    assert isinstance(est.summary(), str) and est.summary(), "summary() is empty"
    json.dumps(est.to_dict())


def check_deterministic(estimator: Estimator) -> None:
    """The same data give bit-for-bit the same answer."""
    model, _, _, z = _problem()
    a, b = estimator(model, z), estimator(model, z.copy())
    assert np.array_equal(a.Q, b.Q) and np.array_equal(a.R, b.R), "two calls gave different results"


def check_inputs_not_mutated(estimator: Estimator) -> None:
    """Read-only measurements are accepted and left unchanged; results are read-only."""
    model, _, _, z = _problem()
    frozen = z.copy()
    frozen.flags.writeable = False
    est = estimator(model, frozen)
    assert np.array_equal(frozen, z), "the measurements were modified"
    for name in ("Q", "R"):
        arr = getattr(est, name)
        if isinstance(arr, np.ndarray):
            assert not arr.flags.writeable, f"result.{name} is writeable"


def check_mismatched_data_error(estimator: Estimator) -> None:
    """Data with the wrong number of outputs raise a NoiseCovError naming the shape."""
    model, _, _, z = _problem()
    try:
        estimator(model, z[:, :1])
    except NoiseCovError as exc:
        assert "measurements" in str(exc) and "shape" in str(exc), f"unclear message: {exc}"
    else:
        raise AssertionError("mismatched data were accepted")


def check_warns_instead_of_printing(estimator: Estimator) -> None:
    """Nothing is printed to stdout or stderr; problems are warnings."""
    model, _, _, z = _problem()
    out, err = io.StringIO(), io.StringIO()
    with (
        contextlib.redirect_stdout(out),
        contextlib.redirect_stderr(err),
        warnings.catch_warnings(),
    ):
        warnings.simplefilter("ignore")
        estimator(model, z[:200])
    assert not out.getvalue() and not err.getvalue(), "the estimator printed output"


#: The checks, in order.
CHECKS: tuple[Callable[[Estimator], None], ...] = (
    check_shapes_and_symmetry,
    check_result_fields,
    check_deterministic,
    check_inputs_not_mutated,
    check_mismatched_data_error,
    check_warns_instead_of_printing,
)


def check_estimator(estimator: Estimator, *, name: str = "estimator") -> None:
    """Run every check of :data:`CHECKS` on ``estimator``; raise on the first failure.

    Examples
    --------
    >>> import numpy as np
    >>> from filterpy_noisecov import estimate
    >>> from filterpy_noisecov.testing.checks import check_estimator
    >>> check_estimator(lambda m, z: estimate(m, z, filter_gain=np.zeros((2, 2))), name="cm")
    """
    for check in CHECKS:
        try:
            with warnings.catch_warnings():
                # the checks are about shapes, purity and errors; an estimator's documented
                # warnings on these small problems (short log, boundary) are not failures
                warnings.simplefilter("ignore", NoiseCovWarning)
                check(estimator)
        except AssertionError as exc:
            raise AssertionError(f"{name} fails {check.__name__}: {exc}") from exc
