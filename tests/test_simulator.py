"""The simulator reproduces Bailey's test bed exactly (counts from docs/simulator.md)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from clients.simulator import SimConfig, load_map, simulate
from estimators.models import observe


def test_default_two_loop_counts(two_loop):
    _, seq = two_loop
    assert seq.n_controls == 17_382
    assert seq.n_epochs == 1_931
    assert seq.n_observations == 2_050
    assert len(np.unique(seq.obs_ids)) == 30
    assert seq.duration_s() == pytest.approx(434.55, abs=1e-9)
    # the literal dtsum timing observes every 9th step, not every 8th
    assert np.all(np.diff(seq.epoch_stamps_ns) == 9 * 25_000_000)
    per_epoch = np.diff(seq.obs_offsets)
    assert per_epoch.max() == 2 and int(np.sum(per_epoch == 0)) == 458


def test_one_loop_counts(one_loop):
    _, seq = one_loop
    assert (seq.n_controls, seq.n_epochs, seq.n_observations) == (8_779, 975, 1_039)


def test_path_length_and_truth_noise_free(two_loop):
    _, seq = two_loop
    steps = np.diff(np.vstack([np.zeros((1, 3)), seq.truth_poses])[:, :2], axis=0)
    length = np.hypot(steps[:, 0], steps[:, 1]).sum()
    assert length == pytest.approx(17_382 * 3.0 * 0.025, rel=1e-12)  # about 1,304 m at exactly V dt per step
    # truth is driven by the noise-free control, so it does not depend on the seed
    _, other = simulate(SimConfig(seed=7))
    np.testing.assert_array_equal(seq.truth_poses, other.truth_poses)


def test_observations_match_truth_within_noise(two_loop):
    _, seq = two_loop
    lm = load_map().landmarks
    epoch_step = seq.epoch_control_index() - 1
    rows = np.repeat(epoch_step, np.diff(seq.obs_offsets))
    zhat = observe(seq.truth_poses[rows], lm[seq.obs_ids])
    err_r = (seq.obs_z[:, 0] - zhat[:, 0]) / 0.1
    err_b = np.angle(np.exp(1j * (seq.obs_z[:, 1] - zhat[:, 1]))) / math.radians(1.0)
    # standardised errors are N(0, 1): mean ~ 0 and variance ~ 1 over 2,050 samples
    for e in (err_r, err_b):
        assert abs(e.mean()) < 0.1 and 0.85 < e.var() < 1.15
    assert np.all(zhat[:, 0] < 30.0)


def test_same_seed_identical_different_seed_differs():
    a = simulate(SimConfig(seed=3, loops=1))[1]
    b = simulate(SimConfig(seed=3, loops=1))[1]
    c = simulate(SimConfig(seed=4, loops=1))[1]
    for name in ("controls", "obs_z", "obs_ids", "epoch_stamps_ns"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
    assert a.controls.tobytes() != c.controls.tobytes()
    assert a.obs_z.tobytes() != c.obs_z.tobytes()


def test_no_ids_hides_ids_but_truth_keeps_them():
    _, seq = simulate(SimConfig(seed=1, loops=1, ids=False))
    assert not seq.has_ids and np.all(seq.obs_ids == -1)
    assert seq.obs_true_ids is not None and np.all(seq.obs_true_ids >= 0)


def test_custom_map(tmp_path):
    world = {"landmarks": [[10.0, 2.0], [20.0, -3.0]], "waypoints": [[30.0, 0.0], [0.0, 0.0]]}
    p = tmp_path / "m.json"
    p.write_text(json.dumps(world))
    _, seq = simulate(SimConfig(world=load_map(p), loops=1, seed=0))
    assert seq.n_controls > 0 and set(seq.obs_ids.tolist()) <= {0, 1}
    p.write_text(json.dumps({"landmarks": [[1.0]], "waypoints": [[0, 0]]}))
    with pytest.raises(ValueError, match="landmarks"):
        load_map(p)


def test_360_sensor_sees_behind():
    _, front = simulate(SimConfig(seed=0, loops=1))
    _, full = simulate(SimConfig(seed=0, loops=1, fov_rad=2 * math.pi))
    assert full.n_observations > front.n_observations
    assert np.abs(full.obs_z[:, 1]).max() > math.pi / 2


def test_cli_defaults_equal_simconfig_exactly():
    """Flags in degrees must not round-trip the defaults (degrees(radians(3)) != 3 in the last bit)."""
    from clients.cli import build_parser
    from clients.cmd_simulate import sim_config_from_args

    parser = build_parser()
    assert sim_config_from_args(parser.parse_args(["simulate", "-o", "x.mcap"])) == SimConfig()
    explicit = parser.parse_args(["simulate", "-o", "x.mcap", "--sigma-g", "3", "--sigma-b", "1", "--fov", "180"])
    assert sim_config_from_args(explicit) == SimConfig()
    with pytest.raises(ValueError, match="--sigma-r"):
        sim_config_from_args(parser.parse_args(["simulate", "--sigma-r", "-1"]))
