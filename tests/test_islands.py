"""SOFastSLAM islands (estimators/islands.py, docs/pareto.md "Islands")."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.base import FilterConfig, make_estimator
from estimators.islands import SOFastSLAMIslands, average_poses, island_sizes, mixture_cov
from estimators.runner import run_sequence
from estimators.sofastslam import SOFastSLAM
from tests._scenario import make_sequence


def _config(seq, m: int, **kw):
    return FilterConfig.from_sequence(seq, particles=m, **kw)


def test_registered_and_options_checked() -> None:
    seq = make_sequence(seed=1, n_controls=90)
    est = make_estimator("sofastslam-islands", _config(seq, 10, options={"islands": 3}), np.random.default_rng(0))
    assert isinstance(est, SOFastSLAMIslands)
    assert [isl.ps.m for isl in est.islands] == [4, 3, 3] and island_sizes(10, 3) == [4, 3, 3]
    assert len(SOFastSLAMIslands(_config(seq, 100), np.random.default_rng(0)).islands) == 16  # the default
    assert len(SOFastSLAMIslands(_config(seq, 5), np.random.default_rng(0)).islands) == 5  # capped at M
    for bad in (0, 11, 2.5, "4", True):
        with pytest.raises(ValueError, match="islands"):
            SOFastSLAMIslands(_config(seq, 10, options={"islands": bad}), np.random.default_rng(0))


def test_one_island_is_plain_sofastslam_exactly() -> None:
    seq = make_sequence(seed=2, n_controls=400)
    a = run_sequence(SOFastSLAM(_config(seq, 25), np.random.default_rng(7)), seq, warmup=False)
    b = run_sequence(SOFastSLAMIslands(_config(seq, 25, options={"islands": 1}), np.random.default_rng(7)), seq,
                     warmup=False)  # fmt: skip
    np.testing.assert_array_equal(a.mean_poses, b.mean_poses)
    np.testing.assert_array_equal(a.epoch_estimates, b.epoch_estimates)
    np.testing.assert_array_equal(a.final.pose_cov, b.final.pose_cov)
    np.testing.assert_array_equal(a.final.landmarks, b.final.landmarks)
    np.testing.assert_array_equal(a.final.path, b.final.path)


def test_mean_pose_is_the_circular_mean_across_pi() -> None:
    means = np.array([[1.0, 2.0, np.pi - 0.1], [3.0, -2.0, -np.pi + 0.1], [2.0, 3.0, np.pi - 0.2]])
    avg = average_poses(means)
    np.testing.assert_allclose(avg[:2], [2.0, 1.0])
    # the headings straddle +-pi: their mean is pi - 0.2/3 (wrapped), not the arithmetic mean near 0.9
    assert abs(np.angle(np.exp(1j * (avg[2] - (np.pi - 0.2 / 3))))) < 1e-3
    cov = mixture_cov(means, np.zeros((3, 3, 3)), avg)
    assert cov[2, 2] < 0.02  # heading deviations wrapped about the mean, not ~ (2 pi)^2


def test_islands_mean_pose_is_the_average_of_the_islands() -> None:
    seq = make_sequence(seed=4, n_controls=300)
    est = SOFastSLAMIslands(_config(seq, 12, options={"islands": 4}), np.random.default_rng(3))
    run = run_sequence(est, seq, warmup=False)
    islands = np.stack([isl.mean_pose() for isl in est.islands])
    np.testing.assert_array_equal(est.mean_pose(), average_poses(islands))
    np.testing.assert_allclose(run.mean_poses[-1], average_poses(islands), atol=1e-12)
    snap = est.estimate()
    assert snap.particles == 12 and np.allclose(snap.pose, average_poses(islands), atol=1e-9)
    assert np.all(np.linalg.eigvalsh(snap.pose_cov) >= -1e-12)
    # the islands are independent: different streams, different poses
    assert len({tuple(np.round(p, 12)) for p in islands}) == 4


def test_islands_are_independent_filters_and_the_average_is_no_worse() -> None:
    """Each island is the SOFastSLAM its Generator gives alone (no interaction); the islands' average pose
    after every control is the run's; by Minkowski's inequality its position RMSE (eq. 39) is at most the
    islands' mean RMSE; and on these seeded logs it stays within an accuracy bound."""
    from reference.metrics import position_rmse

    k, m = 4, 40
    for s in range(3):
        seq = make_sequence(seed=10 + s, n_controls=1200)
        cfg = _config(seq, m, options={"islands": k})
        run = run_sequence(SOFastSLAMIslands(cfg, np.random.default_rng(100 + s)), seq, warmup=False)
        rng = np.random.default_rng(100 + s)
        rngs = [rng, *rng.spawn(k - 1)]
        alone = [run_sequence(SOFastSLAM(_config(seq, m // k), g), seq, warmup=False).mean_poses for g in rngs]
        np.testing.assert_allclose(run.mean_poses, average_poses(np.stack(alone)), rtol=0, atol=1e-12)
        avg = position_rmse(run.mean_poses, seq.truth_poses)
        singles = [position_rmse(p, seq.truth_poses) for p in alone]
        assert avg <= np.mean(singles) + 1e-12 and avg < 1.0, (avg, singles)


def test_live_session_equals_offline_run(tmp_path) -> None:
    """The service runs sofastslam-islands (at its default islands) live exactly as offline (docs/pareto.md)."""
    from _live import KIND, assert_same_estimate, offline, scenario, stream
    from service.manager import SessionManager
    from service.options import SessionOptions

    cfg, seq = scenario("r1", estimator="sofastslam-islands")
    with SessionManager(None, tmp_path, SessionOptions(map_period_s=0.05)) as m:
        s = m.configure(cfg)
        for msg in stream(cfg, seq)[1:]:
            assert s.submit(KIND[type(msg)], msg)
        assert s.wait_idle(120.0)  # allows a cold numba compile on a busy machine
        assert s.status().controls_processed == seq.n_controls
        assert_same_estimate(s.estimate(), offline(cfg, seq))
