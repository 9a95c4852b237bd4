"""RobotSession / SessionManager without Zenoh: stream handling, robustness, equality with offline runs."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from _live import KIND, assert_same_estimate, offline, position_error, scenario, stream
from service.ingest import Ingest
from service.messages import Control, Observation, Observations, PoseEstimate, RunConfig
from service.manager import SessionManager
from service.options import SessionOptions

WAIT = 60.0


@pytest.fixture
def manager(tmp_path):
    m = SessionManager(None, tmp_path, SessionOptions(map_period_s=0.05))
    try:
        yield m
    finally:
        m.close()


def feed(session, msgs) -> None:
    for m in msgs:
        assert session.submit(KIND[type(m)], m)


def run_clean(manager, cfg, seq):
    s = manager.configure(cfg)
    feed(s, stream(cfg, seq)[1:])
    assert s.wait_idle(WAIT)
    return s


def test_clean_stream_equals_offline_run(manager):
    cfg, seq = scenario("r1")
    s = run_clean(manager, cfg, seq)
    st = s.status()
    assert st.controls_processed == seq.n_controls
    assert st.observations_processed == seq.n_epochs
    assert st.truth_received == seq.n_controls
    assert not st.rejected and not st.dropped and not st.late and not st.seq_gaps
    assert st.last_control_seq == seq.n_controls - 1
    assert st.last_processed_stamp_ns == int(seq.control_stamps_ns[-1])
    assert_same_estimate(s.estimate(), offline(cfg, seq))
    assert position_error(s.estimate(), seq) < 2.0
    pose = s.pose()
    assert isinstance(pose, PoseEstimate)
    np.testing.assert_allclose([pose.x, pose.y, pose.theta], s.estimate().pose, atol=1e-9)
    m = s.map()
    assert len(m.landmarks) == len(s.estimate().landmark_ids) > 0
    tr = s.trajectory()
    assert len(tr.path) == seq.n_epochs and tr.path_stamps_ns == seq.epoch_stamps_ns.tolist()
    assert len(tr.mean) == seq.n_controls + seq.n_epochs


def test_every_bad_message_is_rejected_counted_and_changes_nothing(manager):
    cfg, seq = scenario("bad")
    ref = offline(cfg, seq)
    ingest = Ingest(None, manager)
    key = "sofastslam/robots/bad/"
    msgs = stream(cfg, seq)
    assert ingest.handle(key + "config", msgs[0].to_json())
    assert ingest.wait_idle(WAIT)  # configs are handled on the ingest's admin thread
    s = manager.get("bad")
    half = len(msgs) // 2
    chan = {"Control": "control", "Observations": "observations", "GroundTruth": "truth", "TrueMap": "truth/map"}
    for m in msgs[1:half]:
        assert ingest.handle(key + chan[type(m).__name__], m.to_json())
    assert s.wait_idle(WAIT)
    last = max(m.stamp_ns for m in msgs[1:half] if isinstance(m, Control))
    sent_control = [m for m in msgs[1:half] if isinstance(m, Control)]
    bad = [
        ("control", b'{"stamp_ns": 1, "seq": '),  # malformed JSON
        ("control", b"\xff\xfe not utf8"),  # malformed (bytes)
        ("control", b'{"stamp_ns": 5, "u": [1.0, 0.0]}'),  # schema: missing seq
        ("control", b'{"stamp_ns": -5, "seq": 99999, "u": [1.0, 0.0]}'),  # out_of_range: negative stamp
        ("control", json.dumps({"stamp_ns": last + 1, "seq": 99998, "u": [1.0, 0.0], "extra": 1}).encode()),
        ("control", f'{{"stamp_ns": {last + 1}, "seq": 99997, "u": [NaN, 0.0]}}'.encode()),  # NaN
        ("observations", f'{{"stamp_ns": {last + 1}, "seq": 99996, "observations": [{{"range_m": Infinity, "bearing_rad": 0}}]}}'.encode()),
        ("control", json.dumps({"stamp_ns": last + 1, "seq": 99995, "u": [1.0, 0.0, 2.0]}).encode()),  # shape
        ("control", Control(stamp_ns=last - 100_000_000, seq=99994, u=[3.0, 0.0]).to_json()),  # old stamp
        ("observations", Observations(stamp_ns=last - 50_000_000, seq=99993, observations=[
            Observation(range_m=5.0, bearing_rad=0.1, landmark_id=3)]).to_json()),  # old stamp
        ("control", sent_control[-1].to_json()),  # duplicate (same seq, same content)
        ("control", Control(stamp_ns=last + 1, seq=sent_control[-2].seq, u=[9.0, 0.5]).to_json()),  # duplicate seq
        ("nonsense", b"{}"),  # unknown channel
    ]
    for ch, payload in bad:
        ingest.handle(key + ch, payload)  # queued (late, duplicate: dropped by the worker) or rejected
    assert not ingest.handle("sofastslam/robots/bad robot!/control", sent_control[0].to_json())
    ingest.handle("sofastslam/robots/bad/config", RunConfig(robot_id="other").to_json())  # rejected, not data
    assert ingest.wait_idle(WAIT)
    assert manager.get("bad") is s  # the running session is untouched
    for m in msgs[half:]:
        assert ingest.handle(key + chan[type(m).__name__], m.to_json())
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.rejected == {
        "malformed_json": 2, "missing_field": 1, "out_of_range": 1, "unknown_field": 1, "non_finite": 2,
        "shape": 1, "unknown_channel": 1,
    }
    assert st.config_errors == 1 and st.last_config_error.startswith("robot_id_mismatch: ")
    assert st.received == len(msgs) - 1 + len(bad)  # data messages only: the configs are not counted
    assert st.late == {"control": 1, "observations": 1}
    assert st.dropped == {"duplicate": 2}
    assert st.controls_processed == seq.n_controls and st.observations_processed == seq.n_epochs
    assert not st.seq_gaps and not st.time_jump_back
    assert ingest.stats()["rejected:invalid_robot_id"] == 1
    assert_same_estimate(s.estimate(), ref)


def test_reordered_within_window_gives_same_result(manager):
    cfg, seq = scenario("ro")
    msgs = stream(cfg, seq)
    body = msgs[1:]
    # swap each observation with the control that follows it, and every 5th pair of controls
    for i in range(len(body) - 1):
        if isinstance(body[i], Observations) and isinstance(body[i + 1], Control):
            body[i], body[i + 1] = body[i + 1], body[i]
    s = manager.configure(cfg)
    feed(s, body)
    assert s.wait_idle(WAIT)
    st = s.status()
    assert not st.late and not st.dropped
    assert_same_estimate(s.estimate(), offline(cfg, seq))


def test_seq_gaps_are_counted(manager):
    cfg, seq = scenario("gap")
    msgs = stream(cfg, seq, include_truth=False)
    controls = [i for i, m in enumerate(msgs) if isinstance(m, Control)]
    drop = {controls[10], controls[11], controls[50]}
    s = manager.configure(cfg)
    feed(s, [m for i, m in enumerate(msgs[1:], 1) if i not in drop])
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.seq_gaps == {"control": 3}
    assert st.controls_processed == seq.n_controls - 3


def test_time_jump_back_is_reported_and_reset_on_request(manager):
    cfg, seq = scenario("jump")
    s = run_clean(manager, cfg, seq)
    n = s.status().controls_processed
    s.submit("control", Control(stamp_ns=1_000_000, seq=0 + 10_000, u=[3.0, 0.0]))
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.time_jump_back and st.time_jump_back_stamp_ns == 1_000_000
    assert st.dropped == {"time_jump_back": 1}
    assert st.state == "degraded" and "time jumped back" in st.state_reason
    assert st.controls_processed == n
    s.reset((1.0, 2.0, 0.5))
    st = s.status()
    assert not st.time_jump_back
    p = s.pose()
    assert p.trigger == "reset"
    np.testing.assert_allclose([p.x, p.y, p.theta], [1.0, 2.0, 0.5], atol=1e-12)
    assert len(s.map().landmarks) == 0
    s.submit("control", Control(stamp_ns=2_000_000, seq=0, u=[3.0, 0.0]))
    s.submit("control", Control(stamp_ns=27_000_000, seq=1, u=[3.0, 0.0]))
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.controls_processed == n + 2
    assert s.pose().x > 1.0


def test_dt_capped_and_observations_before_control(manager):
    cfg, seq = scenario("dt")
    s = manager.configure(cfg)
    s.submit("observations", Observations(stamp_ns=0, seq=0, observations=[
        Observation(range_m=5.0, bearing_rad=0.0, landmark_id=1)]))
    s.submit("control", Control(stamp_ns=10_000_000_000, seq=0, u=[1.0, 0.0]))  # 10 s gap
    s.submit("observations", Observations(stamp_ns=10_000_000_000, seq=1, observations=[]))
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.observations_before_control == 1
    assert st.dt_capped == 1
    assert st.state == "degraded" and "dt capped" in st.state_reason
    # capped at max_dt_s = 1 s: 1 m/s for 1 s from the origin (the particles move by about 1 m)
    assert abs(s.pose().x - 1.0) < 0.5


def test_streaming_without_config_gets_default_config(manager):
    ingest = Ingest(None, manager)
    assert ingest.handle("sofastslam/robots/anon/control", Control(stamp_ns=25_000_000, seq=0, u=[3.0, 0.0]).to_json())
    assert ingest.wait_idle(WAIT)  # a new robot's first message is handled on the admin thread
    s = manager.get("anon")
    assert s is not None and s.is_default_config
    assert s.config.robot_id == "anon" and s.config.estimator == "sofastslam" and s.config.seed is not None
    assert s.wait_idle(WAIT)
    st = s.status()
    assert st.default_config and st.controls_processed == 1


def test_new_config_restarts_session_and_old_recording_is_finished(manager, tmp_path):
    cfg, seq = scenario("re")
    s1 = run_clean(manager, cfg, seq)
    s2 = manager.configure(cfg.model_copy(update={"seed": 5}))
    assert s2 is not s1 and manager.get("re") is s2
    assert s2.status().controls_processed == 0
    from service.mcaplog import LogError, read_log

    deadline = time.monotonic() + WAIT
    while True:  # the old session finishes in the background
        try:
            lg = read_log(s1.recording_path, recover=False)  # finished: no recovery needed
            break
        except LogError:
            assert time.monotonic() < deadline, "old recording not finished"
            time.sleep(0.05)
    assert s1.closed and s1.recording_path != s2.recording_path
    assert len(lg.controls) == seq.n_controls


def test_keep_recordings_deletes_only_the_oldest_finished_files_of_that_robot(tmp_path):
    from service.mcaplog import read_log
    from service.manager import recording_files

    opts = SessionOptions(map_period_s=0.05, keep_recordings=2)
    with SessionManager(None, tmp_path, opts) as m:
        m.set_keep_recordings("sim", 1)
        cfg, seq = scenario("sim", n_controls=30)
        other, oseq = scenario("sim-2", n_controls=30)  # an id that starts with "sim-": never sim's files
        paths, other_paths = [], []
        for k in range(4):
            s = m.configure(cfg.model_copy(update={"seed": k}))
            feed(s, stream(cfg, seq)[1:])
            assert s.wait_idle(WAIT)
            paths.append(s.recording_path)
            o = m.configure(other.model_copy(update={"seed": k}))
            other_paths.append(o.recording_path)
            time.sleep(0.01)  # distinct UTC names
        deadline = time.monotonic() + WAIT
        while len(recording_files(m.recordings_dir, "sim")) > 1 or len(recording_files(m.recordings_dir, "sim-2")) > 2:
            assert time.monotonic() < deadline, "old recordings not pruned"
            time.sleep(0.05)
        assert recording_files(m.recordings_dir, "sim") == [paths[-1]]  # the live one survives
        assert recording_files(m.recordings_dir, "sim-2") == other_paths[-2:]
    assert len(read_log(paths[-1], recover=False).controls) == seq.n_controls  # finished on close
    with pytest.raises(ValueError, match="keep_recordings"):
        SessionOptions(keep_recordings=-1)


def test_bounded_path_history_serves_the_recent_path_with_its_stamps(tmp_path):
    """A session keeps at most path_history_max epochs of path: the offline path's tail, stamped."""
    cfg, seq = scenario("hist", n_controls=240)  # 30 epochs
    with SessionManager(None, None, SessionOptions(record=False, path_history_max=6)) as m:
        s = run_clean(m, cfg, seq)
        traj = s.trajectory()
        est = s.estimate()
    full = offline(cfg, seq)
    n = len(traj.path)
    assert 3 <= n <= 6 and est.path_stamps_index[0] == seq.n_epochs - n
    np.testing.assert_array_equal(np.asarray(traj.path), full.path[-n:])
    assert traj.path_stamps_ns == seq.epoch_stamps_ns[-n:].tolist()
    np.testing.assert_array_equal(est.pose, full.pose)  # the filter itself is unchanged
    with pytest.raises(ValueError, match="path_history_max"):
        SessionOptions(path_history_max=1)


