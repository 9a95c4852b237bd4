"""Data association for the particle filters, vectorised over particles.

Result of every association: ``kind (M, k)`` int8 and ``slot (M, k)`` int64 per particle and
observation: ``KNOWN`` (update landmark ``slot``), ``NEW`` (start a landmark; ``slot`` filled
by :func:`allocate_new`), ``OUTLIER`` (ignored).

- Known ids (the paper's setting): :func:`associate_known` maps each id to the particle's slot
  (a compiled scan, ``_association_kernels.find_slots_kernel``, same result as
  ``particles.find_slots``).
- Unknown: :func:`associate_ml` per particle maximum likelihood: the squared Mahalanobis
  distance ``d2 = nu^T S^-1 nu`` with ``S = H_m P_m H_m^T + H_v P_v H_v^T + R`` (first-order
  innovation covariance, used only for gating) of every observation to every landmark; the
  smallest ``d2 < gate_chi2`` associates (landmarks already taken in this epoch are excluded),
  ``d2 >= new_landmark_chi2`` for all landmarks starts a new one, anything in between is
  ambiguous and rejected as an outlier. Backends: ``"numba"`` (default,
  ``_association_kernels.associate_ml_epoch``: a range/Euclidean pre-gate, then the exact distance
  for the few pairs that can pass; particles whose decision is within 1e-9 of a tie are redone by the
  reference, so the decisions are always the reference's) and ``"numpy"`` (the reference,
  :func:`associate_ml_numpy`: all (M, k, n) distances). ``BACKEND`` holds the default.
- Optional pruning (:func:`update_misses`): landmarks seen at most ``max_count`` times that are
  predicted inside the sensor's range and FOV but missed in ``misses`` consecutive epochs are
  deleted (spurious landmarks from outliers).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from . import _association_kernels as ak
from . import particles as pc
from .angles import wrap

__all__ = [
    "KNOWN",
    "NEW",
    "OUTLIER",
    "BACKEND",
    "associate_known",
    "associate_ml",
    "associate_ml_numpy",
    "allocate_new",
    "update_misses",
    "mahalanobis2",
]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

OUTLIER = 0
KNOWN = 1
NEW = 2
assert (ak.OUTLIER, ak.KNOWN, ak.NEW) == (OUTLIER, KNOWN, NEW)

#: default backend of :func:`associate_ml` ("numba" | "numpy"); tests switch it to compare the two
BACKEND = "numba"
#: relative distance to a tie (a gate, or the runner-up of a match) below which the numba backend
#: hands a particle to the numpy reference (its distances may differ from numpy's in the last bits)
TIE_TOL = 1e-9
#: counters of the numba backend (pairs evaluated exactly, landmarks inside the range ring,
#: particles handed to the reference), accumulated over the process; for tests and profiling
STATS = np.zeros(3, dtype=np.int64)


def associate_known(ps: pc.ParticleSet, ids: IntArray) -> tuple[NDArray[np.int8], IntArray]:
    """Known association: ``KNOWN`` with the particle's slot for ids it has, ``NEW`` otherwise.

    Repeated ids within one epoch: the first occurrence of a new id is ``NEW``, later ones
    are ``OUTLIER`` (a landmark cannot be created twice).
    """
    ids = np.ascontiguousarray(ids, dtype=np.int64).reshape(-1)
    slot = np.full((ps.m, ids.shape[0]), -1, dtype=np.int64)
    if ids.shape[0] == 0 or ps.max_landmarks == 0:
        pass
    elif ids.min() < 0 or ids.max() > 1 << 16:
        slot = pc.find_slots(ps, ids)  # the reference (ids -1 match free slots; huge ids: no table)
    else:
        ak.find_slots_kernel(ps.lm_ids, ps.max_landmarks, ids, slot)  # == pc.find_slots(ps, ids)
    kind = np.where(slot >= 0, KNOWN, NEW).astype(np.int8)
    _, first = np.unique(ids, return_index=True)
    dup = np.ones(ids.shape[0], dtype=bool)
    dup[first] = False
    if dup.any():
        sub = kind[:, dup]
        sub[sub == NEW] = OUTLIER
        kind[:, dup] = sub
    return kind, slot


def mahalanobis2(
    poses: Array,
    lm_mean: Array,
    lm_sqrt: Array,
    z: Array,
    sigma_r: float,
    sigma_b: float,
    pose_sqrt: Array | None = None,
) -> Array:
    """Squared Mahalanobis distances ``(M, k, n)`` of observations z (k, 2) to landmarks (M, n, 2).

    Innovations wrap the bearing; ``S = H_m P_m H_m^T (+ H_v P_v H_v^T) + R`` with a closed-form
    2x2 Cholesky factor (no inverse).
    """
    dx = lm_mean[..., 0] - poses[:, None, 0]
    dy = lm_mean[..., 1] - poses[:, None, 1]
    d2 = np.maximum(dx * dx + dy * dy, 1e-300)
    d = np.sqrt(d2)
    zr = d
    zb = wrap(np.arctan2(dy, dx) - poses[:, None, 2])
    # H_m = [[dx/d, dy/d], [-dy/d2, dx/d2]];  A = H_m S_m  -> S = A A^T + ...
    h00, h01, h10, h11 = dx / d, dy / d, -dy / d2, dx / d2
    s = lm_sqrt
    a00 = h00 * s[..., 0, 0] + h01 * s[..., 1, 0]
    a01 = h01 * s[..., 1, 1]
    a10 = h10 * s[..., 0, 0] + h11 * s[..., 1, 0]
    a11 = h11 * s[..., 1, 1]
    c00 = a00 * a00 + a01 * a01 + sigma_r * sigma_r
    c01 = a00 * a10 + a01 * a11
    c11 = a10 * a10 + a11 * a11 + sigma_b * sigma_b
    if pose_sqrt is not None:
        # H_v = [[-dx/d, -dy/d, 0], [dy/d2, -dx/d2, -1]];  B = H_v S_v
        hv = np.stack(
            [np.stack([-h00, -h01, np.zeros_like(d)], -1), np.stack([-h10, -h11, -np.ones_like(d)], -1)], -2
        )  # (M, n, 2, 3)
        b = hv @ pose_sqrt[:, None]  # (M, n, 2, 3)
        c00 = c00 + (b[..., 0, :] ** 2).sum(-1)
        c01 = c01 + (b[..., 0, :] * b[..., 1, :]).sum(-1)
        c11 = c11 + (b[..., 1, :] ** 2).sum(-1)
    l00 = np.sqrt(c00)
    l10 = c01 / l00
    l11 = np.sqrt(np.maximum(c11 - l10 * l10, 1e-300))
    e0 = z[None, :, None, 0] - zr[:, None, :]
    e1 = wrap(z[None, :, None, 1] - zb[:, None, :])
    y0 = e0 / l00[:, None, :]
    y1 = (e1 - l10[:, None, :] * y0) / l11[:, None, :]
    return y0 * y0 + y1 * y1


def associate_ml(
    ps: pc.ParticleSet,
    z: Array,
    sigma_r: float,
    sigma_b: float,
    gate_chi2: float = 9.21,
    new_landmark_chi2: float = 25.0,
    pose_sqrt: Array | None = None,
    poses: Array | None = None,
    backend: str | None = None,
) -> tuple[NDArray[np.int8], IntArray]:
    """Per-particle maximum-likelihood association with a chi-square gate (see module docstring).

    ``backend``: "numba" | "numpy" (default :data:`BACKEND`); both give the same decisions.
    """
    z = np.ascontiguousarray(z, dtype=np.float64).reshape(-1, 2)
    m, k = ps.m, z.shape[0]
    n = ps.max_landmarks
    p = ps.poses if poses is None else np.asarray(poses, dtype=np.float64)
    backend = BACKEND if backend is None else backend
    if backend not in ("numba", "numpy"):
        raise ValueError(f"association backend must be 'numba' or 'numpy', got {backend!r}")
    if n == 0 or k == 0:
        return np.full((m, k), NEW, dtype=np.int8), np.full((m, k), -1, dtype=np.int64)
    if backend == "numpy" or not np.all(np.isfinite(z)):
        return associate_ml_numpy(
            p, ps.lm_mean, ps.lm_sqrt, ps.lm_ids, n, z, sigma_r, sigma_b, gate_chi2, new_landmark_chi2, pose_sqrt
        )
    kind = np.empty((m, k), dtype=np.int8)
    slot = np.empty((m, k), dtype=np.int64)
    flag = np.empty(m, dtype=np.bool_)
    has_pose = pose_sqrt is not None
    psq = np.ascontiguousarray(pose_sqrt, dtype=np.float64) if has_pose else np.zeros((1, 3, 3))
    ak.associate_ml_epoch(
        np.ascontiguousarray(p), ps.lm_mean, ps.lm_sqrt, ps.lm_ids, n, z, float(sigma_r), float(sigma_b),
        float(gate_chi2), float(new_landmark_chi2), psq, has_pose, TIE_TOL, kind, slot, flag, STATS,
    )  # fmt: skip
    if flag.any():
        r = np.flatnonzero(flag)
        kr, sr_ = associate_ml_numpy(
            p[r], ps.lm_mean[r], ps.lm_sqrt[r], ps.lm_ids[r], n, z, sigma_r, sigma_b, gate_chi2, new_landmark_chi2,
            None if pose_sqrt is None else pose_sqrt[r],
        )  # fmt: skip
        kind[r] = kr
        slot[r] = sr_
    return kind, slot


def associate_ml_numpy(
    poses: Array,
    lm_mean: Array,
    lm_sqrt: Array,
    lm_ids: IntArray,
    n: int,
    z: Array,
    sigma_r: float,
    sigma_b: float,
    gate_chi2: float = 9.21,
    new_landmark_chi2: float = 25.0,
    pose_sqrt: Array | None = None,
) -> tuple[NDArray[np.int8], IntArray]:
    """The numpy reference of :func:`associate_ml` on arrays (particles' first ``n`` slots): every distance."""
    z = np.asarray(z, dtype=np.float64).reshape(-1, 2)
    m, k = poses.shape[0], z.shape[0]
    kind = np.full((m, k), NEW, dtype=np.int8)
    slot = np.full((m, k), -1, dtype=np.int64)
    if n == 0 or k == 0:
        return kind, slot
    d2 = mahalanobis2(poses, lm_mean[:, :n], lm_sqrt[:, :n], z, sigma_r, sigma_b, pose_sqrt)
    d2 = np.where((lm_ids[:, :n] >= 0)[:, None, :], d2, np.inf)
    rows = np.arange(m)
    for j in range(k):
        dj = d2[:, j, :]
        best = np.argmin(dj, axis=1)
        dmin = dj[rows, best]
        known = dmin < gate_chi2
        new = dmin >= new_landmark_chi2
        kind[:, j] = np.where(known, KNOWN, np.where(new, NEW, OUTLIER))
        slot[known, j] = best[known]
        d2[rows[known], :, best[known]] = np.inf  # exclusive: one observation per landmark per epoch
    return kind, slot


def allocate_new(
    ps: pc.ParticleSet, kind: NDArray[np.int8], slot: IntArray, ids: IntArray | None = None
) -> IntArray:
    """Allocate slots for the ``NEW`` entries (placeholder means/sqrts, count 1); returns the filled ``slot``.

    ``ids`` (k,): the landmark ids for known association; ``None``: ids = slot index.
    The estimator then writes the initial mean and square root into those slots.
    """
    rows, cols = np.nonzero(kind == NEW)
    slot = slot.copy()
    if rows.size == 0:
        return slot
    order = np.lexsort((cols, rows))
    rows, cols = rows[order], cols[order]
    lid = None if ids is None else np.asarray(ids, dtype=np.int64)[cols]
    new_slots = pc.add_landmarks(ps, rows, np.zeros((rows.size, 2)), np.zeros((rows.size, 2, 2)), lid)
    slot[rows, cols] = new_slots
    return slot


def update_misses(
    ps: pc.ParticleSet,
    kind: NDArray[np.int8],
    slot: IntArray,
    max_range_m: float,
    fov_rad: float,
    misses: int,
    max_count: int = 1,
) -> int:
    """Count epochs in which a landmark was predicted visible but unseen; prune; return how many were deleted.

    Landmarks observed this epoch (``KNOWN``/``NEW``) have their miss counter reset.
    """
    n = ps.max_landmarks
    if n == 0 or misses <= 0:
        return 0
    m = ps.m
    dx = ps.lm_mean[:, :n, 0] - ps.poses[:, None, 0]
    dy = ps.lm_mean[:, :n, 1] - ps.poses[:, None, 1]
    rng_ = np.hypot(dx, dy)
    brg = wrap(np.arctan2(dy, dx) - ps.poses[:, None, 2])
    active = ps.lm_ids[:, :n] >= 0
    visible = active & (rng_ < max_range_m) & (np.abs(brg) <= 0.5 * fov_rad)
    seen = np.zeros((m, n), dtype=bool)
    rr, cc = np.nonzero((kind == KNOWN) | (kind == NEW))
    seen[rr, slot[rr, cc]] = True
    mis = ps.lm_misses[:, :n]
    mis[seen] = 0
    mis[visible & ~seen] += 1
    dead = active & (mis >= misses) & (ps.lm_count[:, :n] <= max_count)
    if dead.any():
        r, c = np.nonzero(dead)
        pc.delete_landmarks(ps, r, c)
    return int(dead.sum())
