"""Releases by the reorder windows at real time (docs/live-performance.md, "Two control periods a pass"):
the wake rule of batches, :meth:`ReorderBuffer.pop_ready` against :meth:`ReorderBuffer.release_ready`,
and the lane's release in columns of controls whose windows passed (service/session_lane.py,
``_release_due``) against the per-member path and the offline run."""

from __future__ import annotations

import logging
import math
import random
import time

import pytest

from _live import assert_same_estimate, offline, scenario, stream
from service.messages import Control, GroundTruth, Observations, TrueMap
from service.messages_batch import Batch, batch_payload
from service.options import RateLimitedLog, SessionOptions
from service.reorder import ReorderBuffer
from service.session_inputs import InputQueue
from service.session_lane import SessionLane
from service.manager import SessionManager
from test_session_lane import _compare, _records

WAIT = 300.0  # a cold numba compile on a busy machine


def _queue(options: SessionOptions) -> InputQueue:
    cfg, _ = scenario("w")
    return InputQueue(cfg, options, RateLimitedLog(logging.getLogger("test")), None)


def test_a_batch_without_observations_waits_for_the_worker_one_with_them_wakes_it():
    q = _queue(SessionOptions())
    assert q.hold_s == pytest.approx(q.options.reorder_window_s + 2 * q.defer_s)
    ctl = Control(stamp_ns=10, seq=0, u=[1.0, 0.0])
    tru = GroundTruth(stamp_ns=10, seq=0, x=0.0, y=0.0, theta=0.0, observed_landmark_ids=[1, 2])
    obs = Observations(stamp_ns=10, seq=0, observations=[])
    plain = batch_payload([(ctl, ctl.to_json()), (tru, tru.to_json())])
    with_obs = batch_payload([(ctl, ctl.to_json()), (obs, obs.to_json())])
    q.sleeping = True
    # the worker wakes by itself before a control arriving now could be released: no wake
    q.wake_by = time.monotonic() + 0.5 * q.hold_s
    assert q.submit_raw("batch", Batch, plain) and not q.wake.is_set()
    assert q.submit_raw("control", Control, ctl.to_json()) and not q.wake.is_set()
    assert q.submit_raw("batch", Batch, with_obs) and q.wake.is_set()  # an epoch's latency is what counts
    q.wake.clear()
    q.wake_by = time.monotonic() + 10 * q.hold_s + 1.0  # it would wake too late for the control's bound
    assert q.submit_raw("batch", Batch, plain) and q.wake.is_set()
    q.wake.clear()
    q.wake_by = math.inf
    assert q.submit_raw("truth", GroundTruth, tru.to_json()) and q.wake.is_set()


def _feed(buf: ReorderBuffer, rng: random.Random, n: int, now: float) -> list[tuple[str, int, int]]:
    """Accept ``n`` random (partly out of order, duplicated) controls and epochs, arrived over the last
    0.2 s; returns what was accepted."""
    out = []
    for _ in range(n):
        kind = "control" if rng.random() < 0.7 else "observations"
        stamp = rng.randrange(0, 400) * 1000
        seq = rng.randrange(0, 300)
        msg = type("M", (), {"stamp_ns": stamp, "seq": seq})()
        if buf.accept(kind, msg, None, None, now - rng.random() * 0.2):
            out.append((kind, stamp, seq))
    return out


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("windowed", [True, False])
def test_pop_ready_pops_exactly_what_release_ready_releases(seed, windowed):
    opts = SessionOptions(reorder_window_s=0.1, reorder_max=40)
    rlog = RateLimitedLog(logging.getLogger("test"))
    a, b = ReorderBuffer("a", opts, 0, rlog), ReorderBuffer("b", opts, 0, rlog)
    now = time.monotonic()
    got_a: list[tuple[str, int, int]] = []
    got_b: list[tuple[str, int, int]] = []

    def proc(into):
        def process(kind, msg, raw, data):
            into.append((kind, msg.stamp_ns, msg.seq))
            return msg.seq % 5 != 0  # some inputs do not change the estimate
        return process

    for rnd in range(4):
        ra, rb = random.Random(seed * 10 + rnd), random.Random(seed * 10 + rnd)
        assert _feed(a, ra, 60, now) == _feed(b, rb, 60, now)
        a.release_ready(proc(got_a), windowed)
        for e in b.pop_ready(windowed):
            b.release_entry(e, proc(got_b))
        assert got_a == got_b
        assert [e[:4] for e in a.heap] == [e[:4] for e in b.heap]
        assert [e[:4] for e in a.arrivals] == [e[:4] for e in b.arrivals]
        assert (a.last_processed_stamp, a.last_processed_kind, a.gaps, a.late, a.dropped) == (
            b.last_processed_stamp, b.last_processed_kind, b.gaps, b.late, b.dropped)
    assert got_a  # something was released


