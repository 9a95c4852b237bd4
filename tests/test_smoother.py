"""GTSAM batch smoother and causal iSAM2 reference: exactness, covariance, consistency, options."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from _scenario import make_sequence
from estimators.models import bicycle
from reference import metrics as M
from reference import se2
from reference.errors import ReferenceInputError
from reference.keyframes import (
    DeadReckoning,
    control_increments,
    dead_reckoning,
    interval_covariances,
    preintegrate,
    select_keyframes,
)
from reference.smoother import causal_reference, smooth


def _truth_with_start(seq) -> np.ndarray:
    return np.vstack([seq.initial_pose[None], seq.truth_poses])


def test_select_keyframes_covers_epochs_ends_and_gaps() -> None:
    kf = select_keyframes(100, np.array([10, 10, 15, 90]), max_gap=20)
    assert kf[0] == 0 and kf[-1] == 100
    assert {10, 15, 90} <= set(kf.tolist())
    assert np.all(np.diff(kf) >= 1) and np.all(np.diff(kf) <= 20)
    with pytest.raises(ReferenceInputError, match="max_gap"):
        select_keyframes(10, np.array([1]), max_gap=0)


def test_preintegrated_covariance_matches_monte_carlo() -> None:
    seq = make_sequence(0, n_controls=200)
    kf = preintegrate(seq, floor_sigma=1e-9)
    k = 5
    a, b = kf.control_index[k], kf.control_index[k + 1]
    rng = np.random.default_rng(1)
    m = 40_000
    p = np.zeros((m, 3))
    for i in range(a, b):
        u = seq.controls[i] + rng.standard_normal((m, 2)) * seq.control_noise
        p = bicycle(p, u, 0.025, seq.motion_params)
    err = se2.between(np.broadcast_to(kf.rel_poses[k], (m, 3)), p)
    mc = np.cov(err.T)
    # first-order propagation vs sampling: within a few percent on every entry's scale
    scale = np.sqrt(np.outer(np.diag(mc), np.diag(mc)))
    np.testing.assert_allclose(kf.rel_covs[k] / scale, mc / scale, atol=0.03)
    # the relative pose is the noise-free integration: its bias is second order (E cos(G + n) < cos G)
    assert np.all(np.abs(err.mean(axis=0)) < 0.1 * np.sqrt(np.diag(mc)))
    # the floor lifts the smallest eigenvalue
    floored = preintegrate(seq, floor_sigma=1e-3)
    assert np.linalg.eigvalsh(floored.rel_covs).min() >= 1e-6 * (1 - 1e-9)


def test_interval_helpers_in_pieces_give_the_whole_runs_bits() -> None:
    """The live stream's pre-integration (piecewise dead reckoning, one interval's covariance) is preintegrate's."""
    seq = make_sequence(4, n_controls=300, observe_every=7)
    kf = preintegrate(seq, max_gap=20)
    inc = control_increments(seq)
    whole = dead_reckoning(seq.initial_pose, inc)
    assert np.array_equal(whole, kf.dead_reckoning)
    dr = DeadReckoning(seq.initial_pose)
    ci = kf.control_index
    for k in range(ci.shape[0] - 1):
        a, b = int(ci[k]), int(ci[k + 1])
        piece = dr.advance(inc[a:b])
        assert np.array_equal(piece, whole[a : b + 1])
        assert np.array_equal(se2.between(piece[0], piece[-1]), kf.rel_poses[k])
        sub = dataclasses.replace(seq, controls=seq.controls[a:b], control_stamps_ns=seq.control_stamps_ns[a:b],
                                  start_stamp_ns=int(np.r_[seq.start_stamp_ns, seq.control_stamps_ns][a]))
        cov = interval_covariances(sub, inc[a:b], piece, np.array([0, b - a]), 1e-3)
        assert cov.shape == (1, 3, 3) and np.array_equal(cov[0], kf.rel_covs[k])
    assert dr.advance(np.zeros((0, 3))).shape == (1, 3)


