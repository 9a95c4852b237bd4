"""Typed errors of the reference layer."""

from __future__ import annotations

__all__ = ["ReferenceInputError", "ReferenceSolveError"]


class ReferenceInputError(ValueError):
    """The data handed to the reference (sequence, association, initial guess) is not what was expected."""


class ReferenceSolveError(RuntimeError):
    """GTSAM failed to optimise or to compute marginals of the reference graph."""
