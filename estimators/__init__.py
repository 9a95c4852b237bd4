"""Pure numpy/scipy/numba estimation math: models, linearisations, particle core, estimators.

No I/O lives here. See ``docs/design.md`` for the interfaces.
"""