def test_zero_noise_trajectory_and_map_are_recovered_exactly() -> None:
    seq = make_sequence(0, n_controls=900, noise_scale=0.0)
    truth = _truth_with_start(seq)
    rng = np.random.default_rng(3)
    guess = truth + np.column_stack([rng.normal(0, 0.5, (len(truth), 2)), rng.normal(0, 0.05, len(truth))])
    calls: list[tuple[float, str]] = []
    res = smooth(seq, initial_poses=guess, progress=lambda f, msg: calls.append((f, msg)))
    assert res.initial_error > 1.0  # the guess was really off
    np.testing.assert_allclose(res.control_poses[:, :2], truth[:, :2], atol=1e-6)
    np.testing.assert_allclose(M.heading_errors(res.control_poses, truth), 0.0, atol=1e-6)
    np.testing.assert_allclose(res.landmarks, seq.true_landmarks[res.landmark_ids], atol=1e-6)
    assert calls and all(0.0 < f <= 1.0 for f, _ in calls) and "LM iteration" in calls[0][1]
    causal = causal_reference(seq)
    np.testing.assert_allclose(causal.poses[:, :2], truth[causal.keyframe_control_index, :2], atol=1e-6)
    np.testing.assert_allclose(causal.landmarks, seq.true_landmarks[causal.landmark_ids], atol=1e-6)


def test_smoother_beats_dead_reckoning_and_causal_keyframes_are_causal() -> None:
    seq = make_sequence(2, n_controls=1800)
    truth = _truth_with_start(seq)
    res = smooth(seq)
    causal = causal_reference(seq)
    dr = M.position_rmse(res.dead_reckoning, truth)
    sm = M.position_rmse(res.control_poses, truth)
    ca = M.position_rmse(causal.poses, truth[causal.keyframe_control_index])
    assert sm < 0.5 * dr and ca < dr
    assert res.poses.shape == (len(res.keyframe_stamps_ns), 3)
    np.testing.assert_array_equal(res.keyframe_control_index, causal.keyframe_control_index)
    assert np.all(np.isfinite(causal.pose_covs))
    # the causal estimate of keyframe k does not depend on data after k: truncate the log and compare
    k = len(causal.poses) // 2
    ci = int(causal.keyframe_control_index[k])
    e = int(np.searchsorted(seq.epoch_stamps_ns, seq.control_stamps_ns[ci - 1], side="right"))
    short = dataclasses.replace(
        seq,
        control_stamps_ns=seq.control_stamps_ns[:ci],
        controls=seq.controls[:ci],
        epoch_stamps_ns=seq.epoch_stamps_ns[:e],
        obs_offsets=seq.obs_offsets[: e + 1],
        obs_z=seq.obs_z[: seq.obs_offsets[e]],
        obs_ids=seq.obs_ids[: seq.obs_offsets[e]],
    )
    causal_short = causal_reference(short)
    np.testing.assert_allclose(causal_short.poses[-1], causal.poses[k], atol=1e-9)


