"""Compiled maximum-likelihood data association (numba, ``cache=True, nogil=True``).

:func:`associate_ml_epoch` gives the decisions of the numpy reference
``estimators.association.associate_ml_numpy`` (``KNOWN`` below ``gate_chi2`` with the slot of the
smallest squared Mahalanobis distance, ``NEW`` when every distance is ``>= new_landmark_chi2``,
``OUTLIER`` in between, one observation per landmark per epoch, observations in order), looping
over particles, landmarks and observations without (M, k, n) temporaries. Only pairs that can
have ``d2 < new_landmark_chi2`` are evaluated exactly; the others cannot change a decision
(a landmark at or beyond the new-landmark gate is never the match, and ``NEW`` only needs the
minimum to be at or beyond that gate).

Pre-gate (a lower bound on ``d2 = e^T S^-1 e``, ``e = (dr, db)``, ``S`` the first-order innovation
covariance of the reference): with ``P_m = L L^T`` (landmark), ``P_v = S_v S_v^T`` (pose) and
``rho`` the predicted range,

- ``S_00 <= A0 = tr P_m + ||S_v[:2]||_F^2 + sigma_r^2`` (``H_m``'s range row and the x-y part of
  ``H_v``'s are unit vectors), and ``d2 >= dr^2 / S_00``: a landmark whose range differs from an
  observed range by more than ``sqrt(c A0)`` cannot pass (``c = new_landmark_chi2`` with a margin);
  landmarks outside ``[r_min - sqrt(c A0), r_max + sqrt(c A0)]`` are skipped for all observations;
- ``S_11 <= A1 = (tr P_m + tr P_v) / rho^2 + tr P_v + sigma_b^2``, and with the Euclidean distance
  ``D`` between the landmark mean and the observation's implied position,
  ``D^2 = dr^2 + 4 rho r sin^2(db / 2) <= dr^2 + rho r db^2``, so (weighting the bearing by
  ``sqrt(rho r)``) ``d2 >= D^2 / (S_00 + rho r S_11) >= D^2 / (A0 + rho r A1)``.

The margin (``1e-3`` relative) is far above the rounding of either side, so a skipped pair's
reference ``d2`` is beyond the new-landmark gate.

Exact distances follow the reference's formulas operation by operation, but numpy's ``arctan2``
(SIMD) and ``matmul`` (BLAS, with FMA) may differ from scalar code in the last bits. So the kernel
flags a particle whose decision is within a relative ``tol`` of a tie: a minimum near either gate,
or a runner-up near the minimum when it associates (or a NaN). The caller recomputes flagged
particles with the numpy reference, so the decisions are the reference's in every case.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import kernels as kn

__all__ = ["associate_ml_epoch", "find_slots_kernel", "associate_allocate_known", "PREGATE_MARGIN"]

OUTLIER = 0
KNOWN = 1
NEW = 2

#: relative margin of the pre-gate over ``new_landmark_chi2``
PREGATE_MARGIN = 1e-3


@njit(cache=True, nogil=True)
def _exact_d2(
    x: float, y: float, th: float, mx: float, my: float, s00: float, s10: float, s11: float,
    sv: np.ndarray, has_pose: bool, sigma_r: float, sigma_b: float, r: float, b: float,
) -> float:
    """The reference's ``mahalanobis2`` for one pair, in the same order of operations."""
    dx = mx - x
    dy = my - y
    q = dx * dx + dy * dy
    q = max(q, 1e-300)
    d = math.sqrt(q)
    zb = kn.wrap(math.atan2(dy, dx) - th)
    h00 = dx / d
    h01 = dy / d
    h10 = -dy / q
    h11 = dx / q
    a00 = h00 * s00 + h01 * s10
    a01 = h01 * s11
    a10 = h10 * s00 + h11 * s10
    a11 = h11 * s11
    c00 = a00 * a00 + a01 * a01 + sigma_r * sigma_r
    c01 = a00 * a10 + a01 * a11
    c11 = a10 * a10 + a11 * a11 + sigma_b * sigma_b
    if has_pose:
        # B = H_v S_v with H_v = [[-h00, -h01, 0], [-h10, -h11, -1]]
        b00 = -h00 * sv[0, 0] + -h01 * sv[1, 0] + 0.0 * sv[2, 0]
        b01 = -h00 * sv[0, 1] + -h01 * sv[1, 1] + 0.0 * sv[2, 1]
        b02 = -h00 * sv[0, 2] + -h01 * sv[1, 2] + 0.0 * sv[2, 2]
        b10 = -h10 * sv[0, 0] + -h11 * sv[1, 0] + -1.0 * sv[2, 0]
        b11 = -h10 * sv[0, 1] + -h11 * sv[1, 1] + -1.0 * sv[2, 1]
        b12 = -h10 * sv[0, 2] + -h11 * sv[1, 2] + -1.0 * sv[2, 2]
        c00 = c00 + (b00 * b00 + b01 * b01 + b02 * b02)
        c01 = c01 + (b00 * b10 + b01 * b11 + b02 * b12)
        c11 = c11 + (b10 * b10 + b11 * b11 + b12 * b12)
    l00 = math.sqrt(c00)
    l10 = c01 / l00
    l11 = math.sqrt(max(c11 - l10 * l10, 1e-300))
    y0, y1 = kn.solve_lower2(l00, l10, l11, r - d, kn.wrap(b - zb))
    return y0 * y0 + y1 * y1


