"""Metrics: known answers, alignment, consistency statistics, association, TUM and evo agreement."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from scipy.stats import chi2

from estimators.angles import wrap
from reference import metrics as M
from reference import se2
from reference.errors import MetricInputError
from reference.tum import read_tum, write_tum


def _random_traj(rng: np.random.Generator, n: int = 200) -> np.ndarray:
    inc = np.column_stack([rng.uniform(0.5, 1.5, n), rng.normal(0, 0.1, n), rng.normal(0, 0.1, n)])
    p = np.zeros((n + 1, 3))
    for i in range(n):
        p[i + 1] = se2.compose(p[i], inc[i])
    return p


def test_position_and_heading_rmse_known_values() -> None:
    ref = np.zeros((4, 3))
    est = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert M.position_rmse(est, ref) == pytest.approx(np.sqrt(25.0 / 4.0))
    a = np.array([np.pi - 0.01, -np.pi + 0.01])
    b = np.array([-np.pi + 0.01, np.pi - 0.01])
    np.testing.assert_allclose(M.heading_errors(a, b), [-0.02, 0.02], atol=1e-12)
    assert M.heading_rmse(a, b) == pytest.approx(0.02)
    # NaN reference headings (GPS truth) are skipped
    assert M.heading_rmse(np.array([0.1, 0.5]), np.array([0.0, np.nan])) == pytest.approx(0.1)
    with pytest.raises(MetricInputError, match="same length"):
        M.position_rmse(np.zeros((3, 2)), np.zeros((4, 2)))


@pytest.mark.parametrize("collinear", [False, True])
def test_align_se2_recovers_a_known_transform_exactly(collinear: bool) -> None:
    rng = np.random.default_rng(4)
    if collinear:
        s = np.linspace(0.0, 100.0, 50)
        est = np.column_stack([s, np.zeros_like(s), np.zeros_like(s)])  # a straight run along x
    else:
        est = _random_traj(rng)
    truth_tf = M.Se2Transform(theta=2.5, t=np.array([-12.0, 7.5]))
    ref = truth_tf.apply_poses(est)
    tf = M.align_se2(est, ref)
    assert tf.theta == pytest.approx(2.5, abs=1e-12)
    np.testing.assert_allclose(tf.t, truth_tf.t, atol=1e-9)
    res = M.ate(est, ref, align=True)
    assert res.rmse < 1e-9 and res.heading_rmse < 1e-12
    # without alignment the error is large
    assert M.ate(est, ref).rmse > 1.0


def test_align_sim2_and_inverse() -> None:
    rng = np.random.default_rng(5)
    est = _random_traj(rng, 50)
    tf0 = M.Se2Transform(theta=-1.0, t=np.array([3.0, -4.0]), scale=1.7)
    ref_xy = tf0.apply_points(est[:, :2])
    tf = M.align_se2(est, ref_xy, with_scale=True)
    assert tf.scale == pytest.approx(1.7, rel=1e-12)
    np.testing.assert_allclose(tf.inverse().apply_points(ref_xy), est[:, :2], atol=1e-9)


def test_align_rejects_degenerate_input() -> None:
    with pytest.raises(MetricInputError, match="distinct"):
        M.align_se2(np.ones((5, 2)), np.zeros((5, 2)))
    with pytest.raises(MetricInputError, match="two"):
        M.align_se2(np.ones((1, 2)), np.zeros((1, 2)))


def test_rpe_is_zero_for_a_rigidly_moved_trajectory_and_measures_drift() -> None:
    rng = np.random.default_rng(6)
    ref = _random_traj(rng)
    moved = M.Se2Transform(theta=1.0, t=np.array([5.0, 5.0])).apply_poses(ref)
    res = M.rpe(moved, ref, delta=10.0, unit="m")
    assert res.translation_rmse < 1e-9 and res.rotation_rmse < 1e-12
    assert np.all(M.path_length(ref)[res.pairs[:, 1]] - M.path_length(ref)[res.pairs[:, 0]] >= 10.0 - 1e-9)
    # a heading drift of 0.01 rad per frame: frames window of 5 -> rotation error 0.05 everywhere
    drift = ref.copy()
    drift[:, 2] = wrap(drift[:, 2] + 0.01 * np.arange(len(ref)))
    r5 = M.rpe(drift, ref, delta=5, unit="frames")
    np.testing.assert_allclose(r5.rotation_errors, 0.05, atol=1e-12)
    stamps = np.arange(len(ref), dtype=np.int64) * 100_000_000
    rs = M.rpe(drift, ref, delta=0.5, unit="s", stamps_ns=stamps)
    np.testing.assert_allclose(rs.rotation_errors, 0.05, atol=1e-12)
    with pytest.raises(MetricInputError, match="unit"):
        M.rpe(drift, ref, delta=1.0, unit="km")


def test_landmark_errors_by_id_and_nearest() -> None:
    ref_ids = np.array([0, 1, 2, 5])
    ref_xy = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    est_ids = np.array([5, 2, 9])
    est_xy = np.array([[10.0, 13.0], [0.0, 10.0], [50.0, 50.0]])
    res = M.landmark_errors(est_ids, est_xy, ref_ids, ref_xy)
    np.testing.assert_array_equal(res.ids, [2, 5])
    np.testing.assert_allclose(res.errors, [0.0, 3.0])
    assert res.rmse == pytest.approx(np.sqrt(4.5))
    assert (res.n_unmatched_est, res.n_unmatched_ref) == (1, 2)
    near = M.landmark_errors_nearest(est_xy, ref_ids, ref_xy, max_distance=5.0)
    np.testing.assert_array_equal(np.sort(near.ids), [2, 5])
    assert near.rmse == pytest.approx(np.sqrt(4.5))
    # a transform applied before matching
    tf = M.Se2Transform(theta=0.3, t=np.array([1.0, 2.0]))
    moved = tf.inverse().apply_points(ref_xy)
    res_tf = M.landmark_errors(ref_ids, moved, ref_ids, ref_xy, transform=tf)
    assert res_tf.rmse < 1e-12
    assert M.landmark_errors(ref_ids, moved, ref_ids, ref_xy, align=True).rmse < 1e-12


def test_quadratic_form_matches_a_dense_solve_and_rejects_non_pd() -> None:
    rng = np.random.default_rng(7)
    a = rng.normal(size=(10, 3, 3))
    covs = a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(3)
    e = rng.normal(size=(10, 3))
    expected = np.array([ei @ scipy.linalg.solve(c, ei, assume_a="pos") for ei, c in zip(e, covs)])
    np.testing.assert_allclose(M.quadratic_form(e, covs), expected, rtol=1e-10)
    with pytest.raises(MetricInputError, match="positive definite"):
        M.quadratic_form(np.ones(2), np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(MetricInputError, match="shape"):
        M.quadratic_form(np.ones(3), np.eye(2))


def test_nees_wraps_heading_and_is_chi2_for_consistent_samples() -> None:
    cov = np.diag([0.04, 0.01, 0.0001])
    est = np.array([0.2, 0.0, np.pi - 0.005])
    ref = np.array([0.0, 0.0, -np.pi + 0.005])
    assert M.nees_pose(est, ref, cov) == pytest.approx(0.2**2 / 0.04 + 0.01**2 / 0.0001)
    rng = np.random.default_rng(8)
    n = 4000
    c = np.array([[0.5, 0.2], [0.2, 0.3]])
    samples = rng.multivariate_normal(np.zeros(2), c, size=n)
    v = M.nees_points(samples, np.zeros((n, 2)), np.broadcast_to(c, (n, 2, 2)))
    assert abs(M.fraction_inside(v, 2, 0.95) - 0.95) < 0.015
    lo, hi = M.chi2_band(2, n)
    assert lo < v.mean() < hi
    # NIS wraps the bearing component
    nis = M.nis(np.array([[0.1, 2 * np.pi + 0.01]]), np.array([np.diag([0.01, 0.0001])]))
    assert nis[0] == pytest.approx(1.0 + 1.0)


def test_chi2_band_values() -> None:
    lo, hi = M.chi2_band(3, 50, 0.95)
    assert (round(lo, 2), round(hi, 2)) == (2.36, 3.72)
    assert M.chi2_band(2, 1, 0.95) == pytest.approx((chi2.ppf(0.025, 2), chi2.ppf(0.975, 2)))


def test_associate_nearest_and_interpolate() -> None:
    a = np.array([0, 100, 200, 305, 1000], dtype=np.int64)
    b = np.array([2, 98, 210, 300], dtype=np.int64)
    ia, ib = M.associate_nearest(a, b, max_diff_ns=6)
    np.testing.assert_array_equal(ia, [0, 1, 3])
    np.testing.assert_array_equal(ib, [0, 1, 3])
    stamps = np.array([0, 10], dtype=np.int64)
    poses = np.array([[0.0, 0.0, np.pi - 0.1], [10.0, 20.0, -np.pi + 0.1]])
    out, valid = M.interpolate_poses(stamps, poses, np.array([-1, 0, 5, 10, 11]))
    np.testing.assert_array_equal(valid, [False, True, True, True, False])
    np.testing.assert_allclose(out[2], [5.0, 10.0, -np.pi], atol=1e-12)  # through +-pi, not through 0
    assert np.isnan(out[0]).all()


def test_tum_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(9)
    poses = _random_traj(rng, 30)
    stamps = 1_700_000_000_000_000_000 + np.arange(31, dtype=np.int64) * 25_000_001
    path = tmp_path / "t.txt"
    write_tum(path, stamps, poses)
    s2, p2 = read_tum(path)
    np.testing.assert_array_equal(s2, stamps)
    np.testing.assert_allclose(p2[:, :2], poses[:, :2], atol=1e-8)
    np.testing.assert_allclose(wrap(p2[:, 2] - poses[:, 2]), 0.0, atol=1e-10)


def test_position_rmse_of_tum_files_equals_evo_ape(tmp_path) -> None:
    evo_sync = pytest.importorskip("evo.core.sync")
    evo_metrics = pytest.importorskip("evo.core.metrics")
    evo_io = pytest.importorskip("evo.tools.file_interface")
    rng = np.random.default_rng(10)
    ref = _random_traj(rng, 400)
    est = ref + np.column_stack([rng.normal(0, 0.3, (401, 2)), rng.normal(0, 0.05, 401)])
    ref_stamps = np.arange(401, dtype=np.int64) * 100_000_000
    est_stamps = ref_stamps[::2] + 3_000_000  # every second pose, 3 ms late
    write_tum(tmp_path / "ref.txt", ref_stamps, ref)
    write_tum(tmp_path / "est.txt", est_stamps, est[::2])

    t_ref = evo_io.read_tum_trajectory_file(str(tmp_path / "ref.txt"))
    t_est = evo_io.read_tum_trajectory_file(str(tmp_path / "est.txt"))
    t_ref, t_est = evo_sync.associate_trajectories(t_ref, t_est, max_diff=0.01)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((t_ref, t_est))
    evo_rmse = ape.get_statistic(evo_metrics.StatisticsType.rmse)

    rs, rp = read_tum(tmp_path / "ref.txt")
    es, ep = read_tum(tmp_path / "est.txt")
    ie, ir = M.associate_nearest(es, rs, max_diff_ns=10_000_000)
    ours = M.position_rmse(ep[ie], rp[ir])
    assert len(ie) == 201
    assert ours == pytest.approx(evo_rmse, rel=1e-12)
