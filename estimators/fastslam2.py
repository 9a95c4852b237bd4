"""FastSLAM 2.0 as Tim Bailey's FastSLAM simulator codes it (``fastslam2_sim.m``).

Source: the ACFR SLAM simulator of Tim Bailey and Juan Nieto (OpenSLAM); the facts are restated
in docs/design.md ("Estimators"):

1. **Prediction** (every control, ``predict.m``): each particle's pose covariance accumulates by
   EKF prediction, ``P = F_x P F_x^T + F_u Q F_u^T`` with the Jacobians w.r.t. pose and control
   (``estimators.ekf.motion_jacobians``) at the received control, and the pose moves with that
   control (``SWITCH_PREDICT_NOISE = 0``; option ``predict_noise`` perturbs it per particle).
2. **Proposal** (epochs with known landmarks, ``sample_proposal.m``): starting from the predicted
   ``N(x0, P0)``, one known landmark at a time, re-linearising at the running mean,
   ``P = (H_v^T S^-1 H_v + P^-1)^-1``, ``x += P H_v^T S^-1 v``, ``S = H_m P_m H_m^T + R``
   (computed in the equivalent inverse-free square-root form). Then sample ``x_s ~ N(x, P)``,
   reset the pose covariance to zero, and weight by ``p(z | x_s) N(x_s; x0, P0) / N(x_s; x, P)``
   with ``p(z | x_s) = prod N(z - h(x_s, m); 0, H_m P_m H_m^T + R)`` (``likelihood_given_xv.m``),
   in log space.
3. **Landmark update** at ``x_s``: EKF in Cholesky form (``feature_update.m``), square-root here.
4. **Resampling** only at epochs with known landmarks.
5. **New landmarks** after weighting and resampling (``add_feature.m``); if a particle has no known
   landmark in the epoch, its pose is first sampled from the predicted covariance
   (``xv = multivariate_gauss(xv, Pv)``) and the covariance reset.

Association: known ids (``associate_known``) or per-particle maximum likelihood (``associate_ml``)
gated with the predicted pose covariance included in S. With unknown association particles may
differ in which observations are known; the rules above are then applied per particle and
resampling happens when any particle saw a known landmark.

Options (``FilterConfig.options``): ``backend`` (``"numba"`` | ``"numpy"``), ``pose_jitter``,
``predict_noise``; see :class:`estimators.fastslam1.FastSLAMOptions`; ``time_update``
(``"equivariant"``, the default: the accumulation of one canonical particle mapped to every
particle, ``estimators.equivariant`` and docs/equivariant.md; or ``"per-particle"``). Both backends draw the
same random numbers in the same order.
"""

from __future__ import annotations

import logging

import numpy as np
from numpy.typing import NDArray

from . import _fastslam_kernels as fk
from . import _interval_kernels as ik
from . import association as da
from . import ekf
from . import particles as pc
from .angles import wrap
from .base import FilterConfig
from .equivariant import EquivariantTimeUpdate, Interval, time_update_option
from .fastslam1 import FastSLAMBase
from .models import motion

