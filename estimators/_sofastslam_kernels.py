"""Compiled (numba) kernels of SOFastSLAM: the observation step (the time update is in
``estimators._sofastslam_predict``, re-exported here).

Split from ``estimators.sofastslam`` (which documents the algorithm and holds the numpy reference
these kernels are tested against). Equation numbers follow the paper's as restated in
docs/equivariant.md and docs/design.md ("Estimators").

- :func:`update_kernel`: the observation step of every particle given the association
  (``kind``/``slot`` from ``estimators.association``, new slots already allocated).
- :func:`epoch_known_kernel`: one compiled call per epoch with known ids: the slot lookup and
  ``associate_known``'s rules, the full-map rule, the allocation of new slots
  (``association.allocate_new``; ``_association_kernels.associate_allocate_known``), the
  observation step and the weight update: the same numbers as those separate passes.

Both run :func:`_observation_step`: stage by stage over the particles (the proposal's DD2 points
of every particle, :func:`_proposal_evals`, then every pose update, :func:`_proposal_update`, then
the samples, then the landmarks), so that independent work of many particles overlaps in the CPU;
each particle sees the same operations in the same order as a particle-by-particle loop. The
DD2 columns of one perturbation pair (deviations from the centre evaluation; the bearing's as the
angle between the two lines of sight), the gain row and the landmark stage are in
``estimators._sofastslam_landmarks`` (inlined here).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import _association_kernels as ak
from . import kernels as kn
from ._small_tria import tria35
from ._sofastslam_landmarks import (
    gain2, landmark_columns, landmark_evals, landmark_init, landmark_update, pair_columns,
)
from ._sofastslam_predict import predict_kernel

__all__ = ["predict_kernel", "update_kernel", "epoch_known_kernel", "gain2", "MAX_FUSED_ID"]


@njit(cache=True, nogil=True, inline="always")
def _proposal_evals(i, j, poses, sx, lm_mean, lm_sqrt, slot, h, B, Y):
    """The DD2 points of the proposal for observation ``j`` of particle ``i`` (eqs. 11, 12, 15, 16):
    ``B[i]`` = [S_yx1 (3), S_ym1 (2), S_R (2, filled by the caller), S_yx2 (3), S_ym2 (2)], ``Y[i]`` the
    predicted observation."""
    c2 = math.sqrt(h * h - 1.0) / (2.0 * h * h)
    i2h = 1.0 / (2.0 * h)
    i2h2 = 1.0 / (2.0 * h * h)
    b = B[i]
    px = poses[i, 0]
    py = poses[i, 1]
    pt = poses[i, 2]
    s = slot[i, j]
    mx = lm_mean[i, s, 0]
    my = lm_mean[i, s, 1]
    g0r, g0b = kn.observe(px, py, pt, mx, my)
    sumr = 0.0
    sumb = 0.0
    for c in range(3):  # pose perturbations
        ax = h * sx[i, 0, c]
        ay = h * sx[i, 1, c]
        at = h * sx[i, 2, c]
        if ax == 0.0 and ay == 0.0:
            # a heading-only column (the last of a lower-triangular root): the range does not
            # change and the bearing moves by -at, no evaluation needed
            dpr = 0.0
            dmr = 0.0
            dpb = kn.wrap(-at)
            dmb = kn.wrap(at)
            b[0, c] = (dpr - dmr) * i2h
            b[1, c] = (dpb - dmb) * i2h
            b[0, 7 + c] = c2 * (dpr + dmr)
            b[1, 7 + c] = c2 * (dpb + dmb)
            sumr += dpr + dmr
            sumb += dpb + dmb
        else:
            sr_, sb_ = pair_columns(
                mx - px, my - py, g0r, mx - (px + ax), my - (py + ay), mx - (px - ax), my - (py - ay),
                at, b, c, 7 + c, i2h, c2,
            )  # fmt: skip
            sumr += sr_
            sumb += sb_
    # landmark perturbations (non-additive noise), the columns of its lower square root
    e00 = h * lm_sqrt[i, s, 0, 0]
    e10 = h * lm_sqrt[i, s, 1, 0]
    sr_, sb_ = landmark_columns(b, 3, 10, px, py, pt, mx, my, e00, e10, g0r, g0b, i2h, c2)
    sumr += sr_
    sumb += sb_
    sr_, sb_ = landmark_columns(b, 4, 11, px, py, pt, mx, my, 0.0, h * lm_sqrt[i, s, 1, 1], g0r, g0b, i2h, c2)
    sumr += sr_
    sumb += sb_
    Y[i, 0] = g0r + sumr * i2h2
    Y[i, 1] = kn.wrap(g0b + sumb * i2h2)


@njit(cache=True, nogil=True, inline="always")
def _proposal_update(i, j, poses, sx, z, sr, sb, B, Y, nis, a3, pv):
    """The pose update of particle ``i`` by observation ``j`` from :func:`_proposal_evals` (eqs. 20-27);
    returns the observation's log-likelihood (eq. 27)."""
    b = B[i]
    b[0, 5] = sr
    b[1, 5] = 0.0
    b[0, 6] = 0.0
    b[1, 6] = sb
    # S_y = tria(b) is the Cholesky factor of b b^T (unique: b b^T >= R > 0); G = the Gram of the
    # columns after S_yx1, whose factor L_G stands in for them in the pose update below.
    g00 = 0.0
    g01 = 0.0
    g11 = 0.0
    for c in range(3, 12):
        g00 += b[0, c] * b[0, c]
        g01 += b[0, c] * b[1, c]
        g11 += b[1, c] * b[1, c]
    f00 = g00
    f01 = g01
    f11 = g11
    for c in range(3):
        f00 += b[0, c] * b[0, c]
        f01 += b[0, c] * b[1, c]
        f11 += b[1, c] * b[1, c]
    q00, q10, q11 = kn.chol2(f00, f01, f11)
    lg00, lg10, lg11 = kn.chol2(g00, g01, g11)
    e0 = z[j, 0] - Y[i, 0]
    e1 = kn.wrap(z[j, 1] - Y[i, 1])
    y0 = e0 / q00
    y1 = (e1 - q10 * y0) / q11
    nis[i, j] = y0 * y0 + y1 * y1
    ll = kn.gauss_loglik2(q00, q10, q11, e0, e1)
    # gain K (3, 2) = S_x S_yx1^T (S_y S_y^T)^-1, then the square-root update
    for r in range(3):
        p0 = 0.0
        p1 = 0.0
        for c in range(r + 1):
            p0 += sx[i, r, c] * b[0, c]
            p1 += sx[i, r, c] * b[1, c]
        k0, k1 = gain2(q00, q10, q11, p0, p1)
        pv[r] = k0 * e0 + k1 * e1
        for c in range(3):
            a3[r, c] = sx[i, r, c] - (k0 * b[0, c] + k1 * b[1, c])
        # [K b_3, ..., K b_11] has the Gram K G K^T = (K L_G)(K L_G)^T: two columns instead of nine
        a3[r, 3] = k0 * lg00 + k1 * lg10
        a3[r, 4] = k1 * lg11
    poses[i, 0] = poses[i, 0] + pv[0]
    poses[i, 1] = poses[i, 1] + pv[1]
    poses[i, 2] = kn.wrap(poses[i, 2] + pv[2])
    t = tria35(
        a3[0, 0], a3[0, 1], a3[0, 2], a3[0, 3], a3[0, 4], a3[1, 0], a3[1, 1], a3[1, 2], a3[1, 3], a3[1, 4],
        a3[2, 0], a3[2, 1], a3[2, 2], a3[2, 3], a3[2, 4],
    )
    for r in range(3):
        for c in range(3):
            sx[i, r, c] = t[3 * r + c]
    return ll


