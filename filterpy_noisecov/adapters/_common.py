"""The estimation step the filterpy and python-control adapters (and the CLI) share."""

from __future__ import annotations

from .._identifiability import Hint, Vocabulary, counting_bound, describe_unidentifiable
from .._linalg import FloatArray
from .._model import LinearModel, NoiseStructure
from .._result import NoiseCovEstimate
from ..estimators.cm import estimate_cm
from ..estimators.threeom import estimate_threeom
from ..exceptions import IdentifiabilityError, ModelError

__all__ = ["run_estimator"]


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


def run_estimator(
    model: LinearModel,
    z: FloatArray,
    method: str,
    Q0: FloatArray,
    R0: FloatArray,
    *,
    inputs: FloatArray | None,
    x0: FloatArray | None,
    P0: FloatArray | None,
    structure: NoiseStructure,
    max_iterations: int,
    tolerance: float,
    n_lags: int | None,
    burn_in: int | None,
    constraint: str,
    vocabulary: Vocabulary,
) -> NoiseCovEstimate:
    """The adapters' estimation step: refined CM or one 3-OM pass from (Q0, R0).

    An :class:`IdentifiabilityError` is re-raised with its fixes spelled in
    ``vocabulary`` (the adapter's own options).
    """
    if method == "cm":
        try:
            return estimate_cm(
                model,
                z,
                Q0=Q0,
                R0=R0,
                inputs=inputs,
                x0=x0,
                structure=structure,
                n_lags=n_lags,
                burn_in=burn_in,
                constraint=constraint,  # type: ignore[arg-type]
                refine=True,
                max_iterations=max_iterations,
                tolerance=tolerance,
            )
        except IdentifiabilityError as exc:
            raise reworded(exc, vocabulary) from exc
    if method == "threeom":
        return estimate_threeom(
            model, z, Q0=Q0, R0=R0, x0=x0, P0=P0, inputs=inputs, structure=structure
        )
    raise ModelError(f"method must be 'cm' or 'threeom', got {method!r}.")