def test_two_robots_are_independent_and_correct(manager):
    cfg_a, seq_a = scenario("a", seed=1)
    cfg_b, seq_b = scenario("b", seed=2, n_controls=200)
    sa, sb = manager.configure(cfg_a), manager.configure(cfg_b)
    ma, mb = stream(cfg_a, seq_a)[1:], stream(cfg_b, seq_b)[1:]

    def go(s, msgs):
        feed(s, msgs)

    ta, tb = threading.Thread(target=go, args=(sa, ma)), threading.Thread(target=go, args=(sb, mb))
    ta.start(), tb.start()
    ta.join(WAIT), tb.join(WAIT)
    assert sa.wait_idle(WAIT) and sb.wait_idle(WAIT)
    assert manager.robot_ids() == ["a", "b"]
    assert_same_estimate(sa.estimate(), offline(cfg_a, seq_a))
    assert_same_estimate(sb.estimate(), offline(cfg_b, seq_b))


def test_full_queue_drops_and_counts_without_blocking(tmp_path):
    with SessionManager(None, None, SessionOptions(queue_size=5, record=False)) as m:
        cfg, seq = scenario("q")
        s = m.configure(cfg)
        msgs = [x for x in stream(cfg, seq, include_truth=False)[1:]][:40]
        with s._lock:  # the worker cannot take items off the queue while we hold its lock
            t0 = time.monotonic()
            ok = [s.submit(KIND[type(x)], x) for x in msgs]
            assert time.monotonic() - t0 < 1.0
        assert sum(ok) <= 6 + 64  # queue size plus at most one batch taken before it blocked
        assert s.wait_idle(WAIT)
        st = s.status()
        assert st.dropped["queue_full"] == len(msgs) - sum(ok)


def test_tracking_state_from_nis(manager):
    cfg, seq = scenario("good", seed=3)
    assert run_clean(manager, cfg, seq).status().state == "tracking"
    cfg2, seq2 = scenario("bad-noise", seed=3, noise_scale=8.0)  # 8x the declared noise
    st = run_clean(manager, cfg2, seq2).status()
    assert st.state in ("degraded", "lost") and "NIS" in st.state_reason
    assert st.nis_mean > st.nis_bound_99


def test_reset_rejects_bad_pose(manager):
    cfg, seq = scenario("rp")
    s = manager.configure(cfg)
    with pytest.raises(ValueError, match="3 finite numbers"):
        s.reset((1.0, float("nan"), 0.0))
    with pytest.raises(KeyError):
        manager.reset("nobody")
