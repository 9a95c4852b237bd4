"""Compiled runs of controls inside one equivariant interval (docs/equivariant.md, "Controls in one call").

Between two epochs the equivariant time update is one canonical step per control and an O(1)
weighted mean pose (``estimators.equivariant``). Offline, the controls up to the next epoch are
known in advance, so ``EquivariantTimeUpdate.predict_many`` hands the whole run to one of these
kernels instead of calling ``predict`` and ``mean_pose`` from Python for each control (about 4 µs of
call overhead per control against well under 1 µs of arithmetic). Each kernel performs, control by
control, exactly the operations of that loop, in the same order: the subclass's per-particle step
on the canonical particle (``_sofastslam_predict.predict_kernel``, ``_fastslam_kernels.fs2_predict``)
and :func:`interval_mean_pose`, which is ``equivariant.Interval.mean_pose`` written for numba (the
same IEEE operations; libm's ``cos``, ``sin``, ``atan2`` as Python's ``math``). So the mean poses
are bit-identical to the per-control path (``tests/test_equivariant_batch.py``; the live service,
which feeds controls one by one, and the offline runner agree exactly).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._fastslam_kernels import fs2_predict
from ._sofastslam_predict import predict_kernel

__all__ = ["interval_mean_pose", "sofastslam_controls", "fastslam2_controls"]


@njit(cache=True, nogil=True, inline="always")
def interval_mean_pose(sums, mean, out, k):
    """``out[k]`` = the weighted mean pose (eq. 39) of the mapped particles: ``Interval.mean_pose``."""
    wx = sums[0]
    wy = sums[1]
    c = sums[2]
    s = sums[3]
    m0 = mean[0, 0]
    m1 = mean[0, 1]
    m2 = mean[0, 2]
    cd = math.cos(m2)
    sd = math.sin(m2)
    out[k, 0] = wx + c * m0 - s * m1
    out[k, 1] = wy + s * m0 + c * m1
    out[k, 2] = math.atan2(s * cd + c * sd, c * cd - s * sd)


@njit(cache=True, nogil=True)
def sofastslam_controls(mean, spread, controls, dts, skip_nonpositive, code, prm, sw, h, work, sums, out):
    """SOFastSLAM's canonical DD2 step (``SOFastSLAM._step``) for each control ``controls[k]`` (n, nw) with
    ``dts[k]``, then ``out[k]`` = the mean pose; a control with ``dts[k] <= 0`` moves nothing when
    ``skip_nonpositive`` (``SOFastSLAM.predict``'s rule for every model but ``odometry``)."""
    nw = sw.shape[0]
    u = np.zeros(3)
    for k in range(dts.shape[0]):
        dt = dts[k]
        if not (dt <= 0.0 and skip_nonpositive):
            for j in range(nw):
                u[j] = controls[k, j]
            predict_kernel(mean, spread, code, prm, u, sw, dt, h, work)
        interval_mean_pose(sums, mean, out, k)


@njit(cache=True, nogil=True)
def fastslam2_controls(mean, cov, controls, dts, q, no_noise, code, prm, sums, out):
    """FastSLAM 2.0's canonical EKF step (``FastSLAM2._step``) for each control, then ``out[k]`` = the mean pose."""
    for k in range(dts.shape[0]):
        fs2_predict(mean, cov, controls[k], q, no_noise, False, code, prm, dts[k])
        interval_mean_pose(sums, mean, out, k)