@njit(cache=True, nogil=True)
def associate_ml_epoch(
    poses: np.ndarray,
    lm_mean: np.ndarray,
    lm_sqrt: np.ndarray,
    lm_ids: np.ndarray,
    n: int,
    z: np.ndarray,
    sigma_r: float,
    sigma_b: float,
    gate_chi2: float,
    new_landmark_chi2: float,
    pose_sqrt: np.ndarray,
    has_pose: bool,
    tol: float,
    kind: np.ndarray,
    slot: np.ndarray,
    flag: np.ndarray,
    stats: np.ndarray,
) -> None:
    """ML association of ``z`` (k, 2) for every particle into ``kind``/``slot`` (M, k); see the module docstring.

    ``pose_sqrt`` (M, 3, 3) is read only when ``has_pose``. ``flag[i]`` is set where particle i's
    decisions are within ``tol`` of a tie (its ``kind``/``slot`` rows are then unspecified).
    ``stats``: [pairs evaluated exactly, landmarks past the range ring, particles flagged].
    """
    m = poses.shape[0]
    k = z.shape[0]
    sr2 = sigma_r * sigma_r
    sb2 = sigma_b * sigma_b
    c = new_landmark_chi2 * (1.0 + PREGATE_MARGIN)
    rmin = np.inf
    rmax = -np.inf
    for j in range(k):
        rmin = min(rmin, z[j, 0])
        rmax = max(rmax, z[j, 0])
    px = np.empty(k)
    py = np.empty(k)
    cand_j = np.empty(k * n, dtype=np.int64)
    cand_s = np.empty(k * n, dtype=np.int64)
    cand_d = np.empty(k * n)
    taken = np.zeros(n, dtype=np.int64)  # == i + 1: taken in this epoch by particle i
    n_exact = 0
    n_ring = 0
    n_flag = 0
    for i in range(m):
        x = poses[i, 0]
        y = poses[i, 1]
        th = poses[i, 2]
        flag[i] = False
        for j in range(k):
            kind[i, j] = NEW
            slot[i, j] = -1
        sv = pose_sqrt[i] if has_pose else pose_sqrt[0]
        txy = 0.0
        tv = 0.0
        if has_pose:
            for a in range(2):
                for bb in range(3):
                    txy += sv[a, bb] * sv[a, bb]
            tv = txy + sv[2, 0] * sv[2, 0] + sv[2, 1] * sv[2, 1] + sv[2, 2] * sv[2, 2]
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th) and math.isfinite(tv)):
            flag[i] = True
            n_flag += 1
            continue
        for j in range(k):
            px[j], py[j] = kn.observe_inverse(x, y, th, z[j, 0], z[j, 1])
        nc = 0
        bad = False
        for s in range(n):
            if lm_ids[i, s] < 0:
                continue
            mx = lm_mean[i, s, 0]
            my = lm_mean[i, s, 1]
            s00 = lm_sqrt[i, s, 0, 0]
            s10 = lm_sqrt[i, s, 1, 0]
            s11 = lm_sqrt[i, s, 1, 1]
            dx = mx - x
            dy = my - y
            q = dx * dx + dy * dy
            tm = s00 * s00 + s10 * s10 + s11 * s11
            if not (math.isfinite(q) and math.isfinite(tm)):
                bad = True
                break
            rho = math.sqrt(q)
            g2 = c * (tm + txy + sr2)
            g = math.sqrt(g2)
            if rho > rmax + g or rho < rmin - g:
                continue
            n_ring += 1
            a0 = tm + txy + sr2
            a1 = (tm + tv) / q + tv + sb2  # q == 0: inf, nothing skipped
            for j in range(k):
                r = z[j, 0]
                er = r - rho
                if er * er > g2:
                    continue
                if r >= 0.0:
                    ex = mx - px[j]
                    ey = my - py[j]
                    if ex * ex + ey * ey > c * (a0 + rho * r * a1):
                        continue
                d2 = _exact_d2(x, y, th, mx, my, s00, s10, s11, sv, has_pose, sigma_r, sigma_b, r, z[j, 1])
                n_exact += 1
                if not (d2 == d2):
                    bad = True
                    break
                cand_j[nc] = j
                cand_s[nc] = s
                cand_d[nc] = d2
                nc += 1
            if bad:
                break
        if bad:
            flag[i] = True
            n_flag += 1
            continue
        stamp = i + 1
        for j in range(k):
            best = -1
            dmin = np.inf
            d2nd = np.inf
            for t in range(nc):
                if cand_j[t] != j or taken[cand_s[t]] == stamp:
                    continue
                d = cand_d[t]
                if d < dmin:
                    d2nd = dmin
                    dmin = d
                    best = cand_s[t]
                elif d < d2nd:
                    d2nd = d
            if abs(dmin - gate_chi2) <= tol * gate_chi2 or abs(dmin - new_landmark_chi2) <= tol * new_landmark_chi2:
                bad = True
                break
            if dmin < gate_chi2:
                if d2nd - dmin <= tol * max(1.0, d2nd) and d2nd < np.inf:
                    bad = True
                    break
                kind[i, j] = KNOWN
                slot[i, j] = best
                taken[best] = stamp
            elif dmin >= new_landmark_chi2:
                kind[i, j] = NEW
            else:
                kind[i, j] = OUTLIER
        if bad:
            flag[i] = True
            n_flag += 1
    stats[0] += n_exact
    stats[1] += n_ring
    stats[2] += n_flag


