"""Adapters for filterpy filters and python-control systems (the only modules importing them)."""

__all__ = []
