"""Keyframe selection and control pre-integration for the reference factor graph (numpy only).

Keyframes are placed at every observation epoch, at the first and the last control, and at
least every ``max_gap`` control steps in between. The controls of each interval are
integrated through the estimators' own motion model (``estimators.models.motion``) and the
control-noise covariance ``Q = diag(control_noise^2)`` is propagated to the relative pose.

Propagation (first order, right perturbations as in GTSAM's ``BetweenFactor``): the pose
increment of control ``i`` is ``delta_i = f(0, u_i, dt_i)``; a control perturbation
``n_i ~ N(0, Q)`` moves it to ``delta_i Exp(D_i n_i)`` with the body-frame Jacobian ``D_i``
(central differences of ``f``). With ``S_i`` the pose from after control ``i`` to the end of
its interval, ``Sigma = sum_i Ad(S_i^-1) D_i Q D_i^T Ad(S_i^-1)^T``. This needs the motion
model to be SE(2)-equivariant (``f(T p, u) = T f(p, u)``), which holds for the bicycle,
unicycle and odometry models and is checked at run time. The covariance eigenvalues are
floored at ``floor_sigma^2`` (1 mm / 1 mrad by default): a relative pose over one or two
bicycle steps is (nearly) singular, which iSAM2 (no damping) rejects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.angles import wrap
from estimators.models import motion
from estimators.sequence import Sequence

from . import se2
from .errors import ReferenceInputError

__all__ = [
    "Keyframes",
    "select_keyframes",
    "DeadReckoning",
    "dead_reckoning",
    "preintegrate",
    "control_increments",
    "check_equivariance",
    "interval_covariances",
]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Keyframes:
    """Keyframe layout and pre-integrated relative motion of one sequence.

    ``control_index[k]`` is the number of controls integrated before keyframe ``k``
    (0 for the first, N for the last); ``epoch_keyframe[e]`` is the keyframe of epoch ``e``.
    ``rel_poses[k]`` / ``rel_covs[k]`` are the motion from keyframe ``k`` to ``k + 1`` in
    the body frame of ``k`` and its covariance in the tangent space at ``rel_poses[k]``.
    ``dead_reckoning[c]`` is the pose after ``c`` controls from the initial pose.
    """

    control_index: NDArray[np.int64]
    stamps_ns: NDArray[np.int64]
    epoch_keyframe: NDArray[np.int64]
    rel_poses: Array
    rel_covs: Array
    dead_reckoning: Array

    @property
    def n_keyframes(self) -> int:
        return int(self.control_index.shape[0])


def select_keyframes(n_controls: int, epoch_control_index: ArrayLike, max_gap: int) -> NDArray[np.int64]:
    """Sorted unique control indices of keyframes: 0, N, every epoch, and gaps of at most ``max_gap``."""
    if max_gap < 1:
        raise ReferenceInputError(f"max_gap must be a positive number of control steps, got {max_gap}")
    base = np.unique(np.concatenate(([0, n_controls], np.asarray(epoch_control_index, dtype=np.int64))))
    if base[0] < 0 or base[-1] > n_controls:
        raise ReferenceInputError(f"epoch control indices must lie in [0, {n_controls}], got [{base[0]}, {base[-1]}]")
    gaps = np.diff(base)
    extra = []
    for a, g in zip(base[:-1][gaps > max_gap], gaps[gaps > max_gap]):
        parts = int(np.ceil(g / max_gap))
        extra.append(a + np.round(np.arange(1, parts) * (g / parts)).astype(np.int64))
    if extra:
        base = np.unique(np.concatenate([base, *extra]))
    return base.astype(np.int64)


def control_increments(seq: Sequence) -> Array:
    """Pose increment ``f(0, u_i, dt_i)`` of every control, ``(N, 3)`` in the body frame."""
    n = seq.n_controls
    inc = motion(seq.motion_model, np.zeros((n, 3)), seq.controls, seq.dts(), seq.motion_params)
    if inc.shape != (n, 3):
        raise ReferenceInputError(f"motion model {seq.motion_model!r} returned shape {inc.shape}, expected ({n}, 3)")
    return inc


def check_equivariance(seq: Sequence, increments: Array) -> None:
    """Raise unless ``f(p, u) == p * f(0, u)`` on a few controls from arbitrary poses."""
    n = min(seq.n_controls, 8)
    if n == 0:
        return
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    direct = motion(seq.motion_model, p, seq.controls[:n], seq.dts()[:n], seq.motion_params)
    composed = se2.compose(p, increments[:n])
    err = se2.between(direct, composed)
    if not np.all(np.abs(err) < 1e-9 * (1.0 + np.abs(p).max())):
        raise ReferenceInputError(
            f"motion model {seq.motion_model!r} is not SE(2)-equivariant (f(T p, u) != T f(p, u)); "
            "the reference pre-integration needs an equivariant model"
        )


class DeadReckoning:
    """The dead reckoning of a run fed its increments a piece at a time (the live iSAM2 stream's intervals).

    :meth:`advance` carries running sums of the heading and position increments from the first
    control, so pieces give the bits :func:`dead_reckoning` gives on the whole run (the same
    additions in the same order): iSAM2 amplifies a last-bit difference in a relative pose.
    """

    def __init__(self, initial_pose: ArrayLike) -> None:
        self.initial_pose = np.asarray(initial_pose, dtype=np.float64).reshape(3)
        self._theta_sum: float | None = None  # None before the first increment
        self._xy_sum = np.zeros(2)

    def advance(self, increments: ArrayLike) -> Array:
        """Poses ``(n + 1, 3)`` before and after each of the next ``n`` increments."""
        p0 = self.initial_pose
        inc = np.asarray(increments, dtype=np.float64).reshape(-1, 3)
        if self._theta_sum is None:
            th = np.concatenate(([0.0], np.cumsum(inc[:, 2])))
        else:
            th = np.cumsum(np.concatenate(([self._theta_sum], inc[:, 2])))
        theta = p0[2] + th
        c, s = np.cos(theta[:-1]), np.sin(theta[:-1])
        dxy = np.column_stack([c * inc[:, 0] - s * inc[:, 1], s * inc[:, 0] + c * inc[:, 1]])
        if self._theta_sum is None:
            xy = np.vstack([np.zeros((1, 2)), np.cumsum(dxy, axis=0)])
        else:
            xy = np.cumsum(np.vstack([self._xy_sum[None], dxy]), axis=0)
        if inc.shape[0]:
            self._theta_sum = float(th[-1])
            self._xy_sum = xy[-1].copy()
        return np.column_stack([p0[:2] + xy, wrap(theta)])


def dead_reckoning(initial_pose: ArrayLike, increments: ArrayLike) -> Array:
    """Poses ``(N + 1, 3)`` after 0..N increments: ``p_c = p_0 * delta_1 * ... * delta_c``."""
    return DeadReckoning(initial_pose).advance(increments)


def _noise_jacobians(seq: Sequence, increments: Array) -> Array:
    """Body-frame Jacobians ``D_i = d Log(delta_i^-1 delta_i(u + n)) / dn`` at n = 0, ``(N, 3, k)``."""
    n, k = seq.controls.shape
    dts = seq.dts()
    step = 1e-6 * np.maximum(1.0, np.abs(seq.controls))
    out = np.empty((n, 3, k))
    zeros = np.zeros((n, 3))
    for j in range(k):
        du = np.zeros_like(seq.controls)
        du[:, j] = step[:, j]
        plus = motion(seq.motion_model, zeros, seq.controls + du, dts, seq.motion_params)
        minus = motion(seq.motion_model, zeros, seq.controls - du, dts, seq.motion_params)
        diff = se2.between(minus, plus)  # ~ 2 h D_j in the body frame of the minus point
        out[:, :, j] = diff / (2.0 * step[:, j, None])
    return out


def interval_covariances(
    seq: Sequence, increments: Array, dead_reckoning: Array, bounds: ArrayLike, floor_sigma: float
) -> Array:
    """Covariances ``(K - 1, 3, 3)`` of the relative poses between the control indices ``bounds`` (K, sorted, unique).

    ``Sigma = sum_i Ad(S_i^-1) D_i Q D_i^T Ad(S_i^-1)^T`` over the controls of each interval (the
    module doc), symmetrised, eigenvalues floored at ``floor_sigma^2``. ``dead_reckoning[c]`` is the
    pose after ``c`` controls of ``seq`` (any origin: only relative poses enter). The offline pass
    calls it on the whole run, the live stream (``reference.isam_stream``) on one interval with the
    run's dead reckoning: the same operations on the same numbers, so the same bits.
    """
    kf_ci = np.asarray(bounds, dtype=np.int64)
    n = seq.n_controls
    k_count = kf_ci.shape[0]
    covs = np.zeros((max(k_count - 1, 0), 3, 3))
    if n > 0 and k_count > 1:
        q = np.diag(np.asarray(seq.control_noise, dtype=np.float64) ** 2)
        d = _noise_jacobians(seq, increments)
        # control i (0-based) moves pose i -> i + 1; its interval ends at the next keyframe index >= i + 1
        # (every interval holds at least one control because keyframe indices are unique)
        interval = np.searchsorted(kf_ci, np.arange(1, n + 1), side="left") - 1
        end = kf_ci[interval + 1]
        s_inv = se2.between(dead_reckoning[end], dead_reckoning[1:])  # S_i^-1 = (dr_{i+1}^-1 dr_end)^-1
        a = se2.adjoint(s_inv) @ d
        contrib = a @ q @ np.swapaxes(a, -1, -2)
        covs = np.add.reduceat(contrib, kf_ci[:-1], axis=0)
    covs = 0.5 * (covs + np.swapaxes(covs, -1, -2))
    if covs.shape[0]:
        lam, vec = np.linalg.eigh(covs)
        lam = np.maximum(lam, floor_sigma**2)
        covs = (vec * lam[..., None, :]) @ np.swapaxes(vec, -1, -2)
    return covs


def preintegrate(seq: Sequence, max_gap: int = 50, floor_sigma: float = 1e-3) -> Keyframes:
    """Select keyframes and integrate the controls between them with propagated covariance."""
    if seq.controls.shape[1] != np.asarray(seq.control_noise).shape[0]:
        raise ReferenceInputError(
            f"control_noise has {np.asarray(seq.control_noise).shape[0]} components, controls have {seq.controls.shape[1]}"
        )
    epoch_ci = seq.epoch_control_index()
    kf_ci = select_keyframes(seq.n_controls, epoch_ci, max_gap)
    inc = control_increments(seq)
    check_equivariance(seq, inc)
    dr = dead_reckoning(seq.initial_pose, inc)
    rel = se2.between(dr[kf_ci[:-1]], dr[kf_ci[1:]])
    covs = interval_covariances(seq, inc, dr, kf_ci, floor_sigma)

    # Stamps: the first epoch's stamp for epoch keyframes, otherwise the last integrated control's stamp.
    ctrl_stamps = np.concatenate(([seq.start_stamp_ns], seq.control_stamps_ns)).astype(np.int64)
    stamps = ctrl_stamps[kf_ci].copy()
    epoch_kf = np.searchsorted(kf_ci, epoch_ci).astype(np.int64)
    if epoch_kf.size:
        first = np.unique(epoch_kf, return_index=True)
        stamps[first[0]] = seq.epoch_stamps_ns[first[1]]
    return Keyframes(
        control_index=kf_ci,
        stamps_ns=stamps,
        epoch_keyframe=epoch_kf,
        rel_poses=rel,
        rel_covs=covs,
        dead_reckoning=dr,
    )
