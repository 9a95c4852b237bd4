"""Per-observation landmark association for logs without ids, from a filter's result (numpy only).

The estimators do not record which landmark each observation was associated with. This rebuilds
the association of the highest-weight particle from what its ``Estimate`` does carry: its path
(one pose per update) and its final map. Observation ``z`` at epoch ``e`` is inverted from the
path pose, ``m_z = p + r (cos(th + b), sin(th + b))`` with covariance ``G_z R G_z^T``, and given
the id of the map landmark with the smallest squared Mahalanobis distance
``(m_z - m_j)^T (P_j + G_z R G_z^T)^-1 (m_z - m_j)`` if that is below ``gate_chi2``; within one
epoch each landmark is used at most once (greedy, closest first). Others get ``-1``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.models import observe_inverse
from estimators.sequence import Sequence

from .errors import ReferenceInputError
from .metrics import quadratic_form

__all__ = ["associate_to_map"]


def associate_to_map(
    seq: Sequence,
    path_xyt: ArrayLike,
    path_epochs: ArrayLike,
    landmark_ids: ArrayLike,
    landmarks_xy: ArrayLike,
    landmark_covs: ArrayLike,
    gate_chi2: float = 9.21,
) -> NDArray[np.int64]:
    """One landmark id per observation of ``seq`` (``-1`` = not associated); see the module doc.

    ``path_epochs[i]`` is the epoch (update call index) of path row ``i``.
    """
    path = np.asarray(path_xyt, dtype=np.float64).reshape(-1, 3)
    pe = np.asarray(path_epochs, dtype=np.int64)
    ids = np.asarray(landmark_ids, dtype=np.int64)
    lm = np.asarray(landmarks_xy, dtype=np.float64).reshape(-1, 2)
    lc = np.asarray(landmark_covs, dtype=np.float64).reshape(-1, 2, 2)
    if pe.shape != (path.shape[0],):
        raise ReferenceInputError(f"path_epochs must have shape ({path.shape[0]},), got {pe.shape}")
    if lm.shape[0] != ids.shape[0] or lc.shape[0] != ids.shape[0]:
        raise ReferenceInputError(f"landmark ids {ids.shape}, means {lm.shape}, covs {lc.shape} disagree")
    out = np.full(seq.n_observations, -1, dtype=np.int64)
    if ids.size == 0 or seq.n_observations == 0:
        return out
    pose_of_epoch = np.full((seq.n_epochs, 3), np.nan)
    ok = (pe >= 0) & (pe < seq.n_epochs)
    pose_of_epoch[pe[ok]] = path[ok]
    obs_epoch = np.repeat(np.arange(seq.n_epochs), np.diff(seq.obs_offsets))
    poses = pose_of_epoch[obs_epoch]
    have = np.isfinite(poses).all(axis=1)
    z = np.asarray(seq.obs_z, dtype=np.float64)
    m_z = observe_inverse(poses[have], z[have])
    a = poses[have, 2] + z[have, 1]
    r = z[have, 0]
    gz = np.empty((m_z.shape[0], 2, 2))
    gz[:, 0, 0] = np.cos(a)
    gz[:, 0, 1] = -r * np.sin(a)
    gz[:, 1, 0] = np.sin(a)
    gz[:, 1, 1] = r * np.cos(a)
    rz = np.diag([seq.sigma_range_m**2, seq.sigma_bearing_rad**2])
    obs_cov = gz @ rz @ np.swapaxes(gz, -1, -2)
    d2 = np.empty((m_z.shape[0], lm.shape[0]))  # (Q, L), in chunks to bound the temporaries on large maps
    step = max(1, 2_000_000 // max(lm.shape[0], 1))
    for a0 in range(0, m_z.shape[0], step):
        sl = slice(a0, a0 + step)
        d2[sl] = quadratic_form(m_z[sl, None, :] - lm[None, :, :], obs_cov[sl, None] + lc[None, :])
    rows = np.flatnonzero(have)
    epochs = obs_epoch[rows]
    for e in np.unique(epochs):
        sel = np.flatnonzero(epochs == e)
        sub = d2[sel]
        used: set[int] = set()
        for flat in np.argsort(sub, axis=None):
            i, j = divmod(int(flat), sub.shape[1])
            if sub[i, j] >= gate_chi2:
                break
            if out[rows[sel[i]]] >= 0 or j in used:
                continue
            out[rows[sel[i]]] = ids[j]
            used.add(j)
    return out
