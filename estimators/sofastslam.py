"""SOFastSLAM: FastSLAM with the square-root second-order central difference filter (DD2).

Dai, Xu, Li, "Second order central difference particle filter FastSLAM algorithm",
Control Theory & Applications 35(9), 2018 (restated in docs/equivariant.md and docs/design.md). Per particle:

1. ``predict``: DD2 time update of the pose (eqs. 9, 10, 13, 14, 17-19) with the control noise
   entering non-additively through the motion model; the particle carries the lower-triangular
   square root of its pose covariance (``ps.extra["pose_sqrt"]``, (M, 3, 3)) between epochs.
   By default (``options["time_update"] = "equivariant"``) the update is that of one canonical
   particle at the origin, mapped to every particle when read (``estimators.equivariant``,
   docs/equivariant.md); ``"per-particle"`` updates every particle at every control.
2. ``update``: for each observed landmark the particle already has, a DD2 measurement update of
   the pose (eqs. 11, 12, 15, 16, 20-26) whose noise is ``[landmark offset; measurement noise]``
   with square root ``blkdiag(S_m, S_R)`` (the landmark uncertainty as non-additive noise);
   the weight gains ``log N(z - z_pred; 0, S_y S_y^T)`` (eq. 27) for each such landmark;
   the pose is then sampled from ``N(x, S_x S_x^T)`` and its covariance reset to zero
   (also when only new landmarks are seen, as FastSLAM 2.0 does).
3. Landmarks: DD2 measurement update of each observed landmark given the sampled pose
   (eqs. 28-34, square-root form); new landmarks by the DD2 transform of the inverse
   observation model of ``z ~ N(z, R)`` (eqs. 35-37).
4. Resample when ``N_eff < resample_threshold * M``.

Two backends compute the same thing (``config.options["backend"]``): ``"numba"`` (default),
compiled per-particle kernels (Householder triangularisation per particle, hoisted shared
sines/cosines of the control for the bicycle model), and ``"numpy"``, the reference built on
``estimators.dd2``. Both draw the same random numbers from the injected Generator in the same
order (one ``standard_normal((M, 3))`` per non-empty epoch; resampling uniforms), so they agree
to rounding. Options: ``backend``, ``h`` (Stirling step, default sqrt(3)), ``time_update``.
The compiled kernels are in ``estimators._sofastslam_kernels``.
"""

from __future__ import annotations

import logging
import numpy as np
from numpy.typing import NDArray

from . import _interval_kernels as ik
from . import _sofastslam_kernels as kern
from . import association as da
from . import dd2
from . import kernels as kn
from . import particles as pc
from .angles import wrap
from .base import FilterConfig, ParticleEstimator
from .equivariant import EquivariantTimeUpdate, Interval, time_update_option
from .models import motion as motion_np
from .models import observe as observe_np
from .models import observe_inverse as observe_inverse_np

