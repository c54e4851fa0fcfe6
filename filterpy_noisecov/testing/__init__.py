"""Testing helpers for downstream projects (Hypothesis strategies live in ``strategies``)."""

__all__ = []
