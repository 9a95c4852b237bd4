"""A session never dies of its data, and reads never wait for the filter (issue 11, points 2, 3, 7, 8).

One test per single-message case: huge values, a stamp beyond the horizon, a bad reset pose,
a constructed non-finite estimate (restored from a checkpoint), reads while the worker is stuck
in the estimator; and the accounting identity over a mix of inputs.
"""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest

from _live import CHANNEL, KIND, assert_same_estimate, offline, scenario, stream
from estimators.base import estimator_class
from service.events import EventPublisher
from service.messages import Control, GroundTruth, Observation, Observations, TrueMap
from service.options import ByteBudget, SessionOptions
from service.session import RobotSession
from service.session_pool import WorkerPool

WAIT = 300.0  # generous: a cold numba compile on a busy machine


@pytest.fixture
def events():
    return EventPublisher(None)


@pytest.fixture(params=["thread", "pool"])
def make(request, tmp_path, events):
    """Sessions with a worker thread each, or on a pool of two worker threads (service/session_pool.py):
    every guarantee below holds for both."""
    made: list[RobotSession] = []
    pool = WorkerPool(2) if request.param == "pool" else None

    def _make(cfg, record: bool = False, **opts):
        s = RobotSession(
            cfg, options=SessionOptions(map_period_s=0.05, record=record, **opts),
            recordings_dir=tmp_path if record else None, events=events, pool=pool,
        )
        made.append(s)
        return s

    yield _make
    for s in made:
        s.close()
    if pool is not None:
        pool.close()


def feed_raw(s: RobotSession, msgs) -> None:
    for m in msgs:
        assert s.submit_raw(KIND[type(m)], type(m), m.to_json(), CHANNEL[type(m)])


def assert_identity(s: RobotSession) -> dict[str, int]:
    acc = s.accounting()
    assert acc["pending"] == 0
    assert acc["received"] == sum(v for k, v in acc.items() if k != "received"), acc
    return acc


def assert_serves(s: RobotSession) -> None:
    m = s.map()
    assert all(math.isfinite(v) for v in (m.x, m.y, m.theta))
    tr = s.trajectory()
    assert all(math.isfinite(v) for p in tr.path for v in p)
    p = s.pose()
    assert p is not None and all(math.isfinite(v) for v in (p.x, p.y, p.theta))
    st = s.status()
    assert not st.closed
    assert s.snapshot().status.robot_id == s.robot_id


def test_huge_control_and_range_are_rejected_and_the_session_serves(make):
    cfg, seq = scenario("huge")
    msgs = stream(cfg, seq)[1:]
    s = make(cfg)
    half = len(msgs) // 2
    feed_raw(s, msgs[:half])
    assert s.wait_idle(WAIT)
    last = max(m.stamp_ns for m in msgs[:half] if isinstance(m, (Control, Observations)))
    huge_u = json.dumps({"stamp_ns": last + 1, "seq": 900_001, "u": [1e300, 1.0]}).encode()
    huge_r = json.dumps({"stamp_ns": last + 2, "seq": 900_002,
                         "observations": [{"range_m": 1e300, "bearing_rad": 0.1, "landmark_id": 1}]}).encode()
    assert s.submit_raw("control", Control, huge_u)  # queued: validated by the worker
    assert s.submit_raw("observations", Observations, huge_r)
    assert not s.submit("control", Control(stamp_ns=last + 3, seq=900_003, u=[2.0, -5e3]))  # config limit 1e3
    feed_raw(s, msgs[half:])
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.rejected == {"out_of_range": 3}
    assert st.controls_processed == seq.n_controls and st.observations_processed == seq.n_epochs
    assert st.diverged == 0 and not st.dropped
    assert_same_estimate(s.estimate(), offline(cfg, seq))  # the rejected inputs changed nothing
    assert_serves(s)
    assert_identity(s)


def test_stamp_beyond_the_horizon_is_rejected(make):
    cfg, seq = scenario("horizon")
    s = make(cfg, stamp_horizon_s=10.0)
    t0 = cfg.start_stamp_ns
    far = t0 + 11 * 10**9  # 11 s ahead of the last processed stamp (t0 + 25 ms)
    assert s.submit("control", Control(stamp_ns=t0 + 25_000_000, seq=0, u=[1.0, 0.0]))
    assert s.wait_idle(WAIT)
    assert s.submit("control", Control(stamp_ns=far, seq=1, u=[1.0, 0.0]))
    assert s.submit("truth", GroundTruth(stamp_ns=2**63 - 1, seq=0, x=0.0, y=0.0))
    assert s.submit("control", Control(stamp_ns=t0 + 50_000_000, seq=2, u=[1.0, 0.0]))
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.rejected == {"stamp_horizon": 2}
    assert st.controls_processed == 2 and st.last_processed_stamp_ns == t0 + 50_000_000
    assert st.last_control_seq == 2 and st.truth_received == 0
    assert_serves(s)
    assert_identity(s)


