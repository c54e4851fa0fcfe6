"""Estimator implementations; the public entry points are re-exported by the package."""

__all__ = []
