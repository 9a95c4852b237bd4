"""SOFastSLAM with a per-lineage smoothing step at loop closures: an opt-in remedy for path degeneracy.

docs/pareto.md ("Lineage smoothing") gives the reason and the measurements. The filter is the paper's SOFastSLAM
(estimators/sofastslam.py, eqs. 9-38) between smoothings. Alongside it this estimator keeps, per epoch with
observations, what a batch smoother of the surviving lineage needs:

- the interval's relative motion and its covariance: the canonical particle's mean ``m_c`` and ``S_c S_c^T``
  of the equivariant DD2 time update (docs/equivariant.md; particle-independent, so one per epoch);
- the epoch's observations and their landmark ids (known association).

When an epoch re-observes a landmark unseen for more than ``gap_s`` seconds (a loop closure) and at least
``min_interval_s`` seconds have passed since the last smoothing, or ``period_s`` seconds have passed since it,
the batch problem over the lineage (the epoch poses, the between-factors ``(m_c, S_c S_c^T)``, the range-bearing
factors with the declared sensor noise, the prior on the first pose; docs/pareto.md eq. S1) is solved by sparse
Gauss-Newton (estimators/lineage_smoothing.py), initialised from the previous solution, the filter's mean poses
after the newer epochs and the best particle's map. The particle set is then re-seeded from the solution: every
particle's landmarks are the solution's, each with the inverse of its 2x2 information block as covariance (the
landmark given the whole path, what a FastSLAM landmark EKF is conditioned on); each particle's current pose is
drawn from the solution's 3x3 marginal of the current pose, the draws centred on the solution; equal weights.
The best particle's stored path is corrected to the solution (each segment of epochs without observations moved
rigidly with the epoch before it) and every particle descends from it.

Options: ``gap_s`` (seconds, > 0, default :data:`DEFAULT_GAP_S`), ``min_interval_s`` (seconds >= 0 between
smoothings at loop closures, default :data:`DEFAULT_MIN_INTERVAL_S`), ``period_s`` (seconds > 0: an epoch that
long after the last smoothing smooths without a loop closure, default :data:`DEFAULT_PERIOD_S`; the measurements
found the first lap's drift, between loop closures, the larger part of the error), ``max_iterations``
(Gauss-Newton steps per smoothing, default :data:`DEFAULT_MAX_ITERATIONS`), and SOFastSLAM's own. ``gap_s`` and
``period_s`` both ``inf`` never smooth: plain SOFastSLAM number for number. Smoothing needs
known association: after an epoch without ids the estimator runs as plain SOFastSLAM (logged once).
:meth:`SOFastSLAMSmooth.smoothing_info` (also under ``"lineage_smoothing"`` in ``time_update_info()``, which
``score`` reports) counts the smoothings and their CPU seconds. The re-seed's random numbers (one
``standard_normal((M, 3))`` per smoothing) come from the injected Generator. Registered as
``sofastslam-smooth``; the paper's ``sofastslam`` stays the default.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import particles as pc
from .angles import wrap
from .base import FilterConfig
from .lineage_smoothing import LineageProblem, Solution, relative_pose, solve
from .models import observe_inverse
from .particle_paths import history_rewritten
from .sofastslam import SOFastSLAM

__all__ = ["SOFastSLAMSmooth", "DEFAULT_GAP_S", "DEFAULT_MIN_INTERVAL_S", "DEFAULT_PERIOD_S", "DEFAULT_MAX_ITERATIONS",
           "compose"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

# The defaults are the setting measured best for its CPU on the paper's world (docs/pareto.md, "Lineage smoothing").
#: A landmark unseen for longer than this (seconds) and observed again is a loop closure.
DEFAULT_GAP_S = 1.0
#: Seconds at least between two smoothings (so the second loop does not smooth every epoch).
DEFAULT_MIN_INTERVAL_S = 5.0
#: Seconds after which an epoch smooths even without a loop closure (inf: only at loop closures).
DEFAULT_PERIOD_S = 5.0
#: Gauss-Newton steps per smoothing at most (each from the last solution, so one or two suffice).
DEFAULT_MAX_ITERATIONS = 2


def compose(a: Array, d: Array) -> Array:
    """``a (+) d`` for pose arrays (..., 3): ``(p_a + R(theta_a) d[:2], wrap(theta_a + d[2]))``."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([a[..., 0] + c * d[..., 0] - s * d[..., 1], a[..., 1] + s * d[..., 0] + c * d[..., 1],
                     wrap(a[..., 2] + d[..., 2])], axis=-1)  # fmt: skip