@njit(cache=True, nogil=True)
def _observation_step(poses, sx, lm_mean, lm_sqrt, lm_count, kind, slot, z, sr, sb, normals, h, nis, ll):
    """SOFastSLAM observation step of every particle in place (eqs. 11-16, 20-37), stage by stage over the
    particles (the points of every particle, then every update: independent work side by side; each
    particle's operations and their order are those of the per-particle loop); ``ll`` (M,) log-likelihoods."""
    m = poses.shape[0]
    k = z.shape[0]
    B = np.empty((m, 2, 12))
    Y = np.empty((m, 2))
    a3 = np.empty((3, 5))  # [S_x - K S_yx1 (3), K L_G (2)], triangularised by _small_tria.tria35
    B2 = np.empty((m, 2, 6))
    Y2 = np.empty((m, 2))
    a2 = np.empty((2, 4))
    ai = np.empty((2, 4))  # scratch of landmark_init
    pv = np.empty(3)
    for i in range(m):
        ll[i] = 0.0
        for j in range(k):
            nis[i, j] = np.nan
    for j in range(k):
        for i in range(m):
            if kind[i, j] == 1:
                _proposal_evals(i, j, poses, sx, lm_mean, lm_sqrt, slot, h, B, Y)
        for i in range(m):
            if kind[i, j] == 1:
                ll[i] += _proposal_update(i, j, poses, sx, z, sr, sb, B, Y, nis, a3, pv)
    for i in range(m):
        sample = False
        for j in range(k):
            if kind[i, j] == 1 or kind[i, j] == 2:
                sample = True
        if sample:
            n0 = normals[i, 0]
            n1 = normals[i, 1]
            n2 = normals[i, 2]
            poses[i, 0] = poses[i, 0] + sx[i, 0, 0] * n0
            poses[i, 1] = poses[i, 1] + (sx[i, 1, 0] * n0 + sx[i, 1, 1] * n1)
            poses[i, 2] = kn.wrap(poses[i, 2] + sx[i, 2, 0] * n0 + sx[i, 2, 1] * n1 + sx[i, 2, 2] * n2)
            for r in range(3):
                for c in range(3):
                    sx[i, r, c] = 0.0
    # landmarks given the sampled pose
    for j in range(k):
        for i in range(m):
            if kind[i, j] == 1:
                px, py, pt = poses[i, 0], poses[i, 1], poses[i, 2]
                landmark_evals(i, slot[i, j], px, py, pt, lm_mean, lm_sqrt, sr, sb, h, B2, Y2)
        for i in range(m):
            s = slot[i, j]
            if kind[i, j] == 1:
                landmark_update(i, s, z[j, 0], z[j, 1], lm_mean, lm_sqrt, B2, Y2, a2, pv)
                lm_count[i, s] += 1
            elif kind[i, j] == 2:
                px, py, pt = poses[i, 0], poses[i, 1], poses[i, 2]
                landmark_init(i, s, px, py, pt, z[j, 0], z[j, 1], lm_mean, lm_sqrt, sr, sb, h, ai)


