"""A small Bailey-style scenario built from ``estimators.models`` for reference/metrics tests.

Independent of ``clients.simulator`` on purpose: the smoother's tests need cheap sequences with
chosen noise, length and id availability.
"""

from __future__ import annotations

import numpy as np

from estimators.angles import wrap
from estimators.models import bicycle, observe
from estimators.sequence import Sequence

DT_NS = 25_000_000


def make_sequence(
    seed: int = 0,
    n_controls: int = 900,
    sigma_v: float = 0.3,
    sigma_g: float = np.deg2rad(3.0),
    sigma_r: float = 0.1,
    sigma_b: float = np.deg2rad(1.0),
    observe_every: int = 9,
    has_ids: bool = True,
    n_landmarks: int = 20,
    radius: float = 25.0,
    noise_scale: float = 1.0,
) -> Sequence:
    """A bicycle driving a loop of waypoints among random landmarks (truth at every control).

    The declared sigmas are the given ones; the noise actually added is ``noise_scale`` times them
    (``noise_scale=0`` gives noise-free data with a well-posed noise model).
    """
    rng = np.random.default_rng(seed)
    wb = 4.0
    params = {"wheelbase_m": wb}
    dt = DT_NS * 1e-9
    ang = np.linspace(0, 2 * np.pi, 9)[1:]
    waypoints = np.column_stack([radius * np.sin(ang), radius * (1 - np.cos(ang))])
    lm_rng = np.random.default_rng(1000)  # same map for every seed
    landmarks = np.column_stack(
        [lm_rng.uniform(-radius - 10, radius + 10, n_landmarks), lm_rng.uniform(-10, 2 * radius + 10, n_landmarks)]
    )
    pose = np.zeros(3)
    g = 0.0
    wi = 0
    truth = np.empty((n_controls, 3))
    controls = np.empty((n_controls, 2))
    epochs, offsets, zs, ids = [], [0], [], []
    for i in range(n_controls):
        w = waypoints[wi]
        if np.sum((w - pose[:2]) ** 2) < 4.0:
            wi = (wi + 1) % len(waypoints)
            w = waypoints[wi]
        dg = wrap(np.arctan2(w[1] - pose[1], w[0] - pose[0]) - pose[2] - g)
        dg = np.clip(dg, -np.deg2rad(20) * dt, np.deg2rad(20) * dt)
        g = float(np.clip(g + dg, -np.deg2rad(30), np.deg2rad(30)))
        u_true = np.array([3.0, g])
        pose = bicycle(pose, u_true, dt, params)
        truth[i] = pose
        controls[i] = u_true + noise_scale * rng.standard_normal(2) * np.array([sigma_v, sigma_g])
        if (i + 1) % observe_every == 0:
            d = landmarks - pose[:2]
            vis = (np.hypot(d[:, 0], d[:, 1]) < 30.0) & (d[:, 0] * np.cos(pose[2]) + d[:, 1] * np.sin(pose[2]) > 0)
            idx = np.flatnonzero(vis)
            z = observe(pose, landmarks[idx])
            z = z + noise_scale * rng.standard_normal(z.shape) * np.array([sigma_r, sigma_b])
            z[:, 1] = wrap(z[:, 1])
            epochs.append((i + 1) * DT_NS)
            zs.append(z)
            ids.append(idx if has_ids else -np.ones(len(idx), dtype=np.int64))
            offsets.append(offsets[-1] + len(idx))
    stamps = (np.arange(1, n_controls + 1) * DT_NS).astype(np.int64)
    return Sequence(
        motion_model="bicycle",
        motion_params=params,
        control_noise=np.array([sigma_v, sigma_g]),
        sigma_range_m=sigma_r,
        sigma_bearing_rad=sigma_b,
        max_range_m=30.0,
        fov_rad=np.pi,
        has_ids=has_ids,
        start_stamp_ns=0,
        initial_pose=np.zeros(3),
        control_stamps_ns=stamps,
        controls=controls,
        epoch_stamps_ns=np.array(epochs, dtype=np.int64),
        obs_offsets=np.array(offsets, dtype=np.int64),
        obs_z=np.concatenate(zs) if zs else np.zeros((0, 2)),
        obs_ids=np.concatenate(ids).astype(np.int64) if ids else np.zeros(0, dtype=np.int64),
        truth_stamps_ns=stamps.copy(),
        truth_poses=truth,
        true_landmark_ids=np.arange(n_landmarks, dtype=np.int64),
        true_landmarks=landmarks,
        seed=seed,
    )