def _seconds(key: str, v: Any, positive: bool) -> float:
    """``v`` as seconds; ``ValueError`` naming the option ``key`` unless a number (> 0 or >= 0; inf allowed)."""
    ok = not isinstance(v, bool) and isinstance(v, (int, float, np.integer, np.floating)) and not math.isnan(float(v))
    if not ok or (float(v) <= 0.0 if positive else float(v) < 0.0):
        raise ValueError(f"option {key!r}: expected a number of seconds {'> 0' if positive else '>= 0'} "
                         f"(inf allowed), got {v!r}")  # fmt: skip
    return float(v)


class _Grow:
    """A growable array (rows appended; capacity doubles): the epoch log, cheap for a session's checkpoint."""

    def __init__(self, shape: tuple[int, ...], dtype: Any = np.float64) -> None:
        self.a = np.zeros((16, *shape), dtype=dtype)
        self.n = 0

    def extend(self, rows: np.ndarray) -> None:
        k = rows.shape[0]
        if self.n + k > self.a.shape[0]:
            new = np.zeros((max(2 * self.a.shape[0], self.n + k), *self.a.shape[1:]), dtype=self.a.dtype)
            new[: self.n] = self.a[: self.n]
            self.a = new
        self.a[self.n : self.n + k] = rows
        self.n += k

    @property
    def view(self) -> np.ndarray:
        return self.a[: self.n]


