"""The in-order lane of a session's worker (service/session_lane.py; docs/live-performance.md, "The in-order lane").

The same batched stream through the lane and through the per-member path (the lane switched
off) gives exactly the same estimate (and the offline run's), the same counters, the same mean
history and a recording with the same records on every topic, in order: in order, with seq
gaps and a capped dt, for every estimator (those with ``predict_many`` and those without), and
with batches out of order or overlapping what is buffered (which the lane hands to the
per-member path).
"""

from __future__ import annotations

import random

import pytest
from mcap.reader import make_reader

from _live import KIND, assert_same_estimate, offline, scenario, stream
from service.manager import SessionManager
from service.messages import Control, GroundTruth, Observations, TrueMap
from service.messages_batch import Batch, batch_payload
from service.options import SessionOptions
from service.session_lane import SessionLane

WAIT = 300.0  # a cold numba compile on a busy machine
TAKEN: dict[bool, list[int]] = {}  # lane on/off -> members of each take of the lane (one sample or consecutive ones)


def _records(path) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = {}
    with open(path, "rb") as f:
        for _sch, ch, m in make_reader(f).iter_messages():
            out.setdefault(ch.topic, []).append((m.log_time, m.data))
    return out


def _run(tmp_path, name: str, cfg, samples: list[bytes], lane: bool, monkeypatch, truth_map=None):
    monkeypatch.setattr(SessionLane, "lane_enabled", lane)
    taken = TAKEN[lane] = []
    release = SessionLane._release_lane

    def counted(self, cb, *arrivals):  # the batches the lane took
        taken.append(cb.members())
        release(self, cb, *arrivals)

    monkeypatch.setattr(SessionLane, "_release_lane", counted)
    d = tmp_path / name
    with SessionManager(None, d, SessionOptions(map_period_s=60.0, publish=False)) as m:
        s = m.configure(cfg)
        if truth_map is not None:
            assert s.submit("truth_map", truth_map)
        for p in samples:
            assert s.submit_raw("batch", Batch, p)
        assert s.wait_idle(WAIT)
        est, st = s.estimate(), s.status()
        tr = s.trajectory()
        hist = (tr.mean_stamps_ns, tr.mean)
        path = s.recording_path
    return est, st, hist, _records(path)


def _batches(msgs: list, sizes: list[int]) -> list[bytes]:
    out, i, k = [], 0, 0
    while i < len(msgs):
        n = sizes[k % len(sizes)]
        out.append(batch_payload([(m, m.to_json()) for m in msgs[i:i + n]]))
        i, k = i + n, k + 1
    return out


def _compare(a, b) -> None:
    est_a, st_a, hist_a, rec_a = a
    est_b, st_b, hist_b, rec_b = b
    assert_same_estimate(est_a, est_b)
    da, db = st_a.model_dump(), st_b.model_dump()
    for k in ("age_s", "started_unix_s", "recording", "state", "state_reason"):
        da.pop(k), db.pop(k)
    assert da == db
    assert hist_a == hist_b
    assert sorted(rec_a) == sorted(rec_b)
    for topic in rec_a:
        assert rec_a[topic] == rec_b[topic], topic


@pytest.mark.parametrize("estimator", ["sofastslam", "fastslam1", "fastslam2", "ufastslam", "sofastslam-rm"])
def test_the_lane_equals_the_per_member_path_and_the_offline_run(tmp_path, monkeypatch, estimator):
    cfg, seq = scenario("ln", estimator=estimator, n_controls=200)
    msgs = stream(cfg, seq)
    data = [m for m in msgs[1:] if not isinstance(m, TrueMap)]
    tmap = next((m for m in msgs if isinstance(m, TrueMap)), None)
    samples = _batches(data, [64, 7, 1, 30])
    on = _run(tmp_path, "on", cfg, samples, True, monkeypatch, tmap)
    off = _run(tmp_path, "off", cfg, samples, False, monkeypatch, tmap)
    _compare(on, off)
    assert sum(TAKEN[True]) == len(data) and not TAKEN[False]  # every member by the lane (when on)
    assert_same_estimate(on[0], offline(cfg, seq))
    st = on[1]
    assert st.controls_processed == seq.n_controls and st.observations_processed == seq.n_epochs
    assert st.received == len(data) + 1 and not st.rejected and not st.dropped  # the true map too
    assert len(on[3]["/slam/estimate"]) == seq.n_controls + seq.n_epochs
    assert len(on[3]["/control"]) == seq.n_controls and len(on[3]["/truth"]) == sum(isinstance(m, GroundTruth) for m in data)


