"""The divergence signal (estimators/divergence.py): the NIS window staying out of its chi2 band.

Checked: the band is scipy's chi2 quantiles; the window and the persistence rule on constructed
NIS streams; a constructed failure of a real filter (a kidnapped robot: from the middle of a
run every bearing is off by 0.6 rad, as if the robot had been turned without its odometry
knowing) is flagged, the same run without it is not; the live session's state goes to ``lost``
through the same rule; ``score``'s summary prints it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

from clients.score_report import report_lines
from estimators.base import FilterConfig, make_estimator
from estimators.divergence import (
    ABOVE,
    BELOW,
    EMPTY,
    INSIDE,
    DivergenceRule,
    DivergenceTracker,
    classify,
    divergence_report,
    divergence_series,
    nis_band,
)
from estimators.runner import run_sequence
from service.options import SessionOptions
from service.score_types import EpochRecorder
from service.tracking import TrackingMonitor, tracking_state
from tests._scenario import make_sequence


def test_band_is_the_two_sided_chi2_quantile_over_q() -> None:
    for q in (1, 2, 5, 40, 400):
        for p in (0.9, 0.99):
            lo, hi = nis_band(q, p)
            assert lo == pytest.approx(chi2.ppf((1 - p) / 2, 2 * q) / q, rel=1e-10)
            assert hi == pytest.approx(chi2.ppf((1 + p) / 2, 2 * q) / q, rel=1e-10)
            assert lo < 2.0 < hi  # the mean of chi2(2) values is 2
    with pytest.raises(ValueError, match="q >= 1"):
        nis_band(0)
    with pytest.raises(ValueError, match="0 < p < 1"):
        nis_band(3, 1.0)
    lo, hi = nis_band(10, 0.99)
    assert classify(10 * hi * 1.01, 10) == ABOVE
    assert classify(10 * lo * 0.99, 10) == BELOW
    assert classify(20.0, 10) == INSIDE
    assert classify(5.0, 0) == EMPTY


def test_tracker_window_drops_non_finite_and_needs_persistence() -> None:
    tr = DivergenceTracker(DivergenceRule(window=3, p=0.99, persist=4))
    assert tr.verdict().verdict == EMPTY and not tr.add([float("nan")]) and not tr.add(None)
    assert tr.add([1.0, float("inf"), 3.0])  # 2 finite values
    v = tr.verdict()
    assert v.q == 2 and v.mean == pytest.approx(2.0) and v.verdict == INSIDE and v.run == 0
    big = [60.0, 60.0]
    for k in range(1, 4):  # above after each, but not yet for persist = 4 updates
        tr.add(big)
        assert tr.verdict().run == k and not tr.verdict().diverged
    tr.add(big)
    assert tr.verdict().diverged and tr.verdict().run == 4
    # the window holds the last 3 updates only: three consistent ones bring it back inside
    for _ in range(3):
        tr.add([2.0, 2.0])
    v = tr.verdict()
    assert v.q == 6 and v.mean == pytest.approx(2.0) and v.run == 0 and not v.diverged
    tr.clear()
    assert tr.verdict().q == 0


def test_consistent_stream_is_not_diverged_and_a_jump_is_found() -> None:
    rng = np.random.default_rng(7)
    n = 2000
    counts = rng.integers(1, 4, n)
    sums = np.array([rng.chisquare(2, c).sum() for c in counts])
    stamps = (np.arange(n) * 500_000_000).astype(np.int64)  # 2 Hz
    rep = divergence_report(sums, counts, stamps, 0)
    assert not rep["diverged"] and rep["first_divergence_s"] is None
    assert rep["fraction_above"] < 0.05 and rep["mean_nis"] == pytest.approx(2.0, abs=0.15)
    bad = sums.copy()
    bad[1200:] *= 6.0  # innovations 2.4x larger than the filter believes from update 1200 on
    rep = divergence_report(bad, counts, stamps, 0)
    assert rep["diverged"]
    # the window fills with bad updates and then must stay above for persist = 20 updates
    assert 600.0 <= rep["first_divergence_s"] <= 600.0 + 0.5 * (20 + 20)
    ser = divergence_series(bad, counts)
    assert ser["diverged"][1300:].all() and not ser["diverged"][:1200].any()
    # updates without innovations (count 0) leave the window as it was
    sums0, counts0 = np.insert(bad, 100, 0.0), np.insert(counts, 100, 0)
    assert divergence_report(sums0, counts0, np.arange(n + 1) * 500_000_000, 0)["diverged"]
    with pytest.raises(ValueError, match="one stamp per update"):
        divergence_report(sums, counts, stamps[:-1], 0)


def _kidnapped(seq, at_fraction: float = 0.5, turn_rad: float = 0.6):
    """The same run, with every bearing from ``at_fraction`` of the epochs on off by ``turn_rad``."""
    z = seq.obs_z.copy()
    start = int(seq.obs_offsets[int(at_fraction * seq.n_epochs)])
    z[start:, 1] = np.angle(np.exp(1j * (z[start:, 1] + turn_rad)))
    return dataclasses.replace(seq, obs_z=z), int(at_fraction * seq.n_epochs)


def _nis_run(seq, estimator: str = "sofastslam", seed: int = 0) -> EpochRecorder:
    est = make_estimator(estimator, FilterConfig.from_sequence(seq, particles=30), np.random.default_rng(seed))
    rec = EpochRecorder(seq.n_epochs)
    run_sequence(est, seq, on_epoch=rec, warmup=False)
    return rec


@pytest.mark.parametrize("estimator", ["sofastslam", "fastslam2"])
def test_a_kidnapped_filter_is_flagged_and_the_same_run_without_it_is_not(estimator: str) -> None:
    seq = make_sequence(seed=2, n_controls=1800)
    good = _nis_run(seq, estimator)
    rep = divergence_report(good.nis_sums, good.nis_counts, seq.epoch_stamps_ns, seq.start_stamp_ns)
    assert not rep["diverged"], rep
    bad_seq, at = _kidnapped(seq)
    bad = _nis_run(bad_seq, estimator)
    np.testing.assert_array_equal(bad.nis_sums[:at], good.nis_sums[:at])  # identical until the kidnapping
    rep = divergence_report(bad.nis_sums, bad.nis_counts, bad_seq.epoch_stamps_ns, bad_seq.start_stamp_ns)
    assert rep["diverged"], rep
    t_kidnap = (int(seq.epoch_stamps_ns[at]) - seq.start_stamp_ns) * 1e-9
    assert rep["first_divergence_s"] >= t_kidnap
    lines = "\n".join(report_lines({"divergence": rep}))
    assert "DIVERGED from" in lines and "consecutive updates" in lines


class _Est:
    last_nis: np.ndarray | None = None


def _state(mon: TrackingMonitor, opts: SessionOptions) -> tuple[str, str]:
    return tracking_state(mon.summary(), opts, nonfinite=False, last_cap_wall=None, jump_stamp=None, n_eff=None,
                          particles=100, last_processed_wall=None)


def test_live_session_state_is_lost_after_the_window_stays_above_the_band() -> None:
    opts = SessionOptions(nis_window=10)
    mon, est = TrackingMonitor(opts), _Est()
    rng = np.random.default_rng(3)
    for _ in range(50):
        est.last_nis = rng.chisquare(2, 2)
        mon.track(est, 2)
    assert _state(mon, opts)[0] == "tracking"
    # NIS 3x the expected value: above the 99 % bound at once (degraded), below 5x it (not lost at once)
    for k in range(9):
        est.last_nis = np.full(2, 6.0)
        mon.track(est, 2)
    state, reason = _state(mon, opts)
    assert state == "degraded" and "NIS" in reason and not mon.summary().diverged
    for _ in range(30):
        est.last_nis = np.full(2, 6.0)
        mon.track(est, 2)
    s = mon.summary()
    assert s.diverged and s.above_band_updates >= opts.nis_window
    state, reason = _state(mon, opts)
    assert state == "lost" and "diverged" in reason and "consecutive updates" in reason
    mon.clear()
    assert _state(mon, opts)[0] == "tracking"


def test_live_session_reports_lost_for_a_diverged_filter_and_not_for_a_consistent_one(tmp_path) -> None:
    """End to end through a SessionManager. The same loop three times: consistent (not lost; its last
    window may be just above the one-sided 99 % bound, ``degraded``, as a consistent stream is now
    and then); declaring half the sensor noise the data has (mean NIS about 4x its expectation,
    below the 5x rule: ``lost`` by the divergence rule); kidnapped (``lost``)."""
    from _live import KIND, scenario, stream
    from service.manager import SessionManager

    m = SessionManager(None, tmp_path, SessionOptions(map_period_s=0.05))
    try:
        cfg, seq = scenario("good", seed=2, n_controls=1800, particles=30)
        bad_seq, _at = _kidnapped(seq)
        half = cfg.sensor.model_copy(update={"sigma_range_m": cfg.sensor.sigma_range_m / 2,
                                             "sigma_bearing_rad": cfg.sensor.sigma_bearing_rad / 2})
        for robot, s_, lost, reason in (("good", seq, False, None), ("noisy", seq, True, "diverged"),
                                        ("kidnapped", bad_seq, True, "NIS")):
            c = cfg.model_copy(update={"robot_id": robot, **({"sensor": half} if robot == "noisy" else {})})
            sess = m.configure(c)
            for msg in stream(c, s_)[1:]:
                assert sess.submit(KIND[type(msg)], msg)
            assert sess.wait_idle(300.0)  # a cold numba compile on a busy machine
            st = sess.status()
            assert (st.state == "lost") == lost, (robot, st.state, st.state_reason)
            if reason:
                assert reason in st.state_reason, (robot, st.state_reason)
            else:
                assert "diverged" not in st.state_reason
    finally:
        m.close()


def test_sparse_gross_outliers_do_not_make_a_consistent_filter_diverged() -> None:
    """1 % of the innovations with a NIS of 400 (a range metres off): with the clip at the chi2(2)
    99.9 % quantile the window stays in its band; without it, those outliers alone flag it."""
    from estimators.divergence import CLIP_NIS, clipped_total

    assert CLIP_NIS == pytest.approx(chi2.ppf(0.999, 2), rel=1e-12)
    rng = np.random.default_rng(11)
    values = [rng.chisquare(2, 2) for _ in range(3000)]
    for i in range(0, 3000, 50):
        values[i][0] = 400.0
    stamps = np.arange(3000) * 500_000_000
    clipped = [clipped_total(v) for v in values]
    raw = [clipped_total(v, None) for v in values]
    rep = divergence_report([s for s, _ in clipped], [n for _, n in clipped], stamps, 0)
    assert not rep["diverged"] and rep["rule"]["clip"] == CLIP_NIS
    rep_raw = divergence_report([s for s, _ in raw], [n for _, n in raw], stamps, 0, DivergenceRule(clip=None))
    assert rep_raw["diverged"]
    tr = DivergenceTracker()  # the live tracker clips the same way
    for v in values:
        tr.add(v)
    assert tr.nis_sum == pytest.approx(sum(s for s, _ in clipped[-20:]))