def _paced(msgs: list) -> list[list[bytes]]:
    """The stream as real time batches it (a control period's control and truth pose in one sample, an
    epoch with its period's), grouped by interval: an epoch's sample, then the controls up to the next."""
    groups: list[list[bytes]] = [[]]
    by_stamp: dict[int, list] = {}
    for m in msgs:
        by_stamp.setdefault(m.stamp_ns, []).append(m)
    for stamp in sorted(by_stamp):
        ms = by_stamp[stamp]
        if any(isinstance(m, Observations) for m in ms):  # the epoch first, then the controls beyond it
            groups.append([])
        groups[-1].append(batch_payload([(m, m.to_json()) for m in ms]))
    return [g for g in groups if g]


@pytest.mark.parametrize("estimator", ["sofastslam", "fastslam1", "fastslam2"])
def test_controls_released_by_their_windows_in_columns_equal_the_per_member_path(tmp_path, monkeypatch, estimator):
    """Each interval's control batches are submitted at once and left to their reorder windows (the
    watermark stops at the last epoch), then the epoch follows: the worker releases the interval's
    controls by their windows in columns; the lane off releases them one by one. The estimates,
    counters, mean history and every recorded topic are the same, and the offline run's."""
    cfg, seq = scenario("wr", estimator=estimator, n_controls=90)
    msgs = [m for m in stream(cfg, seq)[1:] if not isinstance(m, TrueMap)]
    groups = _paced(msgs)
    sizes: list[int] = []  # controls of each release in columns by _release_due
    release_cols, release_due = SessionLane._release_cols, SessionLane._release_due
    inside = [False]

    def counted(self, cs, *args):
        if inside[0]:
            sizes.append(len(cs))
        return release_cols(self, cs, *args)

    def due(self, windowed):
        inside[0] = True
        try:
            release_due(self, windowed)
        finally:
            inside[0] = False

    monkeypatch.setattr(SessionLane, "_release_cols", counted)
    monkeypatch.setattr(SessionLane, "_release_due", due)
    runs, lane_sizes = {}, []
    for lane in (True, False):
        monkeypatch.setattr(SessionLane, "lane_enabled", lane)
        with SessionManager(None, tmp_path / f"lane-{lane}", SessionOptions(map_period_s=60.0, publish=False)) as m:
            s = m.configure(cfg)
            for g in groups:
                for p in g:
                    assert s.submit_raw("batch", Batch, p)
                assert s.wait_idle(WAIT)  # the interval's controls released by their windows
            est, st, tr, path = s.estimate(), s.status(), s.trajectory(), s.recording_path
        runs[lane] = (est, st, (tr.mean_stamps_ns, tr.mean), _records(path))
        if lane:
            lane_sizes, sizes[:] = list(sizes), []
    _compare(runs[True], runs[False])
    assert_same_estimate(runs[True][0], offline(cfg, seq))
    st = runs[True][1]
    assert st.controls_processed == seq.n_controls and st.observations_processed == seq.n_epochs
    assert not st.dropped and not st.late
    assert max(lane_sizes) >= 2  # windows released several controls at once, in columns
    assert not sizes  # the lane off never takes columns


def test_samples_taken_together_keep_each_members_own_arrival(tmp_path):
    """Two samples of one pass taken as one batch by the lane: each buffered member's reorder window counts
    from its own sample's arrival (never from the later one's: a window is not shortened, nor lengthened)."""
    cfg, seq = scenario("ar", n_controls=40)
    ctl = [m for m in stream(cfg, seq)[1:] if isinstance(m, (Control, GroundTruth))]
    first = [m for m in ctl if m.stamp_ns <= ctl[5].stamp_ns]
    second = [m for m in ctl if ctl[5].stamp_ns < m.stamp_ns <= ctl[11].stamp_ns]
    items = [("batch", None, batch_payload([(m, m.to_json()) for m in ms]), (Batch, "batch"), t)
             for ms, t in ((first, 100.0), (second, 200.0))]
    with SessionManager(None, tmp_path, SessionOptions(map_period_s=60.0, publish=False)) as m:
        s = m.configure(cfg)
        assert s.wait_idle(WAIT)
        with s._lock:  # the worker cannot run a pass meanwhile
            assert s._take_batch(items)
            buffered = sorted((e[0], e[4]) for e in s._order.heap)
            received = s._in.received
        want = sorted([(c.stamp_ns, 100.0) for c in first if isinstance(c, Control)]
                      + [(c.stamp_ns, 200.0) for c in second if isinstance(c, Control)])
        assert buffered == want  # no epoch yet: every control waits (for its window), with its own arrival
        assert received == len(first) + len(second) - 2  # the two samples themselves were never queued here