def test_first_stamp_is_free_then_the_horizon_applies(make):
    """Before any input is processed (start or reset) a stream may begin at any stamp."""
    cfg, _ = scenario("free")
    s = make(cfg, stamp_horizon_s=1.0)
    t = 10**18
    assert s.submit("control", Control(stamp_ns=t, seq=0, u=[1.0, 0.0]))
    assert s.wait_idle(WAIT)
    assert s.status().controls_processed == 1 and s.status().dt_capped == 1


def test_reset_rejects_huge_and_non_finite_poses(make):
    cfg, _ = scenario("rp")
    s = make(cfg)
    for bad in [(1e308, 0.0, 0.0), (0.0, float("inf"), 0.0), (0.0, 0.0, float("nan")), (1.0, 2.0), ("a", 0, 0)]:
        with pytest.raises(ValueError, match="3 finite numbers"):
            s.reset(bad)  # type: ignore[arg-type]
    s.reset((1.0, 2.0, 0.5))
    p = s.pose()
    assert p.trigger == "reset" and (p.x, p.y, p.theta) == pytest.approx((1.0, 2.0, 0.5), abs=1e-12)
    assert_serves(s)


class _Poison:
    """Make the n-th update of an estimator class leave every particle's ``what`` NaN."""

    def __init__(self, monkeypatch, estimator: str, at: int | None = None, what: str = "poses") -> None:
        cls = estimator_class(estimator)
        orig = cls.update
        self.at = at
        self.calls = 0
        poison = self

        def update(est, z, ids):
            orig(est, z, ids)
            poison.calls += 1
            if poison.at is not None and poison.calls == poison.at:
                getattr(est.ps, what)[:] = np.nan

        monkeypatch.setattr(cls, "update", update)


def test_non_finite_estimate_is_restored_from_a_checkpoint(make, monkeypatch, events):
    cfg, seq = scenario("nan", n_controls=480)
    msgs = stream(cfg, seq)[1:]
    poison = _Poison(monkeypatch, cfg.estimator)
    s = make(cfg, checkpoint_period_s=0.01)
    half = len(msgs) // 2
    feed_raw(s, msgs[:half])
    assert s.wait_idle(WAIT)  # idle: the map is published, and with it a checkpoint taken
    assert s._checkpoint is not None
    before = s.status()
    poison.at = poison.calls + 1  # the next update goes NaN
    feed_raw(s, msgs[half:])
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.diverged == 1 and st.dropped == {"diverged": 1}
    assert st.controls_processed == seq.n_controls  # later inputs processed
    assert st.observations_processed == seq.n_epochs - 1
    assert st.observations_processed > before.observations_processed
    assert st.state != "lost" or "non-finite" not in st.state_reason
    assert_serves(s)
    m = s.map()
    assert len(m.landmarks) > 0 and all(math.isfinite(lm.x) and math.isfinite(lm.y) for lm in m.landmarks)
    tr = s.trajectory()
    assert len(tr.path) == len(tr.path_stamps_ns) > 0 and all(t > 0 for t in tr.path_stamps_ns)
    assert tr.path_stamps_ns == sorted(tr.path_stamps_ns)
    ev = [e for e in events.recent("nan") if e.kind == "diverged"]
    assert len(ev) == 1 and ev[0].details["restored_from"] == "checkpoint"
    assert_identity(s)


def test_non_finite_before_any_checkpoint_restores_the_initial_pose(make, monkeypatch, events):
    cfg, seq = scenario("nan0")
    msgs = stream(cfg, seq, include_truth=False)[1:]
    _Poison(monkeypatch, cfg.estimator, at=1)
    s = make(cfg, checkpoint_period_s=3600.0)
    feed_raw(s, msgs)
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.diverged == 1 and st.dropped == {"diverged": 1}
    assert st.controls_processed == seq.n_controls and st.observations_processed == seq.n_epochs - 1
    assert [e.details["restored_from"] for e in events.recent("nan0")] == ["initial pose"]
    assert_serves(s)
    assert_identity(s)