@njit(cache=True, nogil=True)
def update_kernel(poses, sx, lm_mean, lm_sqrt, lm_count, kind, slot, z, sr, sb, normals, h, loglik, nis):
    """SOFastSLAM observation step for every particle, in place (eqs. 11-16, 20-37).

    ``kind``/``slot`` (M, k) from the association (1 known, 2 new with its slot allocated,
    0 ignored); ``normals`` (M, 3) pre-drawn standard normals for the pose sample;
    outputs ``loglik`` (M,) (eq. 27 summed over known landmarks) and ``nis`` (M, k).
    """
    _observation_step(poses, sx, lm_mean, lm_sqrt, lm_count, kind, slot, z, sr, sb, normals, h, nis, loglik)


#: Largest landmark id the fused epoch takes (its id -> first-observation table has this many + 1 rows).
MAX_FUSED_ID = 1 << 16


@njit(cache=True, nogil=True)
def epoch_known_kernel(
    ids, max_landmarks, lm_ids, n_lm, lm_count, lm_misses, lm_mean, lm_sqrt, poses, sx, log_weights,
    z, sr, sb, normals, h, kind, slot, nis,
):  # fmt: skip
    """One epoch with known ids ``ids`` (k,), in place; returns the index of the highest weight before it,
    or -1 (nothing touched) when it does not apply: ``ids`` not all in ``[0, MAX_FUSED_ID]``, or no room
    for ``k`` new slots after the used ones (``max(n_lm) + k`` > the capacity; the caller then grows the
    arrays in its separate passes).

    ``_association_kernels.associate_allocate_known`` (``kind``/``slot`` as ``associate_known``
    over the first ``max(n_lm)`` slots, the full-map rule, new slots as ``allocate_new``), then
    :func:`_observation_step` and ``log_weights += loglik``.
    Returns the first argmax of ``log_weights`` before the update.
    """
    m = poses.shape[0]
    k = ids.shape[0]
    if k != z.shape[0]:
        return -1
    for j in range(k):
        if ids[j] < 0 or ids[j] > MAX_FUSED_ID:
            return -1
    n_used = 0
    for i in range(m):
        if n_lm[i] > n_used:
            n_used = n_lm[i]
    if n_used + k > lm_ids.shape[1]:
        return -1
    best = 0
    for i in range(1, m):
        if log_weights[i] > log_weights[best]:
            best = i
    ak.associate_allocate_known(
        ids, n_used, max_landmarks, lm_ids, n_lm, lm_count, lm_misses, lm_mean, lm_sqrt, kind, slot
    )
    ll = np.empty(m)
    _observation_step(poses, sx, lm_mean, lm_sqrt, lm_count, kind, slot, z, sr, sb, normals, h, nis, ll)
    for i in range(m):
        log_weights[i] += ll[i]
    return best
