"""SOFastSLAM with lineage smoothing (estimators/smoothed.py, docs/pareto.md "Lineage smoothing")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import particles as pc
from estimators.base import FilterConfig, make_estimator
from estimators.runner import position_rmse, run_sequence
from estimators.smoothed import SOFastSLAMSmooth
from estimators.sofastslam import SOFastSLAM
from tests._scenario import make_sequence

#: smooth often on the short test loops (52 s a lap; a landmark unseen for 1 s, at most every 3 s)
OFTEN = {"gap_s": 1.0, "min_interval_s": 3.0, "period_s": math.inf, "max_iterations": 10}


def _config(seq, m: int, **kw):
    return FilterConfig.from_sequence(seq, particles=m, **kw)


def test_registered_and_options_checked() -> None:
    seq = make_sequence(seed=1, n_controls=90)
    est = make_estimator("sofastslam-smooth", _config(seq, 10, options={"gap_s": 5, "min_interval_s": 0}),
                         np.random.default_rng(0))  # fmt: skip
    assert isinstance(est, SOFastSLAMSmooth) and est.gap_s == 5.0 and est.min_interval_s == 0.0
    for key, bad in [("gap_s", 0), ("gap_s", -1.0), ("gap_s", "x"), ("gap_s", True), ("min_interval_s", -1),
                     ("period_s", 0), ("max_iterations", 0), ("max_iterations", 2.5)]:  # fmt: skip
        with pytest.raises(ValueError, match=key):
            SOFastSLAMSmooth(_config(seq, 10, options={key: bad}), np.random.default_rng(0))


def test_infinite_gap_is_plain_sofastslam_exactly() -> None:
    seq = make_sequence(seed=2, n_controls=700)
    a = run_sequence(SOFastSLAM(_config(seq, 25), np.random.default_rng(7)), seq, warmup=False)
    est = SOFastSLAMSmooth(_config(seq, 25, options={"gap_s": math.inf, "period_s": math.inf}), np.random.default_rng(7))
    b = run_sequence(est, seq, warmup=False)
    np.testing.assert_array_equal(a.mean_poses, b.mean_poses)
    np.testing.assert_array_equal(a.final.landmarks, b.final.landmarks)
    np.testing.assert_array_equal(a.final.path, b.final.path)
    assert est.smoothing_info()["smoothings"] == 0 and est.smoothing_info()["epochs"] > 0


def _checked_run(seq, m: int, seed: int, options: dict) -> tuple[SOFastSLAMSmooth, float]:
    """A run checking the particle set right after every smoothing; returns the estimator and its RMSE (eq. 39)."""
    est = SOFastSLAMSmooth(_config(seq, m, options=dict(options)), np.random.default_rng(seed))
    seen = [0]

    def on_epoch(e: int, x: SOFastSLAMSmooth) -> None:
        n = x.smoothing_info()["smoothings"]
        if n == seen[0]:
            return
        seen[0] = n
        ps = x.ps
        w = pc.weights(ps)
        assert math.isclose(float(w.sum()), 1.0, rel_tol=1e-12) and np.allclose(w, 1.0 / m)
        k = int(ps.n_lm[0])
        assert np.all(ps.n_lm == k) and k > 0
        cov = ps.lm_sqrt[:, :k] @ np.swapaxes(ps.lm_sqrt[:, :k], -1, -2)
        assert np.all(np.linalg.eigvalsh(cov) > 0.0)  # positive definite
        assert np.all(ps.extra["pose_sqrt"] == 0.0)
        np.testing.assert_allclose(ps.poses[:, :2].mean(axis=0), x.__dict__["_sol"][-1, :2], atol=1e-9)
        assert len({tuple(p) for p in ps.poses.round(12)}) == m  # drawn, not copies

    run = run_sequence(est, seq, on_epoch=on_epoch, warmup=False)
    return est, position_rmse(run.mean_poses, seq)[0]


def test_smoothing_reseeds_a_valid_particle_set_and_is_seeded() -> None:
    seq = make_sequence(seed=3, n_controls=2400)
    est, rmse = _checked_run(seq, 20, 5, OFTEN)
    info = est.smoothing_info()
    assert info["smoothings"] >= 3 and info["cpu_s"] > 0.0 and info["iterations"] >= info["smoothings"]
    assert est.time_update_info()["lineage_smoothing"]["smoothings"] == info["smoothings"]
    again, rmse2 = _checked_run(seq, 20, 5, OFTEN)
    assert rmse == rmse2 and again.smoothing_info()["smoothings"] == info["smoothings"]


def test_smoothing_is_no_less_accurate_on_seeded_loops() -> None:
    """On three seeded loops the smoothed filter's mean RMSE (eq. 39) is within 5 % of plain SOFastSLAM's or
    below it, and under a bound (a broken re-seed, e.g. a wrong landmark or pose frame, gives metres)."""
    plain, smooth = [], []
    for s in (11, 12, 13):
        seq = make_sequence(seed=s, n_controls=2400)
        plain.append(position_rmse(run_sequence(SOFastSLAM(_config(seq, 20), np.random.default_rng(s)), seq,
                                                warmup=False).mean_poses, seq)[0])  # fmt: skip
        smooth.append(_checked_run(seq, 20, s, OFTEN)[1])
    assert np.mean(smooth) <= 1.05 * np.mean(plain), (smooth, plain)
    assert np.mean(smooth) < 1.5, smooth


def test_path_is_rewritten_to_the_solution() -> None:
    seq = make_sequence(seed=4, n_controls=2400)
    est = SOFastSLAMSmooth(_config(seq, 15, options=OFTEN), np.random.default_rng(2))
    run_sequence(est, seq, warmup=False)
    assert est.smoothing_info()["smoothings"] > 0
    est._smooth()  # one more at the end: the stored path of the best particle is the solution's
    ps = est.ps
    path, _ = pc.best_path(ps, pc.best_index(ps))
    rows = est.__dict__["_row"].view - ps.hist_start
    sol = est.__dict__["_sol"]
    np.testing.assert_allclose(path[rows[:-1]], sol[1:-1], atol=1e-9)


def test_live_session_equals_offline_run(tmp_path) -> None:
    """The service runs sofastslam-smooth (its default options) live exactly as offline, smoothings included."""
    from _live import KIND, assert_same_estimate, offline, scenario, stream
    from service.manager import SessionManager
    from service.options import SessionOptions
    from service.session_config import filter_config_for

    cfg, seq = scenario("r1", estimator="sofastslam-smooth", n_controls=2400)
    est = make_estimator(cfg.estimator, filter_config_for(cfg), np.random.default_rng(cfg.seed))
    run_sequence(est, seq, warmup=False)
    assert est.smoothing_info()["smoothings"] > 0  # the default options smooth on this log
    with SessionManager(None, tmp_path, SessionOptions(map_period_s=0.05)) as m:
        s = m.configure(cfg)
        for msg in stream(cfg, seq)[1:]:
            assert s.submit(KIND[type(msg)], msg)
        assert s.wait_idle(120.0)  # allows a cold numba compile on a busy machine
        assert s.status().controls_processed == seq.n_controls
        assert_same_estimate(s.estimate(), offline(cfg, seq))