def test_seq_gaps_and_a_capped_dt_are_counted_as_by_the_per_member_path(tmp_path, monkeypatch):
    cfg, seq = scenario("gp", n_controls=160)
    data = [m for m in stream(cfg, seq)[1:] if not isinstance(m, TrueMap)]
    # drop every 5th control (seq gaps) and shift the second half by 3 s (one dt beyond max_dt_s)
    ctl = [m for m in data if isinstance(m, Control)]
    gone = {m.seq for m in ctl[3::5]}
    half = ctl[len(ctl) // 2].stamp_ns
    out = []
    for m in data:
        if isinstance(m, Control) and m.seq in gone:
            continue
        if m.stamp_ns >= half:
            m = m.model_copy(update={"stamp_ns": m.stamp_ns + 3_000_000_000})
        out.append(m)
    samples = _batches(out, [20, 64])
    on = _run(tmp_path, "on", cfg, samples, True, monkeypatch)
    off = _run(tmp_path, "off", cfg, samples, False, monkeypatch)
    _compare(on, off)
    assert sum(TAKEN[True]) == len(out)
    st = on[1]
    assert st.dt_capped == 1 and st.seq_gaps["control"] == len(gone) and st.controls_processed == len(ctl) - len(gone)


def test_batches_out_of_order_take_the_per_member_path_with_the_same_result(tmp_path, monkeypatch):
    cfg, seq = scenario("oo", n_controls=200)
    data = [m for m in stream(cfg, seq)[1:] if not isinstance(m, TrueMap)]
    rng = random.Random(3)
    chunks = [data[i:i + 16] for i in range(0, len(data), 16)]
    samples = []
    for c in chunks:  # members shuffled inside some batches; a few samples sent twice (duplicates, late)
        c = list(c)
        if rng.random() < 0.4:
            rng.shuffle(c)
        samples.append(batch_payload([(m, m.to_json()) for m in c]))
        if rng.random() < 0.1:
            samples.append(samples[-1])
    on = _run(tmp_path, "on", cfg, samples, True, monkeypatch)
    off = _run(tmp_path, "off", cfg, samples, False, monkeypatch)
    _compare(on, off)
    assert on[1].dropped.get("duplicate", 0) > 0
    assert 0 < sum(TAKEN[True]) < sum(len(Batch.model_validate_json(p)) for p in samples)  # some by the lane


def test_a_member_beyond_the_limits_is_rejected_alone_by_either_path(tmp_path, monkeypatch):
    cfg, seq = scenario("lm", n_controls=80)
    cfg = cfg.model_copy(update={"limits": cfg.limits.model_copy(update={"max_abs_control": 50.0})})
    data = [m for m in stream(cfg, seq)[1:] if not isinstance(m, TrueMap)]
    k = next(i for i, m in enumerate(data) if isinstance(m, Control) and m.seq == 30)
    data[k] = data[k].model_copy(update={"u": [60.0, 0.0]})
    samples = _batches(data, [64])
    on = _run(tmp_path, "on", cfg, samples, True, monkeypatch)
    off = _run(tmp_path, "off", cfg, samples, False, monkeypatch)
    _compare(on, off)
    assert on[1].rejected == {"out_of_range": 1}
    assert KIND[Observations] == "observations"


def test_a_non_finite_pose_inside_a_run_is_restored_and_the_rest_applied_one_by_one(tmp_path, monkeypatch):
    import numpy as np

    from estimators.equivariant import EquivariantTimeUpdate

    cfg, seq = scenario("dv", n_controls=120)
    data = [m for m in stream(cfg, seq)[1:] if not isinstance(m, TrueMap)]
    real = EquivariantTimeUpdate.predict_many
    calls = {"n": 0}

    def poisoned(self, controls, dts, out):  # the 5th run's third pose comes out non-finite, once
        real(self, controls, dts, out)
        calls["n"] += 1
        if calls["n"] == 5 and len(dts) >= 4:
            out[2, 0] = np.nan

    monkeypatch.setattr(EquivariantTimeUpdate, "predict_many", poisoned)
    samples = _batches(data, [64])
    est, st, hist, rec = _run(tmp_path, "on", cfg, samples, True, monkeypatch)
    n_ctl = sum(isinstance(m, Control) for m in data)
    assert st.diverged == 1 and st.dropped == {"diverged": 1}
    assert st.controls_processed == n_ctl - 1 and st.observations_processed == seq.n_epochs
    assert len(rec["/control"]) == n_ctl  # the diverged control is recorded too
    assert len(rec["/slam/estimate"]) == n_ctl - 1 + seq.n_epochs
    assert np.all(np.isfinite(est.pose)) and all(np.isfinite(p).all() for p in hist[1])
