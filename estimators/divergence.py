"""Divergence signal: the filter's NIS staying out of its chi2 band over a window of updates.

One implementation for the live session (``service/tracking.py``) and for ``score``
(``docs/real-data.md``, "Divergence signal"). Each update with known-landmark innovations gives
``q`` NIS values (2 degrees of freedom each: range and bearing). If the filter is consistent,
the mean NIS per innovation over the last ``window`` updates, ``m = sum(NIS) / Q`` with ``Q``
innovations, is distributed as ``chi2(2Q) / Q``; its band at probability ``p`` is
``[chi2.ppf((1 - p) / 2, 2Q) / Q, chi2.ppf((1 + p) / 2, 2Q) / Q]``.

- a window is *above* the band when ``m`` exceeds the upper end (innovations larger than the
  filter believes: an overconfident or lost filter), *below* when under the lower end
  (declared noise too large), else *inside*;
- the filter is **diverged** while the window has been above the band for ``persist``
  consecutive updates (a single large innovation or a short burst of outliers does not count);
- each NIS value is first clipped at ``clip`` (default the chi2(2) 99.9 % quantile,
  ``-2 ln(0.001)`` = 13.8): one gross measurement outlier (a range metres off gives a NIS of
  hundreds) must not hold a window of 20 updates above its band, while a lost filter, whose
  innovations are large one after the other, still is. Clipping lowers a consistent filter's
  mean NIS by ``2 * 0.001`` (from 2 to 1.998), well inside the band.

Everything here is pure: :func:`nis_band` and :func:`classify` are functions of numbers,
:class:`DivergenceTracker` keeps the window, :func:`divergence_series` replays a whole run's
per-update NIS (``score``) through the same tracker.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import chdtri  # scipy.stats.chi2.ppf without importing scipy.stats (slow first import)

__all__ = [
    "DivergenceRule",
    "DivergenceTracker",
    "WindowVerdict",
    "nis_band",
    "classify",
    "divergence_series",
    "divergence_report",
    "ABOVE",
    "BELOW",
    "INSIDE",
    "EMPTY",
    "CLIP_NIS",
    "clipped_total",
]

ABOVE, BELOW, INSIDE, EMPTY = "above", "below", "inside", "empty"

#: The chi2(2) 99.9 % quantile, -2 ln(0.001): each NIS value is clipped here (module doc).
CLIP_NIS = -2.0 * math.log(0.001)


def clipped_total(values: ArrayLike, clip: float | None = CLIP_NIS) -> tuple[float, int]:
    """(sum, count) of the finite NIS values, each clipped at ``clip`` (None: not clipped)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if clip is not None:
        v = np.minimum(v, clip)
    return float(v.sum()), int(v.size)


@lru_cache(maxsize=8192)
def nis_band(q: int, p: float = 0.99) -> tuple[float, float]:
    """Two-sided band of the mean of ``q`` independent chi2(2) values at probability ``p``.

    ``(chi2.ppf((1 - p) / 2, 2q) / q, chi2.ppf((1 + p) / 2, 2q) / q)``; ``chdtri(k, a)`` is the
    chi2(k) quantile at ``1 - a``.
    """
    if q < 1:
        raise ValueError(f"nis_band: expected q >= 1 innovations, got {q}")
    if not 0.0 < p < 1.0:
        raise ValueError(f"nis_band: expected a probability 0 < p < 1, got {p}")
    k = 2 * int(q)
    a = (1.0 - p) / 2.0
    return float(chdtri(k, 1.0 - a) / q), float(chdtri(k, a) / q)


def classify(nis_sum: float, q: int, p: float = 0.99) -> str:
    """``above``, ``below`` or ``inside`` the band for a window holding ``q`` innovations with NIS
    total ``nis_sum``; ``empty`` when ``q == 0``."""
    if q <= 0:
        return EMPTY
    lo, hi = nis_band(q, p)
    m = nis_sum / q
    return ABOVE if m > hi else (BELOW if m < lo else INSIDE)


@dataclass(frozen=True)
class DivergenceRule:
    """``window`` updates with innovations per window, band probability ``p``, ``persist``
    consecutive updates above the band before the filter counts as diverged."""

    window: int = 20
    p: float = 0.99
    persist: int = 20
    clip: float | None = CLIP_NIS

    def __post_init__(self) -> None:
        if self.window < 1 or self.persist < 1:
            raise ValueError(f"DivergenceRule: expected window >= 1 and persist >= 1, got {self.window}, {self.persist}")
        if not 0.0 < self.p < 1.0:
            raise ValueError(f"DivergenceRule: expected 0 < p < 1, got {self.p}")
        if self.clip is not None and not self.clip > 0.0:
            raise ValueError(f"DivergenceRule: expected clip > 0 or None, got {self.clip}")


class WindowVerdict(NamedTuple):
    """The window after the last update; ``run``: consecutive updates (with innovations) whose
    window was above the band."""

    mean: float | None
    low: float | None
    high: float | None
    q: int
    verdict: str
    run: int
    diverged: bool


