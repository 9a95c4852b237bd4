"""The equivariant time update: one canonical particle per control instead of M (docs/equivariant.md).

Between two observation epochs every particle's Gaussian time update (SOFastSLAM's DD2,
FastSLAM 2.0's EKF accumulation) starts from a zero pose covariance, and the motion models
(``bicycle``, ``unicycle``, ``odometry``, ``acfr``) are SE(2)-equivariant:
``f(T_i x, u) = T_i f(x, u)`` with ``T_i x = A_i x + p_i``, ``A_i = blkdiag(R(theta_i), 1)``.
So the update of all particles is the update of one canonical particle that starts at the origin
with a zero covariance (O(1) per control), mapped to particle ``i`` when its state is needed:

- mean ``p_i (+) m_c`` = ``(x_i + R(theta_i) m_c[:2], wrap(theta_i + m_c[2]))``;
- square root ``A_i S_c``, triangularised when handed on (DD2), or covariance ``A_i P_c A_i^T`` (EKF);
- weighted mean pose (paper eq. 39) ``sum w_i p_i + (sum w_i R(theta_i)) m_c`` and the circular
  mean of the headings turned by ``m_c[2]``: O(1) per control from four sums taken at the epoch.

:class:`EquivariantTimeUpdate` is a mixin for :class:`estimators.base.ParticleEstimator`
subclasses. It turns ``ps`` into a property: reading it (an update, a live query, ``estimate``)
first writes the mapped state into the particle arrays, so every reader sees the particles as
the per-particle update would hold them; the canonical interval goes on unchanged, so a query
never changes a run. Writing ``ps`` (``reset``) or an epoch with observations ends the interval;
the next control starts a new one from the arrays as they are then (so in-place edits of the
arrays *between* an epoch and the next control are honoured; edits in the middle of an
interval are overwritten by the next read).

Fallback (automatic, counted in :meth:`EquivariantTimeUpdate.time_update_info`): an interval runs
per particle when the motion model is not known to be equivariant, when the estimator's own
update is not shared between particles (FastSLAM 2.0 with ``predict_noise``), or when some
particle's pose covariance is not zero at its start (e.g. an epoch whose observations were all
rejected for that particle, or a prior covariance put into the arrays by hand).
``options={"time_update": "per-particle"}`` always runs per particle (today's update).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import kernels as kn
from . import particles as pc
from ._equivariant_maps import any_nonzero, map_cov, map_cov_numpy, map_sqrt, map_sqrt_numpy

__all__ = [
    "EQUIVARIANT_MODELS",
    "TIME_UPDATES",
    "time_update_option",
    "Interval",
    "EquivariantTimeUpdate",
    "map_sqrt",
    "map_cov",
    "map_sqrt_numpy",
    "map_cov_numpy",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Motion models with ``f(T x, u) = T f(x, u)`` for every planar rigid motion ``T`` (docs/equivariant.md).
EQUIVARIANT_MODELS = frozenset({"bicycle", "unicycle", "odometry", "acfr"})
#: Values of ``FilterConfig.options["time_update"]``; the first is the default.
TIME_UPDATES = ("equivariant", "per-particle")


def time_update_option(options: Mapping[str, Any]) -> str:
    """``options["time_update"]`` checked (default ``"equivariant"``)."""
    v = options.get("time_update", TIME_UPDATES[0])
    if v not in TIME_UPDATES:
        raise ValueError(f"options['time_update'] must be one of {list(TIME_UPDATES)}, got {v!r}")
    return str(v)


# --------------------------------------------------------------------------------------------
# the interval and the mixin
# --------------------------------------------------------------------------------------------


@dataclass
class Interval:
    """One epoch-to-epoch interval: the particles at its start and the canonical particle now.

    ``mean`` (1, 3) and ``spread`` (1, 3, 3) are the canonical particle's pose and its square root
    (DD2) or covariance (EKF), in the arrays the per-particle update takes; ``sums`` the weighted
    sums of the anchors (normalised ``sum w x``, ``sum w y``, ``sum w cos``, ``sum w sin``, from
    ``kernels.weighted_pose_sums``); ``stale`` whether the particle arrays lag behind.
    """

    anchors: Array
    sums: tuple[float, float, float, float]
    mean: Array
    spread: Array
    stale: bool = False

    def mean_pose(self) -> Array:
        """Weighted mean pose of the mapped particles (eq. 39) in O(1)."""
        wx, wy, c, s = self.sums
        m0, m1, m2 = self.mean[0].tolist()
        cd, sd = math.cos(m2), math.sin(m2)
        return np.array([wx + c * m0 - s * m1, wy + s * m0 + c * m1, math.atan2(s * cd + c * sd, c * cd - s * sd)])


#: ``step(poses (n, 3), spread (n, 3, 3), control, dt) -> (poses, spread)``: the per-particle update.
Step = Callable[[Array, Array, Array, float], tuple[Array, Array]]


class EquivariantTimeUpdate:
    """Mixin: the equivariant time update for a :class:`~estimators.base.ParticleEstimator` subclass.

    The subclass sets ``_spread_key`` (``ps.extra`` key of the per-particle square root or
    covariance) and ``_spread_is_cov``, implements :meth:`_step` (its per-particle time update on
    arrays of any leading size, in place or not) and calls :meth:`_time_update` from ``predict``
    and :meth:`_end_epoch` at the end of ``update``; :meth:`_equivariance_blocker` may add reasons.
    The numba backend maps with the compiled kernels, the numpy backend with their references.
    """

    _spread_key: str = "pose_sqrt"
    _spread_is_cov: bool = False
    config: Any

    # -- the particle arrays, brought up to date when read ---------------------------------------

    @property
    def ps(self) -> pc.ParticleSet:
        d = self.__dict__
        d["_sums"] = None  # the reader may edit the arrays: the epoch sums of mean_pose are void
        iv = d.get("_iv")
        if iv is not None and iv.stale:
            self._materialise(iv)
        return d["_ps"]

    @ps.setter
    def ps(self, value: pc.ParticleSet) -> None:
        self.__dict__["_ps"] = value
        self.__dict__["_iv"] = None
        self.__dict__["_pending"] = True
        self.__dict__["_sums"] = None

    def _eq_numba(self) -> bool:
        return str(self.config.options.get("backend", "numba")) == "numba"

    def _materialise(self, iv: Interval) -> None:
        ps = self.__dict__["_ps"]
        key = self._spread_key
        if self._eq_numba():
            kern = map_cov if self._spread_is_cov else map_sqrt
            kern(iv.anchors, iv.mean[0], iv.spread[0], ps.poses, ps.extra[key])
        else:
            fn = map_cov_numpy if self._spread_is_cov else map_sqrt_numpy
            ps.poses, ps.extra[key] = fn(iv.anchors, iv.mean[0], iv.spread[0])
        iv.stale = False

    # -- what subclasses provide ------------------------------------------------------------------

    def _step(self, poses: Array, spread: Array, control: Array, dt: float) -> tuple[Array, Array]:
        """The per-particle time update of ``poses`` (n, 3) and ``spread`` (n, 3, 3)."""
        raise NotImplementedError

    def _equivariance_blocker(self) -> str | None:
        """Why this estimator's update cannot be shared between particles (None: it can)."""
        if time_update_option(self.config.options) != "equivariant":
            return "per-particle requested"
        if self.config.motion_model not in EQUIVARIANT_MODELS:
            return f"motion model {self.config.motion_model!r} is not known to be SE(2)-equivariant"
        return None

    # -- driving it ------------------------------------------------------------------------------

    def _eq_counts(self) -> dict[str, Any]:
        d = self.__dict__
        if "_eq_stats" not in d:
            d["_eq_stats"] = {"equivariant_intervals": 0, "per_particle_intervals": 0, "fallbacks": {}}
        return d["_eq_stats"]

    def _begin(self) -> None:
        d = self.__dict__
        d["_pending"] = False
        sums = d.get("_sums")
        d["_sums"] = None
        stats = self._eq_counts()
        if "_blocker" not in d:  # the configuration is fixed: ask once
            d["_blocker"] = self._equivariance_blocker()
        reason = d["_blocker"]
        ps = d["_ps"]
        if reason is None and any_nonzero(ps.extra[self._spread_key]):
            reason = "a particle's pose covariance was not zero at the start of the interval"
        if reason is not None:
            stats["per_particle_intervals"] += 1
            if time_update_option(self.config.options) != "equivariant":
                return
            if reason not in stats["fallbacks"]:
                log.info("%s: per-particle time update (%s)", type(self).__name__, reason)
            stats["fallbacks"][reason] = stats["fallbacks"].get(reason, 0) + 1
            return
        stats["equivariant_intervals"] += 1
        wx, wy, ss, sc, sw = sums if sums is not None else kn.weighted_pose_sums(ps.poses, ps.log_weights)
        d["_iv"] = Interval(
            anchors=ps.poses.copy(), sums=(wx, wy, sc / sw, ss / sw), mean=np.zeros((1, 3)), spread=np.zeros((1, 3, 3))
        )

    def _time_update(self, control: Array, dt: float) -> None:
        """One control: the canonical particle if an interval is open (or can open), else every particle."""
        d = self.__dict__
        if d["_pending"]:
            self._begin()
        iv = d["_iv"]
        if iv is not None:
            iv.mean, iv.spread = self._step(iv.mean, iv.spread, control, dt)
            iv.stale = True
            return
        ps = d["_ps"]
        key = self._spread_key
        ps.poses, ps.extra[key] = self._step(ps.poses, ps.extra[key], control, dt)

    def _opens_interval(self, dt: float) -> bool:
        """Whether ``predict(control, dt)`` runs :meth:`_time_update` (and so opens a pending interval)."""
        return True

    def _run_controls(self, iv: Interval, controls: Array, dts: Array, out: Array) -> bool:
        """The subclass's compiled run of controls on the canonical particle (``_interval_kernels``), the
        mean pose after each into ``out``; ``False`` (nothing done) when it has none for this case."""
        return False

    def predict_many(self, controls: Array, dts: Array, out: Array) -> None:
        """``for k: predict(controls[k], dts[k]); out[k] = mean_pose()``, the same numbers; inside an equivariant
        interval one compiled call for the whole run (docs/equivariant.md, "Controls in one call")."""
        d = self.__dict__
        n = len(dts)
        k = 0
        while k < n:
            iv = d.get("_iv")
            if iv is None and d["_pending"] and self._opens_interval(float(dts[k])):
                self._begin()
                iv = d.get("_iv")
                if iv is None:  # the fallback: this interval runs per particle
                    break
            if iv is not None:
                c = np.ascontiguousarray(controls[k:], dtype=np.float64)
                t = np.ascontiguousarray(dts[k:], dtype=np.float64)
                o = out[k:]
                if o.dtype == np.float64 and o.flags.c_contiguous and self._run_controls(iv, c, t, o):
                    iv.stale = True
                    return
                break
            self.predict(controls[k], float(dts[k]))
            out[k] = self.mean_pose()
            k += 1
        for j in range(k, n):
            self.predict(controls[j], float(dts[j]))
            out[j] = self.mean_pose()

    def _end_epoch(self, observed: bool) -> None:
        """After an update: an epoch with observations ends the interval (the arrays are current)."""
        if observed:
            if self.__dict__.get("_iv") is not None:
                self.ps  # noqa: B018 - materialise (already done by the update's reads)
            self.__dict__["_iv"] = None
            self.__dict__["_pending"] = True

    def mean_pose(self) -> Array:
        """Weighted mean pose (eq. 39): O(1) inside an equivariant interval, else over the particles (after an
        epoch that pass also gives the next interval's epoch sums, kept until ``ps`` is read or set)."""
        d = self.__dict__
        iv = d.get("_iv")
        if iv is not None:
            return iv.mean_pose()
        ps = d["_ps"]
        sums = kn.weighted_pose_sums(ps.poses, ps.log_weights)  # == pc.mean_pose's pass
        if d["_pending"]:
            d["_sums"] = sums  # the next interval starts from these particles: its epoch sums
        return np.array([sums[0], sums[1], math.atan2(sums[2], sums[3])])

    def time_update_info(self) -> dict[str, Any]:
        """The time update asked for and what ran: interval counts and the fallback reasons (run metadata)."""
        stats = self._eq_counts()
        return {
            "time_update": time_update_option(self.config.options),
            "equivariant_intervals": int(stats["equivariant_intervals"]),
            "per_particle_intervals": int(stats["per_particle_intervals"]),
            "fallbacks": dict(stats["fallbacks"]),
        }
