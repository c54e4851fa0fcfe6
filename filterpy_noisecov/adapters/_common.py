"""The estimation step the filterpy and python-control adapters (and the CLI) share."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from .._identifiability import Hint, Vocabulary, counting_bound, describe_unidentifiable
from .._linalg import FloatArray
from .._model import LinearModel, NoiseStructure
from .._result import NoiseCovEstimate
from ..estimators._registry import Data, get, make_options
from ..exceptions import IdentifiabilityError

__all__ = ["reworded", "run_for_tuning"]


def reworded(
    exc: IdentifiabilityError, vocabulary: Vocabulary, extra: tuple[Hint, ...] = ()
) -> IdentifiabilityError:
    """The same identifiability error with its fixes spelled in an adapter's own terms.

    ``extra`` adds fixes the adapter checked itself (its own structure options).
    """
    context = exc.context
    if not context:
        return exc
    model: LinearModel = context["model"]
    hints = exc.hints + extra
    message = describe_unidentifiable(
        exc.report,
        context["structure"].n_parameters,
        hints,
        vocabulary,
        bound=counting_bound(model.n_states, model.n_outputs),
    )
    return IdentifiabilityError(message, report=exc.report, hints=hints, context=context)


def run_for_tuning(
    model: LinearModel,
    z: FloatArray,
    method: str,
    *,
    Q0: FloatArray,
    R0: FloatArray,
    structure: NoiseStructure,
    inputs: FloatArray | None,
    x0: FloatArray | None,
    P0: FloatArray | None,
    options: Mapping[str, Any],
    vocabulary: Vocabulary,
) -> NoiseCovEstimate:
    """The adapters' estimation step: any registered method, started from what the filter
    or system knows (``Q0``, ``R0``, ``structure``, ``P0``) with the method's tuning
    defaults (CM: ``refine=True``), and the caller's other ``options``.

    An :class:`IdentifiabilityError` is re-raised with its fixes spelled in
    ``vocabulary`` (the adapter's own options).
    """
    estimator = get(method)
    known = {"Q0": Q0, "R0": R0, "structure": structure, "P0": P0}
    opts = make_options(method, options, tuning=known)
    try:
        return estimator.run(model, Data(z, inputs, x0), opts)
    except IdentifiabilityError as exc:
        raise reworded(exc, vocabulary) from exc