class DivergenceTracker:
    """The window of the last ``rule.window`` updates that had finite NIS values."""

    def __init__(self, rule: DivergenceRule | None = None) -> None:
        self.rule = rule or DivergenceRule()
        self.clear()

    def clear(self) -> None:
        self._sums: deque[float] = deque(maxlen=self.rule.window)
        self._counts: deque[int] = deque(maxlen=self.rule.window)
        self._run = 0

    def add(self, values: ArrayLike | None) -> bool:
        """Take one update's NIS values (non-finite ones are left out); False when none was finite
        (the window and the run are unchanged)."""
        if values is None:
            return False
        vals = [v for v in np.asarray(values, dtype=np.float64).reshape(-1).tolist() if math.isfinite(v)]
        c = self.rule.clip
        return self.add_total(sum(vals) if c is None else sum(min(v, c) for v in vals), len(vals))

    def add_total(self, nis_sum: float, count: int) -> bool:
        """Take one update's NIS total over ``count`` finite values (already clipped: :meth:`add`
        clips, a total cannot be); False (nothing changes) when ``count`` is 0 or the total is not finite."""
        if count <= 0 or not math.isfinite(nis_sum):
            return False
        self._sums.append(float(nis_sum))
        self._counts.append(int(count))
        self._run = self._run + 1 if classify(self.nis_sum, self.q, self.rule.p) == ABOVE else 0
        return True

    @property
    def nis_sum(self) -> float:
        return sum(self._sums)

    @property
    def q(self) -> int:
        return sum(self._counts)

    def verdict(self) -> WindowVerdict:
        q = self.q
        if q == 0:
            return WindowVerdict(None, None, None, 0, EMPTY, 0, False)
        lo, hi = nis_band(q, self.rule.p)
        s = self.nis_sum
        return WindowVerdict(s / q, lo, hi, q, classify(s, q, self.rule.p), self._run, self._run >= self.rule.persist)


def divergence_series(
    nis_sums: ArrayLike, nis_counts: ArrayLike, rule: DivergenceRule | None = None
) -> dict[str, NDArray[Any]]:
    """Replay per-update NIS totals and counts (one entry per update; count 0 = no innovation)
    through :class:`DivergenceTracker`. The totals are taken as given: a recorder clips each value
    at the rule's ``clip`` before summing (``service.score_types.EpochRecorder`` does). Returns arrays per update: ``mean``, ``low``, ``high``
    (NaN while the window is empty), ``above``, ``below``, ``diverged`` (bool)."""
    s = np.asarray(nis_sums, dtype=np.float64).reshape(-1)
    n = np.asarray(nis_counts, dtype=np.int64).reshape(-1)
    if s.shape != n.shape:
        raise ValueError(f"divergence_series: expected as many NIS totals as counts, got {s.shape[0]} and {n.shape[0]}")
    tr = DivergenceTracker(rule)
    e = s.shape[0]
    out = {k: np.full(e, np.nan) for k in ("mean", "low", "high")}
    flags = {k: np.zeros(e, dtype=bool) for k in ("above", "below", "diverged")}
    for i in range(e):
        tr.add_total(float(s[i]), int(n[i]))
        v = tr.verdict()
        if v.q:
            out["mean"][i], out["low"][i], out["high"][i] = v.mean, v.low, v.high
            flags["above"][i] = v.verdict == ABOVE
            flags["below"][i] = v.verdict == BELOW
            flags["diverged"][i] = v.diverged
    return {**out, **flags}


def _spans(flag: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, end) index ranges where ``flag`` is True."""
    if not flag.any():
        return []
    d = np.diff(np.concatenate(([0], flag.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def divergence_report(
    nis_sums: ArrayLike,
    nis_counts: ArrayLike,
    stamps_ns: ArrayLike,
    start_stamp_ns: int,
    rule: DivergenceRule | None = None,
) -> dict[str, Any]:
    """JSON-ready summary of :func:`divergence_series` over a run (``score``'s ``divergence``).

    Keys: ``rule`` {window, p, persist}; ``updates_with_innovations``; ``fraction_above``,
    ``fraction_below`` (of the updates with a non-empty window); ``diverged`` (bool);
    ``first_divergence_s`` (seconds from the start, None if never); ``diverged_fraction``;
    ``spans`` (up to 20 [start_s, end_s] intervals of divergence); ``mean_nis`` (over the run).
    """
    r = rule or DivergenceRule()
    s = np.asarray(nis_sums, dtype=np.float64).reshape(-1)
    n = np.asarray(nis_counts, dtype=np.int64).reshape(-1)
    t = (np.asarray(stamps_ns, dtype=np.int64).reshape(-1) - int(start_stamp_ns)) * 1e-9
    if t.shape != s.shape:
        raise ValueError(f"divergence_report: expected one stamp per update, got {t.shape[0]} stamps for {s.shape[0]} updates")
    ser = divergence_series(s, n, r)
    has = np.isfinite(ser["mean"])
    k = int(has.sum())
    spans = _spans(ser["diverged"])
    ok = (n > 0) & np.isfinite(s)
    total_q = int(n[ok].sum())
    return {
        "rule": {"window": r.window, "p": r.p, "persist": r.persist, "clip": r.clip},
        "updates_with_innovations": int(ok.sum()),
        "innovations": total_q,
        "mean_nis": float(s[ok].sum() / total_q) if total_q else None,
        "fraction_above": float(ser["above"][has].mean()) if k else None,
        "fraction_below": float(ser["below"][has].mean()) if k else None,
        "diverged": bool(spans),
        "diverged_fraction": float(ser["diverged"][has].mean()) if k else None,
        "first_divergence_s": float(t[spans[0][0]]) if spans else None,
        "spans": [[round(float(t[a]), 3), round(float(t[b - 1]), 3)] for a, b in spans[:20]],
    }
