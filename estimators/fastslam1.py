"""FastSLAM 1.0 as Tim Bailey's FastSLAM simulator codes it (``fastslam1_sim.m``).

Source: the ACFR SLAM simulator of Tim Bailey and Juan Nieto (OpenSLAM); the facts are restated
in ``docs/simulator.md`` ("The baselines as that simulator codes them"):

1. **Prediction** (every control): each particle samples its own control from the control noise
   on top of the (already noisy) received control, ``u_i = u + S_Q n_i``, and moves with the motion
   model (``predict.m`` with ``SWITCH_PREDICT_NOISE = 1``).
2. **Weight** (every epoch): for every observation of a known landmark,
   ``w *= N(z - h(x_i, m); 0, H_m P_m H_m^T + R)`` on the predicted pose, before the landmark
   update (``compute_weight.m``), accumulated as log weights (the original multiplies raw
   likelihoods and can underflow).
3. **Landmark update**: EKF in Cholesky form (``KF_cholesky_update.m``), here in square-root
   array form (``estimators._fastslam_kernels``).
4. **Resampling** considered at every observation epoch: stratified (or systematic, per
   ``FilterConfig.resampler``) when ``N_eff < resample_threshold * M``; weights reset to 1/M.
5. **New landmarks** (``add_feature.m``): ``m = (x + r cos(th + b), y + r sin(th + b))``,
   ``P = G_z R G_z^T``, added after weighting and resampling (the initialisation is a deterministic
   function of the pose, so this equals Bailey's order of adding before ``resample_particles``).

Association: known ids via ``estimators.association.associate_known`` (the paper's setting),
otherwise per-particle maximum likelihood (``associate_ml``) with the chi-square gates of
``FilterConfig``; optional pruning (``prune_misses``).

Options (``FilterConfig.options``): ``backend`` = ``"numba"`` (compiled per-particle kernels,
default) or ``"numpy"`` (plain vectorised reference built on ``estimators.ekf``). Both draw the
same random numbers in the same order, so they give the same run up to round-off.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _fastslam_kernels as fk
from . import association as da
from . import ekf
from . import kernels as kn
from . import particles as pc
from .angles import wrap
from .base import FilterConfig, ParticleEstimator
from .models import CONTROL_DIMS, motion

__all__ = ["FastSLAM1", "FastSLAMOptions", "FastSLAMBase", "landmark_update_numpy"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class FastSLAMOptions:
    """Options of the FastSLAM baselines parsed from ``FilterConfig.options``.

    ``backend``: ``"numba"`` or ``"numpy"``. FastSLAM 2.0 only: ``pose_jitter`` (default 1e-12,
    m^2 / rad^2) is added to the diagonal of the accumulated pose covariance wherever it is factored
    (Bailey resets the covariance to ``eps I``, we reset it to zero); ``predict_noise`` (default
    False, Bailey's ``SWITCH_PREDICT_NOISE = 0`` for FastSLAM 2.0) also perturbs each particle's control.
    """

    backend: str = "numba"
    pose_jitter: float = 1e-12
    predict_noise: bool = False

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> "FastSLAMOptions":
        backend = str(options.get("backend", "numba"))
        if backend not in ("numba", "numpy"):
            raise ValueError(f"backend must be 'numba' or 'numpy', got {backend!r}")
        jitter = float(options.get("pose_jitter", 1e-12))
        if not jitter > 0.0:
            raise ValueError("pose_jitter must be > 0")
        return cls(backend=backend, pose_jitter=jitter, predict_noise=bool(options.get("predict_noise", False)))


def landmark_update_numpy(
    poses: Array,
    log_weights: Array,
    lm_mean: Array,
    lm_sqrt: Array,
    lm_count: IntArray,
    lm_misses: IntArray,
    slots: IntArray,
    z: Array,
    sqrt_r: Array,
) -> Array:
    """Reference of ``_fastslam_kernels.landmark_update_epoch`` (Bailey ``compute_weight`` + ``feature_update``).

    In place: ``log_weights += sum log N(v; 0, H_m P_m H_m^T + R)`` and the EKF landmark update
    (``ekf.landmark_update_sqrt``) for every ``slots[i, j] >= 0``. Returns the NIS ``(M, k)`` (NaN elsewhere).
    """
    m, k = slots.shape
    nis = np.full((m, k), np.nan)
    r2 = sqrt_r @ sqrt_r.T
    for j in range(k):
        rows = np.flatnonzero(slots[:, j] >= 0)
        if rows.size == 0:
            continue
        s = slots[rows, j]
        zhat, _, hm = ekf.observation_jacobians(poses[rows], lm_mean[rows, s])
        v = z[j] - zhat
        v[:, 1] = wrap(v[:, 1])
        cov = ekf.innovation_covariance(hm, lm_sqrt[rows, s], r2)
        y = ekf.solve_lower2(ekf.cholesky2(cov), v)
        nis[rows, j] = np.sum(y * y, axis=-1)
        log_weights[rows] += ekf.log_gauss(v, cov)
        mean, sq = ekf.landmark_update_sqrt(lm_mean[rows, s], lm_sqrt[rows, s], v, hm, sqrt_r)
        lm_mean[rows, s] = mean
        lm_sqrt[rows, s] = sq
        lm_count[rows, s] += 1
        lm_misses[rows, s] = 0
    return nis


class FastSLAMBase(ParticleEstimator):
    """What FastSLAM 1.0 and 2.0 share: models, association, landmark update, resampling, new landmarks."""

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        self.opts = FastSLAMOptions.from_options(config.options)
        super().__init__(config, rng)
        self._model = config.motion_model
        self._params = dict(config.motion_params)
        self._k = CONTROL_DIMS[self._model]
        self._code = kn.motion_code(self._model)
        self._prm = kn.motion_params(self._model, self._params)
        self._sig = np.ascontiguousarray(config.control_noise, dtype=np.float64)
        if self._sig.shape != (self._k,):
            raise ValueError(f"control_noise must have {self._k} components for {self._model!r}, got {self._sig.shape}")
        self._q = np.diag(self._sig**2)
        self._sr = float(config.sigma_range_m)
        self._sb = float(config.sigma_bearing_rad)
        self._sqrt_r = config.measurement_sqrt
        self._numba = self.opts.backend == "numba"

    # -- helpers -------------------------------------------------------------------------------

    def _control(self, control: Array) -> Array:
        u = np.asarray(control, dtype=np.float64).reshape(-1)
        if u.shape[0] != self._k:
            raise ValueError(f"control must have {self._k} components for {self._model!r}, got {u.shape[0]}")
        return u

    @staticmethod
    def _observations(z: Array, ids: NDArray[np.int64] | None) -> tuple[Array, NDArray[np.int64] | None]:
        zz = np.ascontiguousarray(np.asarray(z, dtype=np.float64).reshape(-1, 2))
        if ids is None:
            return zz, None
        ii = np.asarray(ids, dtype=np.int64).reshape(-1)
        if ii.shape[0] != zz.shape[0]:
            raise ValueError(f"ids ({ii.shape[0]}) and z ({zz.shape[0]}) differ in length")
        return zz, ii

    def _associate(
        self, z: Array, ids: NDArray[np.int64] | None, pose_sqrt: Array | None = None
    ) -> tuple[NDArray[np.int8], IntArray, NDArray[np.int64] | None]:
        """``(kind, slot, ids of new landmarks or None)`` via ``estimators.association``."""
        ps, cfg = self.ps, self.config
        if self.use_known(ids):
            assert ids is not None
            kind, slot = da.associate_known(ps, ids)
            new_ids: NDArray[np.int64] | None = ids
        else:
            kind, slot = da.associate_ml(
                ps, z, self._sr, self._sb, cfg.gate_chi2, cfg.new_landmark_chi2, pose_sqrt=pose_sqrt
            )
            new_ids = None
        full = ps.n_lm >= cfg.max_landmarks
        if full.any():
            sub = kind[full]
            sub[sub == da.NEW] = da.OUTLIER
            kind[full] = sub
        return kind, slot, new_ids

    def _landmark_update(self, known: IntArray, z: Array, log_weights: Array) -> Array:
        """EKF-update the landmarks ``known[i, j] >= 0`` at the current poses, adding log-likelihoods to ``log_weights``."""
        ps = self.ps
        if self._numba:
            nis = np.empty(known.shape)
            fk.landmark_update_epoch(
                ps.poses, log_weights, ps.lm_mean, ps.lm_sqrt, ps.lm_count, ps.lm_misses, known, z, self._sr, self._sb, nis
            )
            return nis
        return landmark_update_numpy(
            ps.poses, log_weights, ps.lm_mean, ps.lm_sqrt, ps.lm_count, ps.lm_misses, known, z, self._sqrt_r
        )

    def _resample(self) -> IntArray | None:
        """Normalise, and resample when ``N_eff < threshold * M`` (``particles.maybe_resample``'s rule); return the indices."""
        ps = self.ps
        pc.normalise(ps)
        w = pc.weights(ps)
        if 1.0 / float(np.dot(w, w)) >= self.config.resample_threshold * ps.m:
            return None
        if self.config.resampler == "stratified":
            idx = pc.stratified_indices(w, self.rng)
        else:
            idx = pc.systematic_indices(w, self.rng)
        pc.resample(ps, idx)
        return idx

    def _add_new(self, kind: NDArray[np.int8], slot: IntArray, z: Array, new_ids: NDArray[np.int64] | None) -> IntArray:
        """Initialise the ``NEW`` landmarks at the current poses (Bailey ``add_feature.m``); returns the filled slots."""
        rows, cols = np.nonzero(kind == da.NEW)
        if rows.size == 0:
            return slot
        slot = da.allocate_new(self.ps, kind, slot, new_ids)
        ps = self.ps
        if self._numba:
            means, sq = fk.new_landmarks(ps.poses, rows.astype(np.int64), cols.astype(np.int64), z, self._sr, self._sb)
        else:
            means, sq = ekf.new_landmark_sqrt(ps.poses[rows], z[cols], self._sqrt_r)
        s = slot[rows, cols]
        ps.lm_mean[rows, s] = means
        ps.lm_sqrt[rows, s] = sq
        return slot

    def _finish(self, kind: NDArray[np.int8], slot: IntArray, nis_best: Array) -> None:
        cfg = self.config
        if cfg.prune_misses > 0:
            da.update_misses(self.ps, kind, slot, cfg.max_range_m, cfg.fov_rad, cfg.prune_misses, cfg.prune_max_count)
        self._last_nis = nis_best
        pc.record_history(self.ps)

    @staticmethod
    def _nis_of(nis: Array, i: int) -> Array:
        row = nis[i]
        return row[np.isfinite(row)].copy()


class FastSLAM1(FastSLAMBase):
    """FastSLAM 1.0 (Montemerlo et al. 2002) as coded by Bailey's simulator; see the module docstring."""

    name = "fastslam1"

    def predict(self, control: Array, dt: float) -> None:
        """Move every particle with its own sampled control (Bailey fastslam1 ``predict.m``)."""
        u = self._control(control)
        ps = self.ps
        noise = self.rng.standard_normal((ps.m, self._k))
        if self._numba:
            fk.fs1_predict(ps.poses, u, self._sig, noise, self._code, self._prm, float(dt))
        else:
            ps.poses = motion(self._model, ps.poses, u + self._sig * noise, float(dt), self._params)

    def update(self, z: Array, ids: NDArray[np.int64] | None) -> None:
        """Weight, update known landmarks, resample (every epoch), add new landmarks (``fastslam1_sim.m``)."""
        zz, ii = self._observations(z, ids)
        ps = self.ps
        if zz.shape[0] == 0:
            self._resample()
            self._finish(np.zeros((ps.m, 0), np.int8), np.zeros((ps.m, 0), np.int64), np.zeros(0))
            return
        kind, slot, new_ids = self._associate(zz, ii)
        known = np.where(kind == da.KNOWN, slot, -1)
        best = pc.best_index(ps)  # before weighting: see SOFastSLAM.update (NIS selection bias)
        nis = self._landmark_update(known, zz, ps.log_weights)
        pc.normalise(ps)
        nis_best = self._nis_of(nis, best)
        idx = self._resample()
        if idx is not None:
            kind, slot = kind[idx], slot[idx]
        slot = self._add_new(kind, slot, zz, new_ids)
        self._finish(kind, slot, nis_best)
