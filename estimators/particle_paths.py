"""One particle's path back-tracked through the ancestry history, cheaply when asked again and again.

``best_path`` (docs/design.md, ``Estimate.path``) walks the history of a
:class:`~estimators.particles.ParticleSet` from its newest row to row 0: ``path[t] =
hist_poses[t, j_t]``, ``j_{t-1} = hist_parent[t, j_t]``. The walk is a chain of dependent loads, one
history row each: with a live session's 10,000 rows that are no longer in the CPU caches it is
most of the map publication (docs/live-performance.md). Ancestries coalesce a few resamplings
back, so two walks asked a few updates apart soon reach the same ``(row, particle)``; from there
down both paths are the same (rows ``0..t`` of the path depend only on ``j_t`` and on history rows
``0..t``).

:class:`PathCache` keeps the last walk (its particle index ``anc[t]`` and pose ``path[t]`` at every
row): :func:`best_path` walks back only until it meets it, and copies the rest. Exactly the values
of the full walk (:func:`best_path_full`, the reference; tested), provided rows are only appended:
code that writes a stored row (``estimators.resample_move`` rewrites its window) calls
:func:`history_rewritten` with the first row it wrote, and ``particles.record_history`` calls
:func:`forget_paths` when a bounded history drops its oldest rows. A copied particle set
(``copy.deepcopy``: the session's checkpoints) copies its cache along, still consistent.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from . import _particle_kernels as pk

if TYPE_CHECKING:  # pragma: no cover
    from .particles import ParticleSet

__all__ = ["PathCache", "best_index", "best_path", "best_path_full", "history_rewritten", "forget_paths"]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass
class PathCache:
    """The last back-tracked path: ``anc[t]`` the particle at row ``t``, ``path[t]`` its pose, valid for
    ``t < n`` (rows the history has not rewritten since); ``start`` the history's ``hist_start`` then;
    ``walked`` the history rows the last walk read."""

    anc: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    path: Array = field(default_factory=lambda: np.zeros((0, 3)))
    n: int = 0
    start: int = 0
    walked: int = 0


def best_index(ps: ParticleSet) -> int:
    """Index of the highest-weight particle (first on ties)."""
    return int(np.argmax(ps.log_weights))


def best_path(ps: ParticleSet, i: int | None = None) -> tuple[Array, IntArray]:
    """Back-track particle ``i``'s path over the recorded updates: ``(path (P, 3), update index (P,))``
    (update indices start at ``ps.hist_start``: 0 unless a bounded history dropped rows).

    The same values as :func:`best_path_full`; walks only the rows down to where the previous call's
    path joins (see the module docstring). The path returned is a copy the caller owns.
    """
    if i is None:
        i = best_index(ps)
    h = ps.n_hist
    idx = np.arange(ps.hist_start, ps.hist_start + h, dtype=np.int64)
    c = ps.path_cache
    if h == 0:
        c.walked = 0
        return np.empty((0, 3)), idx
    if c.start != ps.hist_start:
        c.n, c.start = 0, ps.hist_start
    if c.anc.shape[0] < h:
        cap = min(max(h, 2 * c.anc.shape[0], 16), max(h, ps.hist_poses.shape[0]))  # at most the history's rows
        anc, path = np.zeros(cap, dtype=np.int64), np.zeros((cap, 3))
        anc[: c.n], path[: c.n] = c.anc[: c.n], c.path[: c.n]
        c.anc, c.path = anc, path
    c.walked = pk.back_track_cached(ps.hist_poses, ps.hist_parent, h, int(ps.pending_parent[i]), c.anc, c.path,
                                    min(c.n, h))  # fmt: skip
    c.n = h
    return c.path[:h].copy(), idx


def best_path_full(ps: ParticleSet, i: int | None = None) -> tuple[Array, IntArray]:
    """:func:`best_path` walking every row (no cache: the reference)."""
    if i is None:
        i = best_index(ps)
    h = ps.n_hist
    path = np.empty((h, 3))
    if h:
        pk.back_track(ps.hist_poses, ps.hist_parent, h, int(ps.pending_parent[i]), path)  # compiled walk
    return path, np.arange(ps.hist_start, ps.hist_start + h, dtype=np.int64)


def history_rewritten(ps: ParticleSet, first_row: int) -> None:
    """Rows ``first_row`` on of ``ps.hist_poses``/``hist_parent`` were written: the cached path holds
    below them only."""
    c = ps.path_cache
    c.n = max(0, min(c.n, int(first_row)))


def forget_paths(ps: ParticleSet) -> None:
    """The history's rows moved (a bounded history dropped its oldest half): nothing cached holds."""
    ps.path_cache.n = 0