__all__ = ["SOFastSLAM"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


# --------------------------------------------------------------------------------------------
# plain numpy reference (estimators.dd2)
# --------------------------------------------------------------------------------------------


def _gauss_loglik_sqrt(sy: Array, e: Array) -> tuple[Array, Array]:
    """``log N(e; 0, S S^T)`` and the NIS for batched 2-vectors (eq. 27)."""
    y = dd2._solve_lower(sy, e[..., None])[..., 0]
    nis = (y * y).sum(-1)
    logdet = np.log(np.abs(sy[..., 0, 0] * sy[..., 1, 1]))
    return -0.5 * nis - logdet - np.log(2.0 * np.pi), nis


def predict_numpy(
    poses: Array, sx: Array, model: str, params: dict, u: Array, sw: Array, dt: float, h: float
) -> tuple[Array, Array]:
    """Reference DD2 time update (eqs. 9, 10, 13, 14, 17-19) over all particles."""

    def f(x: Array, w: Array) -> Array:
        return motion_np(model, x, u + w, dt, params)

    return dd2.dd2_time_update(f, poses, sx, np.diag(sw), h, angle_out=(2,))


def update_numpy(
    poses: Array,
    sx: Array,
    lm_mean: Array,
    lm_sqrt: Array,
    lm_count: NDArray[np.int64],
    kind: NDArray[np.int8],
    slot: NDArray[np.int64],
    z: Array,
    sr: float,
    sb: float,
    normals: Array,
    h: float,
) -> tuple[Array, Array]:
    """Reference SOFastSLAM observation step on top of ``estimators.dd2``; arrays updated in place.

    Returns ``(loglik (M,), nis (M, k))``.
    """
    m, k = kind.shape
    srt = np.diag([sr, sb])
    loglik = np.zeros(m)
    nis = np.full((m, k), np.nan)
    for j in range(k):
        rows = np.flatnonzero(kind[:, j] == da.KNOWN)
        if rows.size == 0:
            continue
        s = slot[rows, j]
        lm = lm_mean[rows, s]
        sv = np.zeros((rows.size, 4, 4))
        sv[:, :2, :2] = lm_sqrt[rows, s]
        sv[:, 2:, 2:] = srt

        def g(x: Array, v: Array, lm: Array = lm) -> Array:
            out = observe_np(x, lm[:, None, :] + v[..., :2])
            return out + v[..., 2:]

        xn, sxn, _, sy, innov = dd2.dd2_measurement_update(g, poses[rows], sx[rows], sv, z[j], h, (2,), (1,))
        ll, ni = _gauss_loglik_sqrt(sy, innov)
        loglik[rows] += ll
        nis[rows, j] = ni
        poses[rows] = xn
        sx[rows] = sxn
    samp = np.flatnonzero(((kind == da.KNOWN) | (kind == da.NEW)).any(axis=1))
    if samp.size:
        d = (sx[samp] @ normals[samp, :, None])[..., 0]
        poses[samp] = poses[samp] + d
        poses[samp, 2] = wrap(poses[samp, 2])
        sx[samp] = 0.0
    for j in range(k):
        rows = np.flatnonzero(kind[:, j] == da.KNOWN)
        if rows.size:
            s = slot[rows, j]
            xs = poses[rows]

            def gl(mm: Array, v: Array, xs: Array = xs) -> Array:
                return observe_np(xs[:, None, :], mm) + v

            mn, smn, _, _, _ = dd2.dd2_measurement_update(gl, lm_mean[rows, s], lm_sqrt[rows, s], srt, z[j], h, (), (1,))
            lm_mean[rows, s] = mn
            lm_sqrt[rows, s] = smn
            lm_count[rows, s] += 1
        rows = np.flatnonzero(kind[:, j] == da.NEW)
        if rows.size:
            s = slot[rows, j]
            xs = poses[rows]

            def finv(zz: Array, w: Array, xs: Array = xs) -> Array:
                return observe_inverse_np(xs[:, None, :], zz)

            zz = np.broadcast_to(z[j], (rows.size, 2))
            mn, smn = dd2.dd2_time_update(finv, zz, np.broadcast_to(srt, (rows.size, 2, 2)), np.zeros((0, 0)), h)
            lm_mean[rows, s] = mn
            lm_sqrt[rows, s] = smn
    return loglik, nis


# --------------------------------------------------------------------------------------------
# the estimator
# --------------------------------------------------------------------------------------------


class SOFastSLAM(EquivariantTimeUpdate, ParticleEstimator):
    """SOFastSLAM (see the module docstring); ``SOFastSLAM(config, rng)``."""

    name = "sofastslam"
    _spread_key = "pose_sqrt"
    _spread_is_cov = False

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        opts = dict(config.options)
        self.backend = str(opts.get("backend", "numba"))
        if self.backend not in ("numba", "numpy"):
            raise ValueError(f"backend must be 'numba' or 'numpy', got {self.backend!r}")
        time_update_option(opts)  # checked here: a bad value fails at construction
        self.h = float(opts.get("h", dd2.H_DEFAULT))
        if not self.h > 1.0:
            raise ValueError("DD2 step h must be > 1")
        self._nw = int(np.asarray(config.control_noise).shape[0])
        self._sw = np.ascontiguousarray(config.control_noise, dtype=np.float64)
        self._u = np.zeros(3)
        if self.backend == "numba":
            self._code = kn.motion_code(config.motion_model)
            self._prm = kn.motion_params(config.motion_model, config.motion_params)
            self._work = np.zeros((3, 2 * (3 + self._nw)))
        super().__init__(config, rng)

    def _extra_arrays(self, m: int) -> dict[str, np.ndarray]:
        # Particles start as points: exactly at the initial pose, or drawn from the prior.
        return {"pose_sqrt": np.zeros((m, 3, 3))}

    def _step(self, poses: Array, sx: Array, control: Array, dt: float) -> tuple[Array, Array]:
        """DD2 time update of ``poses`` (n, 3) with square roots ``sx`` (n, 3, 3) (eqs. 9, 10, 13, 14, 17-19)."""
        if self.backend == "numba":
            u = self._u
            u[: self._nw] = control
            kern.predict_kernel(poses, sx, self._code, self._prm, u, self._sw, dt, self.h, self._work)
            return poses, sx
        c = self.config
        return predict_numpy(poses, sx, c.motion_model, c.motion_params, np.asarray(control, float), self._sw, dt, self.h)

    def predict(self, control: Array, dt: float) -> None:
        """DD2 time update: of the canonical particle (equivariant, default) or of every particle."""
        if dt <= 0.0 and self.config.motion_model != "odometry":
            return
        self._time_update(control, float(dt))

    def _opens_interval(self, dt: float) -> bool:
        return not (dt <= 0.0 and self.config.motion_model != "odometry")  # predict's rule

    def _run_controls(self, iv: Interval, controls: Array, dts: Array, out: Array) -> bool:
        """The canonical DD2 step and the mean pose of each control in one compiled call (``_interval_kernels``)."""
        if self.backend != "numba" or controls.ndim != 2 or controls.shape[1] != self._nw:
            return False
        ik.sofastslam_controls(
            iv.mean, iv.spread, controls, dts, self.config.motion_model != "odometry", self._code, self._prm,
            self._sw, self.h, self._work, np.array(iv.sums), out,
        )  # fmt: skip
        return True

    def update(self, z: Array, ids: NDArray[np.int64] | None) -> None:
        """Proposal, sampling, weight (eq. 27), landmark updates (eqs. 28-37), resampling."""
        c = self.config
        ps = self.ps
        z = np.ascontiguousarray(np.asarray(z, dtype=np.float64).reshape(-1, 2))
        k = z.shape[0]
        if k == 0:
            self._last_nis = np.zeros(0)
            if c.prune_misses > 0:
                e = np.zeros((ps.m, 0), dtype=np.int8)
                da.update_misses(ps, e, e.astype(np.int64), c.max_range_m, c.fov_rad, c.prune_misses, c.prune_max_count)
            pc.record_history(ps)
            self._end_epoch(False)
            return
        # the pose sample's normals: the first draw of a non-empty epoch on every path (association draws none)
        normals = self.rng.standard_normal((ps.m, 3))
        fused = ids is not None and self.backend == "numba" and c.association != "unknown"
        if fused and self._epoch_known(z, ids, normals):
            return  # (the kernel checks the ids itself: with a negative one, use_known decides below)
        known = self.use_known(ids)
        if known:
            kind, slot = da.associate_known(ps, np.asarray(ids, dtype=np.int64))
        else:
            kind, slot = da.associate_ml(
                ps, z, c.sigma_range_m, c.sigma_bearing_rad, c.gate_chi2, c.new_landmark_chi2, ps.extra["pose_sqrt"]
            )
        full = (kind == da.NEW) & (ps.n_lm[:, None] >= c.max_landmarks)
        if full.any():
            kind[full] = da.OUTLIER
        slot = da.allocate_new(ps, kind, slot, np.asarray(ids, dtype=np.int64) if known else None)
        # The NIS is reported for the particle that had the highest weight *before* this epoch: the
        # highest-weight one after weighting by the same innovations is selected for small ones
        # (mean NIS ~1.4 instead of 2 on the test bed, for every estimator).
        best = pc.best_index(ps)
        if self.backend == "numba":
            loglik = np.empty(ps.m)
            nis = np.empty((ps.m, k))
            kern.update_kernel(
                ps.poses, ps.extra["pose_sqrt"], ps.lm_mean, ps.lm_sqrt, ps.lm_count, kind, slot, z,
                c.sigma_range_m, c.sigma_bearing_rad, normals, self.h, loglik, nis,
            )  # fmt: skip
        else:
            loglik, nis = update_numpy(
                ps.poses, ps.extra["pose_sqrt"], ps.lm_mean, ps.lm_sqrt, ps.lm_count, kind, slot, z,
                c.sigma_range_m, c.sigma_bearing_rad, normals, self.h,
            )  # fmt: skip
        ps.log_weights += loglik
        self._finish(ps, kind, slot, nis, best)

    def _finish(
        self, ps: pc.ParticleSet, kind: NDArray[np.int8], slot: NDArray[np.int64], nis: Array, best: int
    ) -> None:
        """After the weights: normalise, the NIS of ``best``, pruning, resampling, the path row."""
        c = self.config
        pc.normalise(ps)
        self._last_nis = nis[best][kind[best] == da.KNOWN]
        if c.prune_misses > 0:
            da.update_misses(ps, kind, slot, c.max_range_m, c.fov_rad, c.prune_misses, c.prune_max_count)
        pc.maybe_resample(ps, self.rng, c.resample_threshold, c.resampler)
        pc.record_history(ps)
        self._end_epoch(True)

    def _epoch_known(self, z: Array, ids: NDArray[np.int64], normals: Array) -> bool:
        """The epoch in one compiled call (``_sofastslam_kernels.epoch_known_kernel``) when it applies:
        ids given, all in ``[0, MAX_FUSED_ID]``, and room for every new landmark without growing the
        arrays (else the caller's separate passes, same numbers). Returns whether it ran."""
        ids_a = np.ascontiguousarray(ids, dtype=np.int64).reshape(-1)
        k = z.shape[0]
        if ids_a.shape[0] != k or k == 0:
            return False
        ps = self.ps
        c = self.config
        m = ps.m
        kind = np.empty((m, k), dtype=np.int8)
        slot = np.empty((m, k), dtype=np.int64)
        nis = np.empty((m, k))
        best = kern.epoch_known_kernel(
            ids_a, c.max_landmarks, ps.lm_ids, ps.n_lm, ps.lm_count, ps.lm_misses, ps.lm_mean, ps.lm_sqrt,
            ps.poses, ps.extra["pose_sqrt"], ps.log_weights, z, c.sigma_range_m, c.sigma_bearing_rad, normals, self.h,
            kind, slot, nis,
        )  # fmt: skip
        if best < 0:
            return False
        self._finish(ps, kind, slot, nis, int(best))
        return True
