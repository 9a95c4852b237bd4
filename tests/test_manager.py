"""SessionManager admission limits and config failures (no Zenoh): max_particles, max_sessions,
max_starts_per_minute, a config that fails after validation, retired accounting, recorder health."""

from __future__ import annotations

import os
import signal
import time

import pytest

import service.manager as manager_mod
import service.session as session_mod
from _live import KIND, scenario, stream
from service.manager import ConfigRejected, SessionManager, recording_files
from service.manager_limits import StartLimiter
from service.messages import Control, RunConfig
from service.options import SessionOptions

WAIT = 300.0  # a cold numba compile on a busy machine


def no_record(**kw) -> SessionOptions:
    return SessionOptions(record=False, publish=False, **kw)


@pytest.fixture
def manager():
    m = SessionManager(None, None, no_record(max_sessions=3, max_starts_per_minute=3, max_particles=50))
    try:
        yield m
    finally:
        m.close()


def control(i: int) -> Control:
    return Control(stamp_ns=25_000_000 * (i + 1), seq=i, u=[1.0, 0.0])


def test_config_rejected_is_a_value_error_with_a_reason():
    exc = ConfigRejected("max_particles", "too many")
    assert isinstance(exc, ValueError) and exc.reason == "max_particles" and exc.message == str(exc) == "too many"


def test_particles_over_the_limit_are_rejected_naming_the_flag(manager):
    running = manager.configure(RunConfig(robot_id="a", particles=50, seed=1))
    with pytest.raises(ConfigRejected) as err:
        manager.configure(RunConfig(robot_id="a", particles=51, seed=2))
    assert err.value.reason == "max_particles"
    assert "51" in err.value.message and "50" in err.value.message
    assert "--max-particles" in err.value.message and "SOFASTSLAM_MAX_PARTICLES" in err.value.message
    assert manager.get("a") is running and not running.closed  # untouched, never clamped
    assert running.config.particles == 50 and running.config.seed == 1
    kinds = [(e.kind, e.reason) for e in manager.events.recent("a")]
    assert kinds == [("session_started", ""), ("config_rejected", "max_particles")]
    st = running.status()
    assert st.config_errors == 1 and "max_particles" in (st.last_config_error or "")
    assert st.received == 0  # a rejected config never counts as received


def test_a_default_config_over_the_limit_is_refused_at_construction():
    with pytest.raises(ConfigRejected, match="--max-particles"):
        SessionManager(None, None, no_record(max_particles=10), RunConfig(particles=11))


def test_max_sessions_limits_new_robots_not_restarts(manager):
    for rid in ("a", "b", "c"):
        manager.configure(RunConfig(robot_id=rid, particles=5))
    with pytest.raises(ConfigRejected) as err:
        manager.configure(RunConfig(robot_id="d", particles=5))
    assert err.value.reason == "max_sessions" and "--max-sessions" in err.value.message
    with pytest.raises(ConfigRejected) as err:
        manager.get_or_create("e")  # a robot streaming without a config is refused the same way
    assert err.value.reason == "max_sessions"
    assert manager.robot_ids() == ["a", "b", "c"]
    b2 = manager.configure(RunConfig(robot_id="b", particles=7))  # a restart is not a new session
    assert manager.get("b") is b2 and b2.config.particles == 7
    assert manager.get_or_create("a").config.robot_id == "a"  # an existing session is returned


def test_starts_per_minute_limit_restarts_of_one_robot(manager):
    sessions = [manager.configure(RunConfig(robot_id="a", particles=5, seed=s)) for s in range(3)]
    with pytest.raises(ConfigRejected) as err:
        manager.configure(RunConfig(robot_id="a", particles=5, seed=9))
    assert err.value.reason == "restart_rate" and "--max-starts-per-minute" in err.value.message
    assert manager.get("a") is sessions[-1] and not sessions[-1].closed
    manager.configure(RunConfig(robot_id="b", particles=5))  # other robots are not affected


def test_start_limiter_window_slides():
    now = [0.0]
    lim = StartLimiter(2, 60.0, clock=lambda: now[0])
    lim.record("a")
    now[0] = 30.0
    lim.record("a")
    with pytest.raises(ConfigRejected, match="2 session starts in the last 60 s"):
        lim.check("a")
    lim.check("b")
    now[0] = 60.0  # the first start left the window
    lim.check("a")
    assert lim.starts("a") == 1
    with pytest.raises(ValueError):
        StartLimiter(0)


def test_starts_of_many_robots_stay_bounded():
    now = [0.0]
    lim = StartLimiter(1, 1.0, max_robots=10, clock=lambda: now[0])
    for i in range(100):
        now[0] = float(i)
        lim.record(f"r{i}")
    assert len(lim._starts) <= 11


