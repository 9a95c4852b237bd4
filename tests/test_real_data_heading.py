"""clients/real_data_heading.py on constructed logs with known offsets, lags, scales and rotations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.real_data_heading import aligned_vs_truth, heading_checks, motion_offset, speed_fit, yaw_rate_fit, yaw_rate_lag
from estimators.angles import wrap
from estimators.sequence import Sequence

DT_NS = 20_000_000  # commands and truth at 50 Hz


def _omega_profile(n: int, rng: np.random.Generator) -> np.ndarray:
    """Piecewise-constant yaw rate (held 1-3 s), some stretches straight (0)."""
    out = np.zeros(n)
    i = 0
    while i < n:
        k = int(rng.integers(50, 150))
        out[i : i + k] = rng.choice([0.0, 0.0, 0.3, -0.3, 0.15, -0.2])
        i += k
    return out


def _log(omega_cmd: np.ndarray, v: float = 0.1, *, delay_steps: int = 0, scale: float = 1.0, bias: float = 0.0,
         heading_offset: float = 0.0, v_scale: float = 1.0) -> Sequence:
    """Commands ``omega_cmd`` at 50 Hz; the truth moves with ``scale * omega_cmd(t - delay) + bias`` and
    reports its heading ``heading_offset`` off its direction of motion."""
    n = omega_cmd.size
    start = 1_000_000_000_000
    stamps = start + DT_NS * np.arange(1, n + 1, dtype=np.int64)
    w_true = scale * np.concatenate((np.zeros(delay_steps), omega_cmd[: n - delay_steps])) + bias
    dt = DT_NS * 1e-9
    th = np.concatenate(([0.0], np.cumsum(w_true * dt)))
    x = np.concatenate(([0.0], np.cumsum(v_scale * v * np.cos(th[:-1]) * dt)))
    y = np.concatenate(([0.0], np.cumsum(v_scale * v * np.sin(th[:-1]) * dt)))
    truth = np.column_stack([x, y, wrap(th + heading_offset)])
    return Sequence(
        motion_model="unicycle", motion_params={}, control_noise=np.array([0.05, 0.1]), sigma_range_m=0.1,
        sigma_bearing_rad=0.02, max_range_m=8.0, fov_rad=1.3, has_ids=True, start_stamp_ns=start,
        initial_pose=truth[0].copy(), control_stamps_ns=stamps, controls=np.column_stack([np.full(n, v), omega_cmd]),
        epoch_stamps_ns=np.zeros(0, dtype=np.int64), obs_offsets=np.zeros(1, dtype=np.int64),
        obs_z=np.zeros((0, 2)), obs_ids=np.zeros(0, dtype=np.int64),
        truth_stamps_ns=np.concatenate(([start], stamps)), truth_poses=truth,
    )


def test_aligned_errors_remove_exactly_one_rotation_and_translation() -> None:
    rng = np.random.default_rng(3)
    truth = _log(_omega_profile(6000, rng)).truth_poses
    assert truth is not None
    th, t = 0.2, np.array([0.5, -1.0])
    c, s = math.cos(th), math.sin(th)
    est = np.column_stack([c * truth[:, 0] - s * truth[:, 1] + t[0], s * truth[:, 0] + c * truth[:, 1] + t[1],
                           wrap(truth[:, 2] + th)])
    est[::7] = np.nan  # unpaired rows are skipped
    a = aligned_vs_truth(est, truth)
    assert a is not None
    assert a["position_rmse_m"] < 1e-9 and a["heading_rmse_rad"] < 1e-9
    assert a["rotation_rad"] == pytest.approx(-th, abs=1e-12)
    # the raw heading error is the rotation; after alignment a real heading error stays
    est2 = est.copy()
    est2[:, 2] = wrap(est2[:, 2] + 0.05)
    a2 = aligned_vs_truth(est2, truth)
    assert a2 is not None and a2["heading_rmse_rad"] == pytest.approx(0.05, abs=1e-9)
    assert aligned_vs_truth(est[:1], truth[:1]) is None


def test_motion_offset_finds_a_rotated_marker_frame() -> None:
    omega = _omega_profile(20000, np.random.default_rng(4))
    assert motion_offset(_log(omega, heading_offset=0.03))["median_rad"] == pytest.approx(-0.03, abs=2e-3)
    assert abs(motion_offset(_log(omega))["median_rad"]) < 2e-3


def test_yaw_rate_lag_finds_the_delay_of_the_truth() -> None:
    omega = _omega_profile(20000, np.random.default_rng(5))
    assert yaw_rate_lag(_log(omega, delay_steps=10))["lag_s"] == pytest.approx(0.2, abs=0.051)
    assert abs(yaw_rate_lag(_log(omega))["lag_s"]) <= 0.05


def test_yaw_rate_fit_recovers_scale_and_bias() -> None:
    omega = _omega_profile(30000, np.random.default_rng(6))
    f = yaw_rate_fit(_log(omega, scale=0.93, bias=-0.003))
    assert f["scale"] == pytest.approx(0.93, abs=0.01) and f["bias_radps"] == pytest.approx(-0.003, abs=5e-4)
    assert f["rms_after_rad"] < 0.2 * f["rms_before_rad"]
    assert set(heading_checks(_log(omega))) == {"motion_offset", "yaw_rate_lag", "yaw_rate_fit", "speed_fit"}


def test_speed_fit_recovers_the_speed_scale() -> None:
    omega = _omega_profile(20000, np.random.default_rng(7))
    assert speed_fit(_log(omega, v_scale=0.92))["scale"] == pytest.approx(0.92, abs=0.005)
    assert speed_fit(_log(omega))["scale"] == pytest.approx(1.0, abs=0.005)