class SOFastSLAMSmooth(SOFastSLAM):
    """SOFastSLAM + lineage smoothing at loop closures (module docstring); ``options={"gap_s": ...}``."""

    name = "sofastslam-smooth"

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        opts = dict(config.options)
        self.gap_s = _seconds("gap_s", opts.get("gap_s", DEFAULT_GAP_S), True)
        self.min_interval_s = _seconds("min_interval_s", opts.get("min_interval_s", DEFAULT_MIN_INTERVAL_S), False)
        self.period_s = _seconds("period_s", opts.get("period_s", DEFAULT_PERIOD_S), True)
        it = opts.get("max_iterations", DEFAULT_MAX_ITERATIONS)
        if isinstance(it, bool) or not isinstance(it, (int, np.integer)) or it < 1:
            raise ValueError(f"option 'max_iterations': expected an integer >= 1, got {it!r}")
        self.max_iterations = int(it)
        super().__init__(config, rng)
        self._reset_log(None)

    # -- the epoch log -----------------------------------------------------------------------------

    def _reset_log(self, pose: Array | None) -> None:
        d = self.__dict__
        d["_x0"] = np.array(self.config.initial_pose if pose is None else pose, dtype=np.float64).reshape(3)
        d["_t"] = 0.0
        d["_bmean"], d["_bcov"], d["_row"], d["_xhat"] = _Grow((3,)), _Grow((3, 3)), _Grow((), np.int64), _Grow((3,))
        d["_oep"], d["_oid"], d["_oz"] = _Grow((), np.int64), _Grow((), np.int64), _Grow((2,))
        d["_ctl"] = []  # controls since the last epoch with observations (only for a per-particle interval)
        d["_seen"] = {}  # landmark id -> seconds when last observed
        d["_last_smooth"] = -math.inf
        d["_smoothable"] = True
        d["_sol"] = np.zeros((0, 3))  # the last solution's poses (the next one starts from them)
        d["_info"] = {"smoothings": 0, "cpu_s": 0.0, "iterations": 0, "not_converged": 0}

    def reset(self, pose: Array | None = None) -> None:
        super().reset(pose)
        self._reset_log(pose)

    def predict(self, control: Array, dt: float) -> None:
        d = self.__dict__
        if not d.get("_in_many", False):
            d["_t"] += max(float(dt), 0.0)
            d["_ctl"].append((np.array(control, dtype=np.float64, copy=True), float(dt)))
        super().predict(control, dt)

    def predict_many(self, controls: Array, dts: Array, out: Array) -> None:
        d = self.__dict__
        t = np.asarray(dts, dtype=np.float64)
        acc = d["_t"]
        for v in t.tolist():  # added one by one, as predict does: live and offline runs batch controls differently
            acc += max(v, 0.0)
        d["_t"] = acc
        d["_ctl"].append((np.array(controls, dtype=np.float64, copy=True), t.copy()))
        d["_in_many"] = True  # the mixin's per-control fallback calls predict: recorded here already
        try:
            super().predict_many(controls, dts, out)
        finally:
            d["_in_many"] = False

    def _interval_motion(self) -> tuple[Array, Array]:
        """The relative motion since the last epoch with observations and its covariance (docs/equivariant.md):
        the open equivariant interval's canonical particle, else the DD2 of one particle from the origin."""
        iv = self.__dict__.get("_iv")
        if iv is not None:
            s = iv.spread[0]
            return iv.mean[0].copy(), s @ s.T
        x, sx = np.zeros((1, 3)), np.zeros((1, 3, 3))
        for c, dt in self.__dict__["_ctl"]:
            cs = np.atleast_2d(c) if np.ndim(dt) else np.asarray(c)[None]
            for cc, tt in zip(cs, np.atleast_1d(dt)):
                if not (float(tt) <= 0.0 and self.config.motion_model != "odometry"):  # predict's rule
                    x, sx = self._step(x, sx, np.asarray(cc, dtype=np.float64), float(tt))
        return x[0].copy(), sx[0] @ sx[0].T

    def update(self, z: Array, ids: NDArray[np.int64] | None) -> None:
        """SOFastSLAM's update; for an epoch with observations, its factors logged and, at a loop closure, the smoothing."""
        zc = np.asarray(z, dtype=np.float64).reshape(-1, 2)
        if zc.shape[0] == 0:
            super().update(z, ids)
            return
        d = self.__dict__
        mean, cov = self._interval_motion()
        super().update(z, ids)
        d["_ctl"] = []
        ps = self.ps
        d["_bmean"].extend(mean[None])
        d["_bcov"].extend(cov[None])
        d["_row"].extend(np.array([ps.hist_start + ps.n_hist - 1], dtype=np.int64))
        d["_xhat"].extend(pc.mean_pose(ps)[None])
        known = ids is not None and len(ids) == zc.shape[0] and self.use_known(ids)
        if not known:
            if d["_smoothable"]:
                log.info("sofastslam-smooth: an epoch without landmark ids; no more smoothing (known association needed)")
            d["_smoothable"] = False
            return
        ida = np.asarray(ids, dtype=np.int64).reshape(-1)
        e = d["_bmean"].n  # this epoch's pose index (pose 0 is the start)
        d["_oep"].extend(np.full(ida.size, e, dtype=np.int64))
        d["_oid"].extend(ida)
        d["_oz"].extend(zc)
        t, seen = d["_t"], d["_seen"]
        closure = any(t - seen[i] > self.gap_s for i in ida.tolist() if i in seen)
        for i in ida.tolist():
            seen[i] = t
        since = t - d["_last_smooth"]
        periodic = t - max(d["_last_smooth"], 0.0) >= self.period_s  # the period counts from the start
        if d["_smoothable"] and ((closure and since >= self.min_interval_s) or periodic):
            c0 = time.process_time()
            self._smooth()
            d["_info"]["cpu_s"] += time.process_time() - c0
            d["_last_smooth"] = t

    # -- the smoothing step --------------------------------------------------------------------------

    def _initial_guess(self, ps: pc.ParticleSet, best: int, uid: NDArray[np.int64]) -> tuple[Array, Array]:
        """Poses: the last solution where it reaches, then the filter's mean pose after each epoch (logged: the
        path history of a live session is bounded); landmarks: the best particle's map (every particle has every
        observed id under known association)."""
        d = self.__dict__
        n = d["_bmean"].n
        x = np.zeros((n + 1, 3))
        x[0] = d["_x0"]
        sol = d["_sol"]
        k = max(1, min(sol.shape[0], n + 1))  # poses 1 .. k-1 from the last solution
        x[1:k] = sol[1:k]
        x[k:] = d["_xhat"].view[k - 1 :]
        ids, lms, _ = pc.particle_map(ps, best)
        lm = np.zeros((uid.size, 2))
        pos = {int(i): k for k, i in enumerate(np.asarray(ids).tolist())}
        oid, oep, oz = d["_oid"].view, d["_oep"].view, d["_oz"].view
        for k, i in enumerate(uid.tolist()):
            if i in pos:
                lm[k] = lms[pos[i]]
            else:  # not in the best particle's map: from the first observation
                j = int(np.flatnonzero(oid == i)[0])
                lm[k] = observe_inverse(x[oep[j]], oz[j])
        return x, lm

    def problem(self) -> tuple[LineageProblem, NDArray[np.int64]]:
        """The lineage's batch problem as logged so far and the landmark ids of its landmark indices."""
        d = self.__dict__
        c = self.config
        uid, inv = np.unique(d["_oid"].view, return_inverse=True)
        prob = LineageProblem(
            prior_mean=d["_x0"].copy(), prior_cov=np.array(c.initial_cov, dtype=np.float64) + 1e-8 * np.eye(3),
            between_mean=d["_bmean"].view.copy(), between_cov=d["_bcov"].view.copy(),
            obs_pose=d["_oep"].view.copy(), obs_landmark=inv.astype(np.int64), z=d["_oz"].view.copy(),
            n_landmarks=int(uid.size), sigma_range_m=c.sigma_range_m, sigma_bearing_rad=c.sigma_bearing_rad,
        )  # fmt: skip
        return prob, uid.astype(np.int64)

    def _smooth(self) -> None:
        d = self.__dict__
        ps = self.ps
        best = pc.best_index(ps)
        prob, uid = self.problem()
        x0, lm0 = self._initial_guess(ps, best, uid)
        sol = solve(prob, x0, lm0, max_iterations=self.max_iterations)
        info = d["_info"]
        info["smoothings"] += 1
        info["iterations"] += sol.iterations
        info["not_converged"] += int(not sol.converged)
        d["_sol"] = sol.poses
        self._reseed(ps, best, sol, uid, prob)
        self.ps = ps  # the arrays were edited between an epoch and the next control: a new interval

    def _reseed(self, ps: pc.ParticleSet, best: int, sol: Solution, uid: NDArray[np.int64], prob: LineageProblem) -> None:
        """Every particle: the solution's map, each landmark's covariance given the path; a current pose drawn from
        the solution's marginal (the draws centred on the solution); equal weights; the path corrected."""
        m, n_l = ps.m, uid.size
        poses, lcovs, pcov = sol.poses, sol.landmark_covs, sol.last_pose_cov
        pc.ensure_capacity(ps, n_l)
        ps.lm_ids[:, :n_l] = uid
        ps.lm_ids[:, n_l:] = -1
        root = np.linalg.cholesky(pcov + 1e-12 * np.eye(3))
        dev = self.rng.standard_normal((m, 3)) @ root.T
        dev -= dev.mean(axis=0)  # the particles' mean pose is the solution's
        ps.lm_mean[:, :n_l] = sol.landmarks
        ps.lm_mean[:, n_l:] = 0.0
        ps.lm_sqrt[:, :n_l] = np.linalg.cholesky(0.5 * (lcovs + np.swapaxes(lcovs, 1, 2)))
        ps.lm_sqrt[:, n_l:] = 0.0
        ps.lm_count[:, :n_l] = np.bincount(prob.obs_landmark, minlength=n_l)
        ps.lm_count[:, n_l:] = 0
        ps.lm_misses[:] = 0
        ps.n_lm[:] = n_l
        draws = poses[-1] + dev
        draws[:, 2] = wrap(draws[:, 2])
        ps.poses[:] = draws
        ps.extra["pose_sqrt"][:] = 0.0
        ps.log_weights[:] = -math.log(m)
        self._rewrite_path(ps, best, poses)

    def _rewrite_path(self, ps: pc.ParticleSet, best: int, poses: Array) -> None:
        """The best particle's stored rows take the solution (rows of epochs without observations moved rigidly
        with the epoch before them); the current row holds the new poses, all descending from the best's line."""
        row = ps.n_hist - 1
        if row < 0:
            return
        parent = int(ps.hist_parent[row, best])
        ps.hist_poses[row] = ps.poses
        ps.hist_parent[row] = parent
        if row == 0:
            history_rewritten(ps, 0)
            return
        anc = np.empty(row, dtype=np.int64)  # the best particle's ancestor in each older row
        a = parent
        hp = ps.hist_parent
        for r in range(row - 1, -1, -1):
            anc[r] = a
            a = int(hp[r, a])
        rows = self.__dict__["_row"].view[:-1] - ps.hist_start  # local rows of the older logged epochs
        ok = (rows >= 0) & (rows < row)
        epoch_of_row = np.full(row, -1, dtype=np.int64)
        epoch_of_row[rows[ok]] = np.flatnonzero(ok)
        last = np.maximum.accumulate(np.where(epoch_of_row >= 0, np.arange(row), -1))  # nearest epoch row at or before
        r_fix = np.flatnonzero(last >= 0)
        q = last[r_fix]
        old = ps.hist_poses[r_fix, anc[r_fix]]
        old_q = ps.hist_poses[q, anc[q]]
        new_q = poses[epoch_of_row[q] + 1]
        ps.hist_poses[r_fix, anc[r_fix]] = compose(new_q, relative_pose(old_q, old))
        history_rewritten(ps, 0)

    # -- diagnostics ---------------------------------------------------------------------------------

    def smoothing_info(self) -> dict[str, Any]:
        """Smoothings run, their CPU seconds (``time.process_time``), Gauss-Newton steps, and the options."""
        info = dict(self.__dict__["_info"])
        info.update(gap_s=self.gap_s, min_interval_s=self.min_interval_s, period_s=self.period_s, epochs=int(self.__dict__["_bmean"].n))
        return info

    def time_update_info(self) -> dict[str, Any]:
        """SOFastSLAM's time-update metadata plus ``"lineage_smoothing"``: :meth:`smoothing_info` (run metadata)."""
        out = super().time_update_info()
        out["lineage_smoothing"] = self.smoothing_info()
        return out