def test_a_config_that_fails_to_build_leaves_the_running_session_untouched(manager, monkeypatch):
    cfg, seq = scenario("f", n_controls=40)
    running = manager.configure(cfg)
    real = session_mod.make_estimator

    def failing(name, fcfg, rng):
        if fcfg.particles == 13:
            raise RuntimeError("estimator cannot be built (test)")
        return real(name, fcfg, rng)

    monkeypatch.setattr(session_mod, "make_estimator", failing)
    with pytest.raises(ConfigRejected) as err:
        manager.configure(cfg.model_copy(update={"particles": 13}))
    assert err.value.reason == "config_error" and "estimator cannot be built" in err.value.message
    assert manager.get("f") is running and not running.closed
    for m in stream(cfg, seq)[1:]:  # the running session still takes its stream
        assert running.submit(KIND[type(m)], m)
    assert running.wait_idle(WAIT)
    st = running.status()
    assert st.controls_processed == seq.n_controls and st.config_errors == 1
    assert ("config_rejected", "config_error") in [(e.kind, e.reason) for e in manager.events.recent("f")]


def test_a_session_that_fails_after_opening_its_file_leaves_no_file(tmp_path, monkeypatch):
    with SessionManager(None, tmp_path, SessionOptions(publish=False)) as m:
        ok = m.configure(RunConfig(robot_id="g", particles=5))
        assert recording_files(m.recordings_dir, "g") == [ok.recording_path]
        real = manager_mod.RobotSession

        def late_failure(config, **kw):  # a session whose construction fails once its file exists
            if config.particles == 6:
                (m.recordings_dir / "g-20260101T000000.000000Z.mcap").write_bytes(b"")
                raise OSError(f"cannot declare outputs for {m.recordings_dir / 'x.mcap'} (test)")
            return real(config, **kw)

        monkeypatch.setattr(manager_mod, "RobotSession", late_failure)
        with pytest.raises(ConfigRejected, match="cannot declare outputs") as err:
            m.configure(RunConfig(robot_id="g", particles=6))
        assert "<data-dir>/recordings/x.mcap" in err.value.message and str(tmp_path) not in err.value.message
        assert recording_files(m.recordings_dir, "g") == [ok.recording_path]
        assert m.get("g") is ok
        h = m.recorder_health()
        assert h is not None and h.alive and h.restarts == 0


def test_retired_sessions_keep_counting(manager):
    s1 = manager.configure(RunConfig(robot_id="a", particles=5, seed=1))
    for i in range(5):
        assert s1.submit("control", control(i))
    assert s1.wait_idle(WAIT)
    s2 = manager.configure(RunConfig(robot_id="a", particles=5, seed=2))
    for i in range(3):
        assert s2.submit("control", control(i))
    assert manager.wait_idle(WAIT)
    deadline = time.monotonic() + WAIT
    while manager._finishing and time.monotonic() < deadline:  # the replaced session's close finishes
        time.sleep(0.01)
    assert not manager._finishing and s1.closed
    acc = manager.accounting()
    assert acc["received"] == 8 and acc["processed:control"] == 8 and acc.get("pending", 0) == 0
    assert acc["received"] == sum(v for k, v in acc.items() if k != "received")


def test_no_recorder_health_without_recording(manager):
    assert manager.recorder_health() is None


def test_a_writer_restart_is_an_event_per_live_session(tmp_path):
    with SessionManager(None, tmp_path, SessionOptions(publish=False)) as m:
        a = m.configure(RunConfig(robot_id="a", particles=5))
        b = m.configure(RunConfig(robot_id="b", particles=5))
        first = {s.robot_id: s.recording_path for s in (a, b)}
        os.kill(m._host.pid, signal.SIGKILL)
        deadline = time.monotonic() + WAIT
        while time.monotonic() < deadline:
            events = {rid: [e for e in m.events.recent(rid) if e.kind == "recorder_restarted"] for rid in "ab"}
            if all(events.values()):
                break
            time.sleep(0.02)
        assert all(len(v) == 1 for v in events.values()), events
        for rid, s in (("a", a), ("b", b)):
            d = events[rid][0].details
            assert d["old_file"] == first[rid].name and d["new_file"] == s.recording_path.name != first[rid].name
        h = m.recorder_health()
        assert h.alive and h.restarts == 1


def test_events_are_kept_per_robot_and_a_flood_is_throttled():
    from service.events import EventPublisher, events_key

    ev = EventPublisher(None, history=3, max_robots=2)
    assert ev.emit("a", "config_rejected", "x", reason="max_particles", throttle_s=60.0) is not None
    assert ev.emit("a", "config_rejected", "x", reason="max_particles", throttle_s=60.0) is None
    assert ev.emit("a", "config_rejected", "y", reason="restart_rate", throttle_s=60.0) is not None
    assert ev.suppressed == 1
    for i in range(5):
        ev.emit("a", "session_restarted", f"r{i}")
    assert [e.message for e in ev.recent("a")] == ["r2", "r3", "r4"]  # the newest `history`
    ev.emit("b", "session_started", "b")
    ev.emit("c", "session_started", "c")  # max_robots: the robot with the oldest newest event is forgotten
    assert ev.recent("a") == [] and [e.robot_id for e in ev.recent("c")] == ["c"]
    assert events_key("r1") == "sofastslam/slam/r1/events"
