"""Constructed MRCLAM-like logs whose command errors are known (tests of clients/real_data_odometry.py and
clients/real_data_oracles.py)."""

from __future__ import annotations

import numpy as np

from estimators.angles import wrap
from estimators.sequence import Sequence

DT_NS = 20_000_000  # commands and truth at 50 Hz
START = 1_000_000_000_000


def profile(n: int, rng: np.random.Generator, rates: tuple[float, ...] = (0.0, 0.0, 0.3)) -> np.ndarray:
    """Piecewise-constant yaw rate, each value held 2-4 s."""
    out = np.zeros(n)
    i = 0
    while i < n:
        k = int(rng.integers(100, 200))
        out[i : i + k] = rng.choice(rates)
        i += k
    return out


def log(omega_cmd: np.ndarray, w_true: np.ndarray, epoch_every: int = 0, v: float = 0.1,
        v_true: float | None = None) -> Sequence:
    """Commands ``(v, omega_cmd)`` at 50 Hz; the truth turns at ``w_true`` and drives at ``v_true`` (default ``v``;
    exact unicycle, midpoint rule); an epoch with one observation every ``epoch_every`` controls (0: none)."""
    n = omega_cmd.size
    stamps = START + DT_NS * np.arange(1, n + 1, dtype=np.int64)
    dt = DT_NS * 1e-9
    vt = v if v_true is None else v_true
    th = np.concatenate(([0.0], np.cumsum(w_true * dt)))
    mid = th[:-1] + 0.5 * w_true * dt
    x = np.concatenate(([0.0], np.cumsum(vt * np.cos(mid) * dt)))
    y = np.concatenate(([0.0], np.cumsum(vt * np.sin(mid) * dt)))
    truth = np.column_stack([x, y, wrap(th)])
    ep = stamps[epoch_every - 1 :: epoch_every] if epoch_every else np.zeros(0, dtype=np.int64)
    return Sequence(
        motion_model="unicycle", motion_params={}, control_noise=np.array([0.05, 0.1]), sigma_range_m=0.1,
        sigma_bearing_rad=0.02, max_range_m=8.0, fov_rad=1.3, has_ids=True, start_stamp_ns=START,
        initial_pose=truth[0].copy(), control_stamps_ns=stamps, controls=np.column_stack([np.full(n, v), omega_cmd]),
        epoch_stamps_ns=ep, obs_offsets=np.arange(ep.size + 1, dtype=np.int64),
        obs_z=np.tile([[2.0, 0.0]], (ep.size, 1)), obs_ids=np.zeros(ep.size, dtype=np.int64),
        truth_stamps_ns=np.concatenate(([START], stamps)), truth_poses=truth,
    )