def test_non_finite_map_with_a_finite_pose_is_caught_at_map_publication(make, monkeypatch, events):
    cfg, seq = scenario("nanmap")
    msgs = stream(cfg, seq, include_truth=False)[1:]
    poison = _Poison(monkeypatch, cfg.estimator, what="lm_mean")
    s = make(cfg, checkpoint_period_s=0.01)
    half = len(msgs) // 2
    feed_raw(s, msgs[:half])
    assert s.wait_idle(WAIT)
    poison.at = poison.calls + sum(isinstance(m, Observations) for m in msgs[half:])  # the last update
    feed_raw(s, msgs[half:])
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.diverged >= 1 and "diverged" not in st.dropped  # no single input to blame
    assert st.controls_processed == seq.n_controls and st.observations_processed == seq.n_epochs
    m = s.map()
    assert all(math.isfinite(lm.x) and math.isfinite(lm.y) for lm in m.landmarks)
    assert [e.details["restored_from"] for e in events.recent("nanmap")][0] == "checkpoint"
    assert_serves(s)
    assert_identity(s)


def test_reads_never_wait_for_a_stuck_worker(make, monkeypatch):
    cfg, seq = scenario("slow")
    msgs = stream(cfg, seq)[1:]
    s = make(cfg)
    feed_raw(s, msgs[:40])
    assert s.wait_idle(WAIT)
    cls = estimator_class(cfg.estimator)
    orig = cls.predict
    entered, release = threading.Event(), threading.Event()

    def predict(est, u, dt):
        entered.set()
        release.wait(5.0)
        orig(est, u, dt)

    monkeypatch.setattr(cls, "predict", predict)
    try:
        feed_raw(s, msgs[40:])
        assert entered.wait(WAIT)  # the worker is inside predict, holding its lock
        for read in (s.status, s.pose, s.map, s.trajectory, s.snapshot, s.accounting):
            t0 = time.monotonic()
            read()
            assert time.monotonic() - t0 < 1.0, read.__name__  # a blocking read would take 5 s
        assert s.status().pending > 0 and not release.is_set()
    finally:
        release.set()
    monkeypatch.setattr(cls, "predict", orig)
    assert s.wait_idle(WAIT)
    assert s.status().controls_processed == seq.n_controls


def test_accounting_identity_over_valid_invalid_duplicate_and_late_inputs(make):
    cfg, seq = scenario("acct", n_controls=480)
    msgs = stream(cfg, seq)[1:]
    s = make(cfg, stamp_horizon_s=60.0)
    third = len(msgs) // 3
    feed_raw(s, msgs[:third])
    assert s.wait_idle(WAIT)
    last = max(m.stamp_ns for m in msgs[:third] if isinstance(m, (Control, Observations)))
    ctl = [m for m in msgs[:third] if isinstance(m, Control)]
    extra = [
        ("control", Control, b"{not json"),  # rejected malformed_json
        ("control", Control, b'{"stamp_ns": "1000", "seq": 5, "u": [1, 0]}'),  # rejected (string stamp)
        ("control", Control, ctl[-1].to_json()),  # dropped duplicate
        ("control", Control, Control(stamp_ns=last - 10**8, seq=800_000, u=[1.0, 0.0]).to_json()),  # late
        ("observations", Observations, Observations(stamp_ns=last - 10**8, seq=800_001, observations=[
            Observation(range_m=4.0, bearing_rad=0.0, landmark_id=2)]).to_json()),  # late
        ("control", Control, Control(stamp_ns=last + 61 * 10**9, seq=800_002, u=[1.0, 0.0]).to_json()),  # horizon
        ("control", Control, Control(stamp_ns=last - 2 * 10**9, seq=800_003, u=[1.0, 0.0]).to_json()),  # jump back
        ("control", Control, json.dumps({"stamp_ns": last + 1, "seq": 800_004, "u": [5e3, 0.0]}).encode()),
        ("truth_map", TrueMap, TrueMap(stamp_ns=0, landmarks=[]).to_json()),
    ]
    for kind, model, payload in extra:
        assert s.submit_raw(kind, model, payload)
    s.count_rejected("unknown_channel")
    s.note_config_error("config_error", "seed -1")  # a config: never counted in received
    feed_raw(s, msgs[third:])
    assert s.wait_idle(WAIT)
    acc = assert_identity(s)
    assert acc["received"] == len(msgs) + len(extra) + 1
    assert acc["processed:control"] == seq.n_controls and acc["processed:observations"] == seq.n_epochs
    n_maps = sum(isinstance(m, TrueMap) for m in msgs) + 1
    assert acc["processed:truth"] == sum(isinstance(m, GroundTruth) for m in msgs)
    assert acc["processed:truth_map"] == n_maps
    assert acc["dropped:duplicate"] == 1 and acc["dropped:time_jump_back"] == 1
    assert acc["late:control"] == 1 and acc["late:observations"] == 1
    assert acc["rejected:stamp_horizon"] == 1 and acc["rejected:out_of_range"] == 1
    assert acc["rejected:malformed_json"] == 1 and acc["rejected:unknown_channel"] == 1
    assert sum(v for k, v in acc.items() if k.startswith("rejected:")) == 5
    st = s.status()
    assert st.config_errors == 1 and st.last_config_error == "config_error: seed -1"
    assert st.truth_maps_received == n_maps
    assert_same_estimate(s.estimate(), offline(cfg, seq))


