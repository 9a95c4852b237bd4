"""UFastSLAM: unscented FastSLAM (Kim, Sakthivel & Chung, IEEE T-RO 24(4):808-820, 2008).

Rao-Blackwellised particle filter in which every linearisation of FastSLAM 2.0 is replaced
by the scaled unscented transform (``estimators.unscented``; Julier 2002):

1. **Prediction** (per control, Kim et al. sec. III-A): each particle's pose Gaussian
   ``N(x, P)`` is augmented with the control noise, ``[x; 0]``, ``blkdiag(P, Q)``
   (n = 3 + k, k = control dimension: n = 5 for the bicycle), and its ``2n + 1`` sigma points
   go through the motion model with the perturbed control. ``P`` accumulates between
   observation epochs (it is reset to zero when the pose is sampled).
2. **Proposal** (per epoch, sec. III-B): for each known landmark in turn, ``[x; m]`` with
   ``blkdiag(P, P_m)`` (n = 5) through the range-bearing model gives ``z_hat``,
   ``S = P_zz + R`` and ``P_xz``; Kalman update of the pose (``K = P_xz S^-1``, innovation
   wrapped); the weight gains ``log N(z; z_hat, S)``. The pose is then sampled from the
   refined Gaussian, also when only new landmarks are seen (as in Bailey's FastSLAM 2.0).
3. **Landmark update** (sec. III-C): ``[m; 0]`` with ``blkdiag(P_m, R)`` (n = 4) at the sampled
   pose, unscented Kalman update; covariances kept as lower Cholesky factors.
4. **New landmarks**: UT of the inverse observation model over ``N(z, R)`` (n = 2).
5. Log weights, normalised by log-sum-exp; resampling (``FilterConfig.resampler``) when
   ``N_eff < resample_threshold * M``, only at epochs with known landmarks (Kim's and
   Bailey's code). The original used ``N_eff <= 0.5 M``; we use the shared threshold
   (default 0.75, the paper's test bed) so that the four estimators differ only in their
   linearisation.

Association: known ids through ``estimators.association.associate_known``; unknown by
per-particle maximum likelihood (``associate_ml``, first-order gate at the predicted pose
Gaussian). New landmarks are initialised in the epoch's slots (the initialisation is a
deterministic function of the particle, so creating them before resampling is the same as
after it).

Options (``FilterConfig.options``):

==================== ========= ==========================================================
``ut_alpha``         0.9       scaled-UT alpha of the vehicle transforms (prediction, proposal)
``ut_alpha_landmark`` 0.9      alpha of the landmark update and initialisation
``ut_beta``          2.0       beta (2 is optimal for Gaussians)
``ut_kappa``         0.0       kappa
``backend``          "numba"   "numba" (compiled per-particle kernels) or "numpy" (reference)
==================== ========= ==========================================================

Why alpha = 0.9 (Kim's released code) and not the paper's 0.002 / 0.01: see
``estimators.unscented``. Both backends draw the same random numbers in the same order, so
with the same seed they produce the same run up to round-off.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _ufastslam_kernels as uk
from . import association as da
from . import kernels as kn
from . import particles as pc
from .angles import wrap
from .base import FilterConfig, ParticleEstimator
from .models import CONTROL_DIMS, motion, observe, observe_inverse
from .unscented import UTParams, UTWeights, psd_cholesky, unscented_transform, ut_weights

__all__ = [
    "UFastSLAM",
    "UFastSLAMOptions",
    "ut_predict_numpy",
    "ut_proposal_numpy",
    "ut_landmark_update_numpy",
    "ut_new_landmarks_numpy",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class UFastSLAMOptions:
    """UFastSLAM-specific options parsed from ``FilterConfig.options`` (see the module docstring)."""

    vehicle: UTParams = UTParams()
    landmark: UTParams = UTParams()
    backend: str = "numba"

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> "UFastSLAMOptions":
        beta = float(options.get("ut_beta", 2.0))
        kappa = float(options.get("ut_kappa", 0.0))
        alpha = float(options.get("ut_alpha", 0.9))
        alpha_l = float(options.get("ut_alpha_landmark", alpha if "ut_alpha" in options else 0.9))
        backend = str(options.get("backend", "numba"))
        if backend not in ("numba", "numpy"):
            raise ValueError(f"backend must be 'numba' or 'numpy', got {backend!r}")
        return cls(UTParams(alpha, beta, kappa), UTParams(alpha_l, beta, kappa), backend)


# ----------------------------------------------------------------------------------------------
# Plain-numpy reference implementation (vectorised over particles), built on estimators.unscented
# ----------------------------------------------------------------------------------------------


def _blkdiag(a: Array, b: Array) -> Array:
    """Batched block diagonal of ``a (..., p, p)`` and ``b (..., q, q)`` (broadcast leading axes)."""
    lead = np.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    p, q = a.shape[-1], b.shape[-1]
    out = np.zeros(lead + (p + q, p + q))
    out[..., :p, :p] = a
    out[..., p:, p:] = b
    return out


def ut_predict_numpy(
    poses: Array,
    pcov: Array,
    model: str,
    params: dict[str, float],
    u: Array,
    dt: float,
    sq_q: Array,
    w: UTWeights,
) -> tuple[Array, Array]:
    """Unscented prediction of ``N(poses, pcov)`` with the control noise ``Q = sq_q sq_q^T`` (Kim eq. 12-15).

    Returns new ``(poses (M, 3), pcov (M, 3, 3))``; inputs are not modified.
    """
    m = poses.shape[0]
    k = u.shape[0]
    mu = np.concatenate([poses, np.zeros((m, k))], axis=1)
    s = _blkdiag(psd_cholesky(pcov), np.broadcast_to(sq_q, (m, k, k)))

    def f(x: Array) -> Array:
        return motion(model, x[..., :3], u + x[..., 3:], dt, params)

    ym, pyy, _, _, _ = unscented_transform(f, mu, s, w, in_angle_dims=(2,), out_angle_dims=(2,))
    return ym, pyy


def _solve_gain(s_cov: Array, pxz: Array) -> Array:
    """``K = P_xz S^-1`` for batched ``S (..., 2, 2)`` SPD, ``P_xz (..., n, 2)``, by a solve (no inverse)."""
    return np.swapaxes(np.linalg.solve(s_cov, np.swapaxes(pxz, -1, -2)), -1, -2)


def _gauss_loglik(s_cov: Array, v: Array) -> tuple[Array, Array]:
    """``(log N(v; 0, S), v^T S^-1 v)`` batched, via the Cholesky factor of ``S``."""
    l = np.linalg.cholesky(s_cov)
    y = np.linalg.solve(l, v[..., None])[..., 0]
    maha = np.sum(y * y, axis=-1)
    logdet = 2.0 * np.sum(np.log(np.diagonal(l, axis1=-2, axis2=-1)), axis=-1)
    return -0.5 * maha - 0.5 * logdet - LOG_2PI, maha


def ut_proposal_numpy(
    poses: Array,
    pcov: Array,
    lm_mean: Array,
    lm_sqrt: Array,
    slots: IntArray,
    z: Array,
    r_cov: Array,
    w: UTWeights,
    normals: Array,
) -> tuple[Array, Array, Array, Array]:
    """Unscented proposal (Kim et al. sec. III-B): sequential pose updates, weights, pose sample.

    ``slots (M, q)``: landmark slot of each observation per particle, -1 = not a known landmark.
    Returns new ``(sampled poses, pose covariances (zero), log-likelihood (M,), NIS (M, q))``.
    """
    x = poses.copy()
    p = pcov.copy()
    m, nq = slots.shape
    ll = np.zeros(m)
    nis = np.full((m, nq), np.nan)

    def h(xa: Array) -> Array:
        return observe(xa[..., :3], xa[..., 3:])

    for q in range(nq):
        rows = np.flatnonzero(slots[:, q] >= 0)
        if rows.size == 0:
            continue
        s_idx = slots[rows, q]
        mu = np.concatenate([x[rows], lm_mean[rows, s_idx]], axis=1)
        sq = _blkdiag(psd_cholesky(p[rows]), lm_sqrt[rows, s_idx])
        zh, pzz, pxz, _, _ = unscented_transform(h, mu, sq, w, in_angle_dims=(2,), out_angle_dims=(1,))
        s_cov = pzz + r_cov
        pxz = pxz[:, :3, :]
        k = _solve_gain(s_cov, pxz)
        v = z[q] - zh
        v[:, 1] = wrap(v[:, 1])
        xr = x[rows] + np.einsum("mij,mj->mi", k, v)
        xr[:, 2] = wrap(xr[:, 2])
        x[rows] = xr
        pr = p[rows] - k @ np.swapaxes(pxz, -1, -2)
        p[rows] = 0.5 * (pr + np.swapaxes(pr, -1, -2))
        lq, maha = _gauss_loglik(s_cov, v)
        ll[rows] += lq
        nis[rows, q] = maha
    lp = psd_cholesky(p)
    xs = x + np.einsum("mij,mj->mi", lp, normals)
    xs[:, 2] = wrap(xs[:, 2])
    return xs, np.zeros_like(p), ll, nis


def ut_landmark_update_numpy(
    poses: Array,
    lm_mean: Array,
    lm_sqrt: Array,
    slots: IntArray,
    z: Array,
    sq_r: Array,
    w: UTWeights,
) -> tuple[Array, Array]:
    """Unscented update of the observed landmarks at the sampled poses (Kim et al. sec. III-C).

    ``[m; 0]`` with ``blkdiag(P_m, R)`` (n = 4) through ``h(x_s, m) + v``. Returns new
    ``(lm_mean, lm_sqrt)`` arrays; the inputs are not modified.
    """
    mean = lm_mean.copy()
    sqrt = lm_sqrt.copy()
    for q in range(slots.shape[1]):
        rows = np.flatnonzero(slots[:, q] >= 0)
        if rows.size == 0:
            continue
        s_idx = slots[rows, q]
        pr = poses[rows][:, None, :]

        def h(xa: Array, pr: Array = pr) -> Array:
            return observe(pr, xa[..., :2]) + xa[..., 2:]

        mu = np.concatenate([mean[rows, s_idx], np.zeros((rows.size, 2))], axis=1)
        lm = sqrt[rows, s_idx]
        sq = _blkdiag(lm, np.broadcast_to(sq_r, (rows.size, 2, 2)))
        zh, s_cov, pmz, _, _ = unscented_transform(h, mu, sq, w, in_angle_dims=(), out_angle_dims=(1,))
        pmz = pmz[:, :2, :]
        k = _solve_gain(s_cov, pmz)
        v = z[q] - zh
        v[:, 1] = wrap(v[:, 1])
        mean[rows, s_idx] = mean[rows, s_idx] + np.einsum("mij,mj->mi", k, v)
        pm = lm @ np.swapaxes(lm, -1, -2) - k @ np.swapaxes(pmz, -1, -2)
        sqrt[rows, s_idx] = psd_cholesky(0.5 * (pm + np.swapaxes(pm, -1, -2)))
    return mean, sqrt


def ut_new_landmarks_numpy(poses: Array, rows: IntArray, z: Array, sq_r: Array, w: UTWeights) -> tuple[Array, Array]:
    """New landmarks: UT of the inverse model over ``N(z, R)`` at the poses of ``rows`` -> ``(means, sqrts)``."""
    pr = poses[rows][:, None, :]

    def g(zz: Array) -> Array:
        return observe_inverse(pr, zz)

    ym, pyy, _, _, _ = unscented_transform(g, z, np.broadcast_to(sq_r, (rows.size, 2, 2)), w)
    return ym, psd_cholesky(pyy)


# ----------------------------------------------------------------------------------------------
# The estimator
# ----------------------------------------------------------------------------------------------


class UFastSLAM(ParticleEstimator):
    """UFastSLAM behind the common interface (``make_estimator("ufastslam", config, rng)``).

    Per-particle pose covariance lives in ``ps.extra["pose_cov"] (M, 3, 3)``.
    """

    name = "ufastslam"

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        self.opts = UFastSLAMOptions.from_options(config.options)
        k = CONTROL_DIMS.get(config.motion_model)
        if k is None:
            raise ValueError(f"UFastSLAM has no model for {config.motion_model!r}")
        if config.control_noise.shape != (k,):
            raise ValueError(f"control_noise must have {k} components for {config.motion_model!r}")
        self._k = k
        self._w_pred = ut_weights(3 + k, self.opts.vehicle)
        self._w_prop = ut_weights(5, self.opts.vehicle)
        self._w_lm = ut_weights(4, self.opts.landmark)
        self._w_new = ut_weights(2, self.opts.landmark)
        self._sq_q = np.ascontiguousarray(config.control_sqrt)
        self._sq_r = np.ascontiguousarray(config.measurement_sqrt)
        self._r = self._sq_r @ self._sq_r.T
        self._numba = self.opts.backend == "numba"
        if self._numba:
            self._code = kn.motion_code(config.motion_model)
            self._prm = kn.motion_params(config.motion_model, config.motion_params)
        super().__init__(config, rng)

    def _extra_arrays(self, m: int) -> dict[str, np.ndarray]:
        return {"pose_cov": np.zeros((m, 3, 3))}

    # -- prediction -------------------------------------------------------------------------

    def predict(self, control: Array, dt: float) -> None:
        """Unscented time update of every particle (Kim et al. sec. III-A); ``dt <= 0`` is a no-op
        except for the ``odometry`` model, whose increments do not depend on ``dt``."""
        if dt <= 0.0 and self.config.motion_model != "odometry":
            return
        u = np.ascontiguousarray(control, dtype=np.float64).reshape(self._k)
        ps = self.ps
        w = self._w_pred
        if self._numba:
            uk.ut_predict(ps.poses, ps.extra["pose_cov"], self._code, self._prm, u, float(dt), self._sq_q, w.gamma, w.wm, w.wc)
        else:
            ps.poses, ps.extra["pose_cov"] = ut_predict_numpy(
                ps.poses, ps.extra["pose_cov"], self.config.motion_model, self.config.motion_params, u, float(dt), self._sq_q, w
            )

    # -- observation epoch ------------------------------------------------------------------

    def _associate(self, z: Array, ids: IntArray | None) -> tuple[np.ndarray, IntArray, bool]:
        if self.use_known(ids):
            kind, slot = da.associate_known(self.ps, np.asarray(ids, dtype=np.int64))
            return kind, slot, True
        cfg = self.config
        pose_sqrt = psd_cholesky(self.ps.extra["pose_cov"])
        kind, slot = da.associate_ml(
            self.ps, z, cfg.sigma_range_m, cfg.sigma_bearing_rad, cfg.gate_chi2, cfg.new_landmark_chi2, pose_sqrt=pose_sqrt
        )
        return kind, slot, False

    def update(self, z: Array, ids: IntArray | None) -> None:
        """One observation epoch: association, unscented proposal and weight, pose sample, landmark
        updates and initialisation, normalisation and (at epochs with known landmarks) resampling."""
        zz = np.ascontiguousarray(z, dtype=np.float64).reshape(-1, 2)
        ps = self.ps
        cfg = self.config
        if zz.shape[0] == 0:
            self._last_nis = np.zeros(0)
            if cfg.prune_misses > 0:
                e = np.zeros((ps.m, 0), dtype=np.int8)
                da.update_misses(ps, e, e.astype(np.int64), cfg.max_range_m, cfg.fov_rad, cfg.prune_misses, cfg.prune_max_count)
            pc.record_history(ps)
            return
        kind, slot, known_ids = self._associate(zz, ids)
        full = (kind == da.NEW) & (ps.n_lm[:, None] >= cfg.max_landmarks)
        if full.any():
            kind[full] = da.OUTLIER
        known_slots = np.ascontiguousarray(np.where(kind == da.KNOWN, slot, -1), dtype=np.int64)
        any_known = bool((kind == da.KNOWN).any())
        normals = self.rng.standard_normal((ps.m, 3))
        best = pc.best_index(ps)  # before weighting: see SOFastSLAM.update (NIS selection bias)
        w = self._w_prop
        if self._numba:
            nis = np.empty(known_slots.shape)
            uk.ut_proposal(
                ps.poses, ps.extra["pose_cov"], ps.lm_mean, ps.lm_sqrt, known_slots, zz, self._r,
                w.gamma, w.wm, w.wc, normals, ps.log_weights, nis,
            )
        else:
            ps.poses, ps.extra["pose_cov"], ll, nis = ut_proposal_numpy(
                ps.poses, ps.extra["pose_cov"], ps.lm_mean, ps.lm_sqrt, known_slots, zz, self._r, w, normals
            )
            ps.log_weights = ps.log_weights + ll
        self._last_nis = nis[best][np.isfinite(nis[best])]
        if any_known:
            wl = self._w_lm
            if self._numba:
                uk.ut_landmark_update(
                    ps.poses, ps.lm_mean, ps.lm_sqrt, ps.lm_count, known_slots, zz, self._sq_r, wl.gamma, wl.wm, wl.wc
                )
            else:
                ps.lm_mean, ps.lm_sqrt = ut_landmark_update_numpy(
                    ps.poses, ps.lm_mean, ps.lm_sqrt, known_slots, zz, self._sq_r, wl
                )
                rr, cc = np.nonzero(known_slots >= 0)
                np.add.at(ps.lm_count, (rr, known_slots[rr, cc]), 1)
        if (kind == da.NEW).any():
            slot = da.allocate_new(ps, kind, slot, np.asarray(ids, dtype=np.int64) if known_ids else None)
            rows, cols = np.nonzero(kind == da.NEW)
            zn = np.ascontiguousarray(zz[cols])
            wn = self._w_new
            if self._numba:
                means = np.empty((rows.size, 2))
                sqrts = np.empty((rows.size, 2, 2))
                uk.ut_new_landmarks(ps.poses, rows.astype(np.int64), zn, self._sq_r, wn.gamma, wn.wm, wn.wc, means, sqrts)
            else:
                means, sqrts = ut_new_landmarks_numpy(ps.poses, rows, zn, self._sq_r, wn)
            ps.lm_mean[rows, slot[rows, cols]] = means
            ps.lm_sqrt[rows, slot[rows, cols]] = sqrts
        if cfg.prune_misses > 0:
            da.update_misses(ps, kind, slot, cfg.max_range_m, cfg.fov_rad, cfg.prune_misses, cfg.prune_max_count)
        pc.normalise(ps)
        if any_known:
            pc.maybe_resample(ps, self.rng, cfg.resample_threshold, cfg.resampler)
        pc.record_history(ps)