__all__ = ["FastSLAM2", "fs2_proposal_numpy"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
LOG_2PI = float(np.log(2.0 * np.pi))


def fs2_proposal_numpy(
    poses: Array,
    cov: Array,
    log_weights: Array,
    lm_mean: Array,
    lm_sqrt: Array,
    slots: IntArray,
    z: Array,
    sqrt_r: Array,
    jitter: float,
    noise: Array,
) -> NDArray[np.bool_]:
    """Reference of ``_fastslam_kernels.fs2_proposal`` in Bailey's covariance form, vectorised over particles.

    The per-landmark refinement uses the Kalman form of Bailey's information-form update,
    ``T = H_v P H_v^T + S``, ``K = P H_v^T T^-1`` (a solve), ``x += K v``,
    ``P = (I - K H_v) P (I - K H_v)^T + K S K^T`` (Joseph form; equal to
    ``(H_v^T S^-1 H_v + P^-1)^-1``). In place on ``poses``, ``cov``, ``log_weights``; returns which
    particles had a known landmark.
    """
    has = (slots >= 0).any(axis=1)
    rows = np.flatnonzero(has)
    if rows.size == 0:
        return has
    k = z.shape[0]
    r2 = sqrt_r @ sqrt_r.T
    x0 = poses[rows].copy()
    p0 = cov[rows] + jitter * np.eye(3)
    x = x0.copy()
    p = p0.copy()
    for j in range(k):
        sel = np.flatnonzero(slots[rows, j] >= 0)
        if sel.size == 0:
            continue
        r = rows[sel]
        s = slots[r, j]
        zhat, hv, hm = ekf.observation_jacobians(x[sel], lm_mean[r, s])
        v = z[j] - zhat
        v[:, 1] = wrap(v[:, 1])
        sf = ekf.innovation_covariance(hm, lm_sqrt[r, s], r2)
        pj = p[sel]
        pht = pj @ np.swapaxes(hv, -1, -2)
        t = hv @ pht + sf
        gain = np.swapaxes(np.linalg.solve(t, np.swapaxes(pht, -1, -2)), -1, -2)  # K = P H^T T^-1
        x[sel] += (gain @ v[..., None])[..., 0]
        a = np.eye(3) - gain @ hv
        pn = a @ pj @ np.swapaxes(a, -1, -2) + gain @ sf @ np.swapaxes(gain, -1, -2)
        p[sel] = 0.5 * (pn + np.swapaxes(pn, -1, -2))
    lp = np.linalg.cholesky(p)
    n = noise[rows]
    xs = x + (lp @ n[..., None])[..., 0]
    logprop = -0.5 * np.sum(n * n, axis=-1) - np.log(np.diagonal(lp, axis1=-2, axis2=-1)).sum(axis=-1) - 1.5 * LOG_2PI
    d0 = xs - x0
    d0[:, 2] = wrap(d0[:, 2])
    logprior = ekf.log_gauss(d0, p0)
    loglik = np.zeros(rows.size)
    for j in range(k):
        sel = np.flatnonzero(slots[rows, j] >= 0)
        if sel.size == 0:
            continue
        r = rows[sel]
        s = slots[r, j]
        zhat, _, hm = ekf.observation_jacobians(xs[sel], lm_mean[r, s])
        v = z[j] - zhat
        v[:, 1] = wrap(v[:, 1])
        loglik[sel] += ekf.log_gauss(v, ekf.innovation_covariance(hm, lm_sqrt[r, s], r2))
    log_weights[rows] += loglik + logprior - logprop
    xs[:, 2] = wrap(xs[:, 2])
    poses[rows] = xs
    cov[rows] = 0.0
    return has


class FastSLAM2(EquivariantTimeUpdate, FastSLAMBase):
    """FastSLAM 2.0 (Montemerlo et al. 2003) as coded by Bailey's simulator; see the module docstring."""

    name = "fastslam2"
    _spread_key = "cov"
    _spread_is_cov = True

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        time_update_option(config.options)
        super().__init__(config, rng)
        self._no_noise = np.zeros((1, self._k))

    def _extra_arrays(self, m: int) -> dict[str, np.ndarray]:
        return {"cov": np.zeros((m, 3, 3))}

    def _equivariance_blocker(self) -> str | None:
        if self.opts.predict_noise:
            return "predict_noise perturbs each particle's control (not shared between particles)"
        return super()._equivariance_blocker()

    def _step(self, poses: Array, cov: Array, u: Array, dt: float) -> tuple[Array, Array]:
        """EKF accumulation and motion with the shared control ``u`` of ``poses`` (n, 3), ``cov`` (n, 3, 3)."""
        if self._numba:
            fk.fs2_predict(poses, cov, u, self._q, self._no_noise, False, self._code, self._prm, dt)
            return poses, cov
        fx, fu = ekf.motion_jacobians(self._model, poses, u, dt, self._params)
        return motion(self._model, poses, u, dt, self._params), ekf.predict_pose_covariance(cov, fx, fu, self._q)

    def _opens_interval(self, dt: float) -> bool:
        return not self.opts.predict_noise

    def _run_controls(self, iv: Interval, controls: Array, dts: Array, out: Array) -> bool:
        """The canonical EKF step and the mean pose of each control in one compiled call (``_interval_kernels``)."""
        if not self._numba or self.opts.predict_noise or controls.ndim != 2 or controls.shape[1] != self._k:
            return False
        ik.fastslam2_controls(iv.mean, iv.spread, controls, dts, self._q, self._no_noise, self._code, self._prm,
                              np.array(iv.sums), out)  # fmt: skip
        return True

    def predict(self, control: Array, dt: float) -> None:
        """Accumulate the EKF pose covariance and move (Bailey fastslam2 ``predict.m``): of the canonical
        particle (equivariant, default) or of every particle (``predict_noise`` always per particle)."""
        u = self._control(control)
        dt = float(dt)
        if not self.opts.predict_noise:
            self._time_update(u, dt)
            return
        if self.__dict__["_pending"]:
            self._begin()  # counts the interval as per particle, with the reason (time_update_info)
        ps = self.ps
        noise = self.rng.standard_normal((ps.m, self._k))
        if self._numba:
            fk.fs2_predict(ps.poses, ps.extra["cov"], u, self._q, noise, True, self._code, self._prm, dt)
            return
        fx, fu = ekf.motion_jacobians(self._model, ps.poses, u, dt, self._params)
        ps.extra["cov"] = ekf.predict_pose_covariance(ps.extra["cov"], fx, fu, self._q)
        ps.poses = motion(self._model, ps.poses, u + self._sig * noise, dt, self._params)

    def _pose_sqrt(self) -> Array:
        """Lower factors of the accumulated pose covariances (with the jitter), for gating."""
        cov = self.ps.extra["cov"]
        return np.linalg.cholesky(cov + self.opts.pose_jitter * np.eye(3))

    def update(self, z: Array, ids: NDArray[np.int64] | None) -> None:
        """Proposal, sample, weight, landmark update, resample, new landmarks (``fastslam2_sim.m``)."""
        zz, ii = self._observations(z, ids)
        ps = self.ps
        m = ps.m
        if zz.shape[0] == 0:
            self._finish(np.zeros((m, 0), np.int8), np.zeros((m, 0), np.int64), np.zeros(0))
            self._end_epoch(False)
            return
        pose_sqrt = None if self.use_known(ii) else self._pose_sqrt()
        kind, slot, new_ids = self._associate(zz, ii, pose_sqrt)
        known = np.where(kind == da.KNOWN, slot, -1)
        jitter = self.opts.pose_jitter
        nis_best = np.zeros(0)
        has_known = (known >= 0).any(axis=1)
        if has_known.any():
            best = pc.best_index(ps)  # before weighting: see SOFastSLAM.update (NIS selection bias)
            noise = self.rng.standard_normal((m, 3))
            if self._numba:
                flags = np.empty(m, dtype=np.bool_)
                fk.fs2_proposal(
                    ps.poses, ps.extra["cov"], ps.log_weights, ps.lm_mean, ps.lm_sqrt, known, zz,
                    self._sr, self._sb, jitter, noise, flags,
                )
            else:
                fs2_proposal_numpy(
                    ps.poses, ps.extra["cov"], ps.log_weights, ps.lm_mean, ps.lm_sqrt, known, zz,
                    self._sqrt_r, jitter, noise,
                )
            # Landmark update at the sampled pose; its likelihood is already in the weight.
            nis = self._landmark_update(known, zz, np.zeros(m))
            pc.normalise(ps)
            nis_best = self._nis_of(nis, best)
            idx = self._resample()
            if idx is not None:
                kind, slot, has_known = kind[idx], slot[idx], has_known[idx]
        rows = np.flatnonzero(~has_known & (kind == da.NEW).any(axis=1))
        if rows.size:
            noise2 = self.rng.standard_normal((rows.size, 3))
            if self._numba:
                fk.fs2_sample_prior(ps.poses, ps.extra["cov"], rows.astype(np.int64), jitter, noise2)
            else:
                cov = ps.extra["cov"]
                lp = np.linalg.cholesky(cov[rows] + jitter * np.eye(3))
                xs = ps.poses[rows] + (lp @ noise2[..., None])[..., 0]
                xs[:, 2] = wrap(xs[:, 2])
                ps.poses[rows] = xs
                cov[rows] = 0.0
        slot = self._add_new(kind, slot, zz, new_ids)
        self._finish(kind, slot, nis_best)
        self._end_epoch(True)
