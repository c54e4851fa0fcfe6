"""The estimation step the filterpy and python-control adapters (and the CLI) share."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from .._identifiability import Hint, Vocabulary, counting_bound, describe_unidentifiable
from .._linalg import FloatArray
from .._model import LinearModel, NoiseStructure
from .._result import NoiseCovEstimate
from .._tuning import TuningReport, tuning_report
from ..estimators._registry import Data, get, make_options
from ..exceptions import IdentifiabilityError

__all__ = ["TuningJob", "reworded", "run_for_tuning"]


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
    opts = make_options(method, options, tuning=known, sources=dict(vocabulary.sources))
    try:
        return estimator.run(model, Data(z, inputs, x0), opts)
    except IdentifiabilityError as exc:
        raise reworded(exc, vocabulary) from exc


@dataclass(frozen=True, eq=False)
class TuningJob:
    """What an adapter hands over: the model, the log and where the estimation starts.

    ``Q0`` and ``R0`` are in model coordinates (the filter's or system's current
    values); :meth:`estimate` and :meth:`report` are the two steps every adapter runs.
    """

    model: LinearModel
    z: FloatArray
    method: str
    Q0: FloatArray
    R0: FloatArray
    structure: NoiseStructure
    inputs: FloatArray | None
    x0: FloatArray | None
    P0: FloatArray | None
    options: Mapping[str, Any]
    vocabulary: Vocabulary

    def estimate(self) -> NoiseCovEstimate:
        """Run the method (see :func:`run_for_tuning`)."""
        return run_for_tuning(
            self.model,
            self.z,
            self.method,
            Q0=self.Q0,
            R0=self.R0,
            structure=self.structure,
            inputs=self.inputs,
            x0=self.x0,
            P0=self.P0,
            options=self.options,
            vocabulary=self.vocabulary,
        )

    def report(
        self,
        estimate: NoiseCovEstimate,
        to_caller: Callable[[FloatArray], FloatArray],
        q_scale: float | None = None,
    ) -> TuningReport:
        """The usable filter of ``estimate`` and the diagnostics on this log."""
        return tuning_report(
            self.model,
            self.z,
            estimate,
            (self.Q0, self.R0),
            to_caller=to_caller,
            inputs=self.inputs,
            x0=self.x0,
            n_samples=self.z.shape[0],
            q_scale=q_scale,
        )
