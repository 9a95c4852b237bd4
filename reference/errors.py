"""Typed errors of the reference layer."""

from __future__ import annotations

__all__ = ["ReferenceInputError", "ReferenceSolveError", "MetricInputError"]


class ReferenceInputError(ValueError):
    """The data handed to the reference (sequence, association, initial guess) is not what was expected."""


class ReferenceSolveError(RuntimeError):
    """GTSAM failed to optimise or to compute marginals of the reference graph."""


class MetricInputError(ValueError):
    """Arrays handed to a metric have the wrong shape, are degenerate, or a covariance is not positive definite."""