def test_queue_is_bounded_in_bytes_and_the_bytes_come_back(make):
    cfg, seq = scenario("bytes")
    msgs = [m for m in stream(cfg, seq, include_truth=False)[1:]][:200]
    budget = ByteBudget(10**9)
    s = RobotSession(cfg, options=SessionOptions(record=False, queue_bytes=4000), budget=budget)
    try:
        with s._lock:  # the worker cannot process while we hold its lock
            time.sleep(0.05)
            ok = [s.submit_raw(KIND[type(m)], type(m), m.to_json()) for m in msgs]
            assert s.status().queue_bytes <= 4000
        assert s.wait_idle(WAIT)
        st = s.status()
        assert st.dropped.get("queue_bytes", 0) == len(msgs) - sum(ok) > 0
        assert st.queue_bytes == 0 and budget.used == 0 and budget.peak > 0
        assert_identity(s)
    finally:
        s.close()
    shared = ByteBudget(3000)
    a = RobotSession(cfg.model_copy(update={"robot_id": "ba"}), options=SessionOptions(record=False), budget=shared)
    try:
        with a._lock:
            time.sleep(0.05)
            ok = [a.submit_raw(KIND[type(m)], type(m), m.to_json()) for m in msgs]
        assert a.wait_idle(WAIT)
        assert a.status().dropped.get("total_queue_bytes", 0) == len(msgs) - sum(ok) > 0
        assert shared.used == 0
        assert_identity(a)
    finally:
        a.close()


def test_worker_survives_an_internal_error(make, monkeypatch):
    cfg, seq = scenario("internal")
    msgs = stream(cfg, seq, include_truth=False)[1:]
    s = make(cfg)
    from service.reorder import ReorderBuffer

    orig = ReorderBuffer.accept
    calls = {"n": 0}

    def accept(self, *a):
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("injected")
        return orig(self, *a)

    monkeypatch.setattr(ReorderBuffer, "accept", accept)
    feed_raw(s, msgs)
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.dropped == {"internal_error": 1} and not st.closed
    assert st.controls_processed + st.observations_processed == len(msgs) - 1
    assert_serves(s)
    assert_identity(s)


def test_path_history_is_bounded_in_bytes_and_status_names_the_file_only(tmp_path):
    cfg, seq = scenario("mem", particles=50)
    opts = SessionOptions(map_period_s=0.05, max_path_history_bytes=32 * 50 * 8)  # 8 epochs of 50 particles
    s = RobotSession(cfg, options=opts, recordings_dir=tmp_path)
    try:
        assert s._est.config.path_history_max == 8
        for m in stream(cfg, seq)[1:]:
            assert s.submit(KIND[type(m)], m)
        assert s.wait_idle(WAIT)
        n = len(s.trajectory().path)
        assert 4 <= n <= 8 and s.trajectory().path_stamps_ns == seq.epoch_stamps_ns[-n:].tolist()
        st = s.status()
        assert st.recording == s.recording_path.name and "/" not in st.recording
        assert s.recording_path.parent == tmp_path
    finally:
        s.close()


def test_nis_bound_equals_the_chi2_quantile_and_the_window_skips_non_finite_values():
    """The NIS bound (scipy.special, no scipy.stats import on a first epoch) is chi2.ppf(p, 2q)/q
    to rounding; the window sums the finite NIS values of each epoch only."""
    from scipy.stats import chi2

    from service.tracking import TrackingMonitor, chi2_mean_bound

    for q in (1, 2, 3, 7, 20, 60, 1000):
        for p in (0.95, 0.99):
            assert chi2_mean_bound(q, p) == pytest.approx(float(chi2.ppf(p, 2 * q) / q), rel=1e-12)

    class Est:
        last_nis = None

    mon = TrackingMonitor(SessionOptions(nis_window=3))
    est = Est()
    for v in ([1.0, 2.0], [float("nan"), 4.0], [float("inf")], [0.5, 0.25, 0.25]):
        est.last_nis = np.asarray(v)
        mon.track(est, len(v))
    # the window keeps the last 3 epochs that had a finite value ([inf] adds none): [1, 2], [4], [0.5, 0.25, 0.25]
    s = mon.summary()
    assert s.q == 6 and s.mean == pytest.approx((3.0 + 4.0 + 1.0) / 6) and s.epochs_unassociated == 0
    assert s.bound == chi2_mean_bound(6, 0.99)
    est.last_nis = np.asarray([float("nan")])
    mon.track(est, 1)
    assert mon.summary().epochs_unassociated == 1
