"""clients/real_data_odometry.py on constructed logs whose command errors are known."""

from __future__ import annotations

import numpy as np
import pytest

from clients.real_data_odometry import epoch_oracle_bound, odometry_residuals, oracle_track
from estimators.sequence import Sequence
from reference.keyframes import control_increments, dead_reckoning

from _odometry_logs import log as _log
from _odometry_logs import profile as _profile


def test_exact_commands_leave_no_residual() -> None:
    w = _profile(15000, np.random.default_rng(0))
    r = odometry_residuals(_log(w, w))
    assert r["windows"] >= 290
    assert r["yaw"]["rms"] < 1e-9 and r["speed"]["rms"] < 1e-9
    assert r["autocorrelation"]["yaw"] == [None] * 4  # nothing to correlate
    assert r["yaw_fit"]["b"] == pytest.approx(0.0, abs=1e-6)


def test_a_turn_executed_at_80_percent_shows_in_the_turning_bin_only() -> None:
    w = _profile(15000, np.random.default_rng(1))
    r = odometry_residuals(_log(w, 0.8 * w))
    straight, turning = r["turn_bins"][0], r["turn_bins"][-1]
    assert straight["yaw"]["windows"] > 50 and turning["yaw"]["windows"] > 50
    assert straight["yaw"]["rms"] < 1e-3  # windows that only touch a turn
    # a whole 1 s window inside a 0.3 rad/s turn: -0.2 x 0.3 rad
    assert turning["yaw"]["median"] == pytest.approx(-0.06, abs=2e-3)


def test_relative_turn_error_is_recovered_by_the_fit() -> None:
    rng = np.random.default_rng(2)
    w = _profile(60000, rng, rates=(0.0, 0.3, -0.3, 0.2))
    noise = np.repeat(rng.standard_normal(w.size // 50 + 1), 50)[: w.size]  # a new relative error every 1 s
    r = odometry_residuals(_log(w, w * (1.0 + 0.2 * noise)))
    assert r["yaw_fit"]["b"] == pytest.approx(0.2, abs=0.03)
    assert r["yaw_fit"]["a_rad"] < 0.01
    assert abs(r["autocorrelation"]["yaw"][0]) < 0.15  # independent windows


def test_oracle_without_epochs_is_dead_reckoning_and_epochs_only_lower_it() -> None:
    w = _profile(10000, np.random.default_rng(3))
    seq = _log(w, 0.9 * w + 0.01)
    dr = dead_reckoning(seq.initial_pose, control_increments(seq))[1:]
    np.testing.assert_allclose(oracle_track(seq), dr, atol=1e-12)
    none = epoch_oracle_bound(seq)
    sparse = epoch_oracle_bound(_log(w, 0.9 * w + 0.01, epoch_every=250))
    dense = epoch_oracle_bound(_log(w, 0.9 * w + 0.01, epoch_every=1))
    assert dense["heading_rmse_rad"] < sparse["heading_rmse_rad"] < none["heading_rmse_rad"]
    # reset at every control: at most one control's error, (0.1 x 0.3 + 0.01) rad/s x 20 ms
    assert dense["heading_rmse_rad"] <= 0.04 * 0.02 + 1e-9
    assert dense["share_over_5s_since_epoch"] == 0.0 and none["share_over_5s_since_epoch"] > 0.9


def test_no_truth_is_refused() -> None:
    w = np.zeros(500)
    seq = _log(w, w)
    bare = Sequence(**{**{f: getattr(seq, f) for f in seq.__dataclass_fields__}, "truth_poses": None, "truth_stamps_ns": None})
    with pytest.raises(ValueError, match="truth"):
        odometry_residuals(bare)
    with pytest.raises(ValueError, match="truth"):
        epoch_oracle_bound(bare)
