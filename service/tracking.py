"""A session's tracking state (``tracking``, ``degraded``, ``lost``) from the NIS of recent updates.

One :class:`TrackingMonitor` per :class:`~service.session.RobotSession`, written by its worker
only. Rules (docs/design.md, "Service internals"): the mean NIS per innovation over the last
``nis_window`` updates against the chi2(2q)/q bounds; ``lost`` above 5x the 99 % bound, after
``lost_after_epochs`` epochs with observations of which none was associated, or on a non-finite
estimate; ``degraded`` above the 99 % bound, with a recently capped dt, after a time jump back,
with N_eff below 10 % of the particles, or without input for ``stale_after_s``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np
from scipy.special import chdtri  # imported with the module: a first epoch must not pay for the import

from .options import SessionOptions

__all__ = ["TrackingMonitor", "NisSummary", "tracking_state", "chi2_mean_bound"]


@lru_cache(maxsize=4096)
def chi2_mean_bound(q: int, p: float) -> float:
    """Bound on the mean of q independent chi2(2) values at probability p: the chi2(2q)
    quantile over q (``scipy.special.chdtri(k, 1 - p)`` is ``scipy.stats.chi2.ppf(p, k)`` to
    rounding, without importing ``scipy.stats``, which took ~0.6 s on the worker's first epoch)."""
    return float(chdtri(2 * q, 1.0 - p) / q)


class TrackingMonitor:
    """The NIS window of the last ``nis_window`` updates (see the module docstring)."""

    def __init__(self, options: SessionOptions) -> None:
        self.options = options
        self.clear()

    def clear(self) -> None:
        """Forget the NIS window (a reset)."""
        self._nis_sum: deque[float] = deque(maxlen=self.options.nis_window)  # per update: sum of NIS values
        self._nis_n: deque[int] = deque(maxlen=self.options.nis_window)  # per update: number of values
        self._epochs_unassociated = 0

    def track(self, est: Any, n_obs: int) -> None:
        """Take the NIS of the estimator's last update (``last_nis`` or ``_last_nis``)."""
        nis = getattr(est, "last_nis", None)
        values = nis() if callable(nis) else (nis if nis is not None else getattr(est, "_last_nis", None))
        if values is None:
            return
        # a few values per epoch: Python floats are cheaper than numpy reductions here
        vals = [v for v in np.asarray(values, dtype=np.float64).reshape(-1).tolist() if math.isfinite(v)]
        if vals:
            self._nis_sum.append(sum(vals))  # numpy sums fewer than 8 values in order too
            self._nis_n.append(len(vals))
            self._epochs_unassociated = 0
        elif n_obs:
            self._epochs_unassociated += 1

    def summary(self) -> NisSummary:
        """The NIS window now (the worker publishes it with the status counters)."""
        q = sum(self._nis_n)
        mean = sum(self._nis_sum) / q if q else None
        return NisSummary(mean, chi2_mean_bound(q, 0.99) if q else None, q, self._epochs_unassociated)


class NisSummary(NamedTuple):
    mean: float | None  #: mean NIS per innovation over the window
    bound: float | None  #: its 99 % bound
    q: int  #: innovations in the window
    epochs_unassociated: int  #: consecutive epochs with observations of which none was associated


def tracking_state(
    nis: NisSummary,
    options: SessionOptions,
    *,
    nonfinite: bool,
    last_cap_wall: float | None,
    jump_stamp: int | None,
    n_eff: float | None,
    particles: int,
    last_processed_wall: float | None,
    now: float | None = None,
) -> tuple[str, str]:
    """(state, reason) from the published NIS summary and stream conditions (see the module docstring)."""
    if nonfinite:
        return "lost", "the estimator produced a non-finite pose; reset the session"
    mean, bound, q = nis.mean, nis.bound, nis.q
    if mean is not None and bound is not None and mean > 5.0 * bound:
        return "lost", f"mean NIS {mean:.1f} over {q} innovations is above 5x the 99% bound {bound:.2f}"
    if nis.epochs_unassociated >= options.lost_after_epochs:
        return "lost", f"no observation associated in the last {nis.epochs_unassociated} epochs"
    reasons = []
    if mean is not None and bound is not None and mean > bound:
        reasons.append(f"mean NIS {mean:.2f} over {q} innovations above the 99% bound {bound:.2f}")
    now = time.monotonic() if now is None else now
    if last_cap_wall is not None and now - last_cap_wall < options.stale_after_s:
        reasons.append(f"control gap longer than {options.max_dt_s} s (dt capped)")
    if jump_stamp is not None:
        reasons.append("time jumped back; reset to accept the new timeline")
    if n_eff is not None and n_eff < 0.1 * particles:
        reasons.append(f"N_eff {n_eff:.1f} below 10% of the particles")
    if last_processed_wall is not None and now - last_processed_wall > options.stale_after_s:
        reasons.append(f"no input for {now - last_processed_wall:.1f} s")
    if reasons:
        return "degraded", "; ".join(reasons)
    return "tracking", ""