def test_world_frame_covariances_rotate_with_the_problem() -> None:
    """Turning the whole problem by 90 degrees turns the world-frame covariances (not GTSAM's body frame)."""
    seq = make_sequence(1, n_controls=900)
    res = smooth(seq)
    rot = dataclasses.replace(seq, initial_pose=np.array([0.0, 0.0, np.pi / 2]))
    res_rot = smooth(rot)
    j = np.eye(3)
    j[:2, :2] = se2.rotation(np.pi / 2)
    np.testing.assert_allclose(res_rot.final_pose_cov, j @ res.final_pose_cov @ j.T, rtol=1e-5, atol=1e-12)
    r2 = se2.rotation(np.pi / 2)
    np.testing.assert_allclose(res_rot.landmark_covs, r2 @ res.landmark_covs @ r2.T, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(res_rot.landmarks, res.landmarks @ r2.T, atol=1e-7)
    assert abs(res.final_pose_cov[0, 1]) > 1e-6 or abs(res.final_pose_cov[0, 0] - res.final_pose_cov[1, 1]) > 1e-6


def test_final_pose_nees_is_consistent_over_seeds() -> None:
    """Over 30 seeds of a short scenario the average final-pose NEES lies in its 95 % chi^2(3) band."""
    nees, nees_lm = [], []
    for seed in range(30):
        seq = make_sequence(seed, n_controls=1800)
        truth = _truth_with_start(seq)
        res = smooth(seq, pose_cov_count=0)
        nees.append(float(M.nees_pose(res.poses[-1], truth[-1], res.final_pose_cov)))
        nees_lm.append(M.nees_points(res.landmarks, seq.true_landmarks[res.landmark_ids], res.landmark_covs))
    lo, hi = M.chi2_band(3, len(nees))
    assert lo < np.mean(nees) < hi, (np.mean(nees), lo, hi)
    lm = np.concatenate(nees_lm)  # landmarks of one run are correlated, so only a loose check
    assert 1.0 < lm.mean() < 4.0


def test_association_array_replaces_missing_ids_and_is_validated() -> None:
    seq = make_sequence(0, n_controls=900)
    blind = dataclasses.replace(seq, has_ids=False, obs_ids=np.full_like(seq.obs_ids, -1))
    with pytest.raises(ReferenceInputError, match="association"):
        smooth(blind)
    with pytest.raises(ReferenceInputError, match="one id per observation"):
        smooth(blind, association=seq.obs_ids[:-1])
    # relabelled ids give the same estimate; -1 drops an observation
    relabel = seq.obs_ids * 7 + 100
    a = smooth(seq)
    b = smooth(blind, association=relabel)
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9)
    np.testing.assert_array_equal(b.landmark_ids, np.unique(relabel))
    dropped = relabel.copy()
    dropped[:5] = -1
    c = smooth(blind, association=dropped)
    assert c.n_factors == a.n_factors - 5


def test_huber_loss_limits_an_outlier() -> None:
    seq = make_sequence(0, n_controls=900, sigma_v=0.05, sigma_g=np.deg2rad(0.5))
    z = seq.obs_z.copy()
    z[len(z) // 2, 0] += 15.0  # one gross range outlier
    bad = dataclasses.replace(seq, obs_z=z)
    truth = _truth_with_start(seq)
    plain = M.position_rmse(smooth(bad).control_poses, truth)
    robust = M.position_rmse(smooth(bad, huber_k=1.345).control_poses, truth)
    clean = M.position_rmse(smooth(seq).control_poses, truth)
    assert robust < plain
    assert robust < clean + 0.5 * (plain - clean)
    with pytest.raises(ReferenceInputError, match="huber_k"):
        smooth(seq, huber_k=-1.0)


def test_initial_guess_shape_is_checked() -> None:
    seq = make_sequence(0, n_controls=90)
    with pytest.raises(ReferenceInputError, match="initial_poses"):
        smooth(seq, initial_poses=np.zeros((10, 3)))
    truth = seq.truth_poses
    res = smooth(seq, initial_poses=truth)  # (N, 3): the initial pose is prepended
    assert res.poses.shape[0] == res.keyframe_control_index.shape[0]


@pytest.mark.slow
def test_final_pose_nees_on_the_papers_scenario_over_40_seeds() -> None:
    """One loop of the paper's scenario, 40 seeds: the batch smoother's final-pose NEES mean in its 95 % band."""
    from clients.simulator import SimConfig, simulate

    nees = []
    for seed in range(40):
        _, seq = simulate(SimConfig(seed=seed, loops=1))
        res = smooth(seq, pose_cov_count=0)
        nees.append(float(M.nees_pose(res.poses[-1], seq.truth_poses[-1], res.final_pose_cov)))
    lo, hi = M.chi2_band(3, len(nees))
    assert lo < np.mean(nees) < hi, (np.mean(nees), lo, hi)
