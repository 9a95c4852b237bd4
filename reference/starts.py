"""Initial guesses of the batch smoother (``reference.smoother.smooth_multistart``) and densified paths.

A :class:`Start` is the pose after every control and a landmark guess; :func:`causal_start` builds
one from the causal iSAM2 pass, :func:`path_start` from a filter's path, both through
:func:`densify` (anchor poses carried between anchors by the dead-reckoned motion).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.sequence import Sequence

from . import se2
from .causal import CausalResult
from .errors import ReferenceInputError
from .keyframes import control_increments, dead_reckoning

__all__ = ["Start", "densify", "causal_start", "path_start"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Start:
    """An initial guess for :func:`smooth_multistart`.

    ``poses``: the pose after each control, (N, 3) or (N + 1, 3) with the initial pose first;
    None = dead reckoning. ``landmarks``: ``(ids, xy)`` guesses; landmarks missing from it (or
    None) start at the inverse observation of their first sighting from the start's poses.
    """

    poses: ArrayLike | None = None
    landmarks: tuple[ArrayLike, ArrayLike] | None = None


def densify(seq: Sequence, anchor_control_index: ArrayLike, anchor_poses: ArrayLike) -> Array:
    """Pose after every number of controls (N + 1, 3) from poses known after some numbers of controls.

    Each control's pose is the latest anchor at or before it (the last of equal indices) composed
    with the dead-reckoned motion since; before the first anchor, the initial pose.
    """
    ci = np.asarray(anchor_control_index, dtype=np.int64)
    ap = np.asarray(anchor_poses, dtype=np.float64).reshape(-1, 3)
    if ci.shape != (ap.shape[0],):
        raise ReferenceInputError(f"anchors: {ci.shape[0]} control indices for {ap.shape[0]} poses")
    n = seq.n_controls
    if ci.size and (ci.min() < 0 or ci.max() > n):
        raise ReferenceInputError(f"anchor control indices must lie in [0, {n}]")
    order = np.argsort(ci, kind="stable")
    ci = np.concatenate(([0], ci[order]))
    ap = np.vstack([np.asarray(seq.initial_pose, dtype=np.float64)[None], ap[order]])
    dr = dead_reckoning(seq.initial_pose, control_increments(seq))
    c = np.arange(n + 1)
    k = np.searchsorted(ci, c, side="right") - 1
    return se2.compose(ap[k], se2.between(dr[ci[k]], dr[c]))


def causal_start(seq: Sequence, causal: CausalResult) -> Start:
    """Start from the iSAM2 pass: its keyframe poses densified with the dead-reckoned motion, its final map."""
    return Start(densify(seq, causal.keyframe_control_index, causal.poses), (causal.landmark_ids, causal.landmarks))


def path_start(
    seq: Sequence,
    path: ArrayLike,
    path_epoch_index: ArrayLike,
    landmark_ids: ArrayLike | None = None,
    landmarks: ArrayLike | None = None,
) -> Start:
    """Start from a filter's path (pose after epoch ``path_epoch_index[i]``, e.g. its best particle's) and map.

    Keyframes between epochs follow the dead-reckoned motion; landmarks without a guess start at
    their first sighting from these poses.
    """
    p = np.asarray(path, dtype=np.float64).reshape(-1, 3)
    e = np.asarray(path_epoch_index, dtype=np.int64)
    if e.shape != (p.shape[0],):
        raise ReferenceInputError(f"path: {p.shape[0]} poses for {e.shape[0]} epoch indices")
    ok = (e >= 0) & (e < seq.n_epochs) & np.isfinite(p).all(axis=1)
    if not ok.any():
        raise ReferenceInputError("the path has no finite pose at an epoch of the sequence")
    poses = densify(seq, seq.epoch_control_index()[e[ok]], p[ok])
    lm = None
    if landmark_ids is not None and landmarks is not None:
        lm = (np.asarray(landmark_ids, dtype=np.int64), np.asarray(landmarks, dtype=np.float64).reshape(-1, 2))
    return Start(poses, lm)