@njit(cache=True, nogil=True)
def _first_observations(ids: np.ndarray) -> tuple[np.ndarray, int]:
    """``(first, uniq)``: ``first[id]`` = the first observation with that id (-1: none; ids >= 0), and how
    many distinct ids there are."""
    top = 0
    for j in range(ids.shape[0]):
        top = max(top, ids[j])
    first = np.full(top + 1, -1, dtype=np.int64)
    uniq = 0
    for j in range(ids.shape[0]):
        if first[ids[j]] < 0:
            first[ids[j]] = j
            uniq += 1
    return first, uniq


@njit(cache=True, nogil=True)
def _first_slots(lm_ids_row: np.ndarray, n: int, first: np.ndarray, uniq: int, out_row: np.ndarray) -> None:
    """``out_row[j]`` = the first slot < n holding the id of observation j, for the first observation of
    each id (:func:`_first_observations`); -1 otherwise. One pass over the slots, stopping when all are found."""
    top = first.shape[0] - 1
    for j in range(out_row.shape[0]):
        out_row[j] = -1
    found = 0
    for s in range(n):
        v = lm_ids_row[s]
        if v < 0 or v > top:
            continue
        j = first[v]
        if j >= 0 and out_row[j] < 0:
            out_row[j] = s
            found += 1
            if found == uniq:
                break


@njit(cache=True, nogil=True)
def find_slots_kernel(lm_ids: np.ndarray, n: int, ids: np.ndarray, out: np.ndarray) -> None:
    """``out[i, j]`` = first slot s < n of particle i with ``lm_ids[i, s] == ids[j]``, else -1 (``ids >= 0``).

    One pass over each particle's slots with an id -> observation table (``particles.find_slots``'
    result without its (M, n) temporaries per id); repeated ids get the same slot.
    """
    m = lm_ids.shape[0]
    k = ids.shape[0]
    first, uniq = _first_observations(ids)
    for i in range(m):
        _first_slots(lm_ids[i], n, first, uniq, out[i])
        for j in range(k):
            out[i, j] = out[i, first[ids[j]]]


@njit(cache=True, nogil=True)
def associate_allocate_known(
    ids, n_used, max_landmarks, lm_ids, n_lm, lm_count, lm_misses, lm_mean, lm_sqrt, kind, slot
):
    """Known ids ``ids`` (k,) >= 0 for every particle, in place: ``association.associate_known`` (slot lookup
    over the first ``n_used`` slots as :func:`find_slots_kernel`, repeated new ids after the first ->
    outlier), new ids of a particle holding ``max_landmarks`` or more -> outlier, then the new slots as
    ``association.allocate_new`` (in observation order; count 1, zeros; the caller guarantees the capacity).
    """
    m = lm_ids.shape[0]
    k = ids.shape[0]
    first, uniq = _first_observations(ids)
    for i in range(m):
        _first_slots(lm_ids[i], n_used, first, uniq, slot[i])
        full = n_lm[i] >= max_landmarks
        for j in range(k):
            s = slot[i, first[ids[j]]]
            slot[i, j] = s
            if s >= 0:
                kind[i, j] = 1
            elif first[ids[j]] != j or full:
                kind[i, j] = 0
            else:
                kind[i, j] = 2
        for j in range(k):
            if kind[i, j] == 2:
                s = n_lm[i]
                n_lm[i] = s + 1
                lm_mean[i, s, 0] = 0.0
                lm_mean[i, s, 1] = 0.0
                for r in range(2):
                    for c in range(2):
                        lm_sqrt[i, s, r, c] = 0.0
                lm_count[i, s] = 1
                lm_misses[i, s] = 0
                lm_ids[i, s] = ids[j]
                slot[i, j] = s
