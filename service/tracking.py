"""A session's tracking state (``tracking``, ``degraded``, ``lost``) from the NIS of recent updates.

One :class:`TrackingMonitor` per :class:`~service.session.RobotSession`, written by its worker
only. Rules (docs/design.md, "Service internals"; docs/real-data.md, "Divergence signal"): the
mean NIS per innovation over the last ``nis_window`` updates against the chi2(2q)/q bounds;
``lost`` above 5x the 99 % bound, when the window has stayed above its two-sided 99 % chi2 band
for ``nis_window`` consecutive updates (diverged: :mod:`estimators.divergence`, the same rule
``score`` reports), after ``lost_after_epochs`` epochs with observations of which none was
associated, or on a non-finite estimate; ``degraded`` above the 99 % bound, with a recently capped
dt, after a time jump back, with N_eff below 10 % of the particles, or without input for
``stale_after_s``.
"""

from __future__ import annotations

import time
from functools import lru_cache
from typing import Any, NamedTuple

from scipy.special import chdtri  # imported with the module: a first epoch must not pay for the import

from estimators.divergence import DivergenceRule, DivergenceTracker

from .options import SessionOptions

__all__ = ["TrackingMonitor", "NisSummary", "tracking_state", "chi2_mean_bound", "divergence_rule"]


@lru_cache(maxsize=4096)
def chi2_mean_bound(q: int, p: float) -> float:
    """Bound on the mean of q independent chi2(2) values at probability p: the chi2(2q)
    quantile over q (``scipy.special.chdtri(k, 1 - p)`` is ``scipy.stats.chi2.ppf(p, k)`` to
    rounding, without importing ``scipy.stats``, which took ~0.6 s on the worker's first epoch)."""
    return float(chdtri(2 * q, 1.0 - p) / q)


def divergence_rule(options: SessionOptions) -> DivergenceRule:
    """The session's divergence rule: a window of ``nis_window`` updates, above its 99 % band for
    ``nis_window`` consecutive updates."""
    return DivergenceRule(window=options.nis_window, p=0.99, persist=options.nis_window)


class TrackingMonitor:
    """The NIS window of the last ``nis_window`` updates (see the module docstring)."""

    def __init__(self, options: SessionOptions) -> None:
        self.options = options
        self._window = DivergenceTracker(divergence_rule(options))
        self.clear()

    def clear(self) -> None:
        """Forget the NIS window (a reset)."""
        self._window.clear()
        self._epochs_unassociated = 0

    def track(self, est: Any, n_obs: int) -> None:
        """Take the NIS of the estimator's last update (``last_nis`` or ``_last_nis``)."""
        nis = getattr(est, "last_nis", None)
        values = nis() if callable(nis) else (nis if nis is not None else getattr(est, "_last_nis", None))
        if values is None:
            return
        if self._window.add(values):
            self._epochs_unassociated = 0
        elif n_obs:
            self._epochs_unassociated += 1

    def summary(self) -> NisSummary:
        """The NIS window now (the worker publishes it with the status counters)."""
        v = self._window.verdict()
        q = v.q
        return NisSummary(
            v.mean, chi2_mean_bound(q, 0.99) if q else None, q, self._epochs_unassociated, v.run, v.diverged, v.high,
        )


class NisSummary(NamedTuple):
    mean: float | None  #: mean NIS per innovation over the window
    bound: float | None  #: its 99 % bound
    q: int  #: innovations in the window
    epochs_unassociated: int  #: consecutive epochs with observations of which none was associated
    above_band_updates: int = 0  #: consecutive updates whose window was above its two-sided 99 % band
    diverged: bool = False  #: above the band for the rule's ``persist`` updates (estimators.divergence)
    band_high: float | None = None  #: the upper end of that band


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
    if nis.diverged and mean is not None:
        return "lost", (
            f"filter diverged: mean NIS {mean:.2f} over {q} innovations above its 99% chi2 band (upper end "
            f"{nis.band_high:.2f}) for {nis.above_band_updates} consecutive updates"
        )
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
