"""Ingest: every message in exactly one counter, order per robot through the admin thread, payload
limits, many new robots; with Ingest.handle directly and over a real loopback Zenoh session.

The accounting identity (docs/limits.md): once idle, ``handled`` equals the sum of every other
key of :meth:`service.ingest.LiveService.accounting`.
"""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from _live import CHANNEL, assert_same_estimate, offline, scenario, stream
from clients.publish import open_client_session, publish_messages
from service.ingest import Ingest, LiveService, combine_accounting
from service.manager import SessionManager
from service.messages import Control, RunConfig
from service.options import SessionOptions
from service.zenoh_config import free_endpoint, make_config

WAIT = 300.0  # a cold numba compile on a busy machine
P = "sofastslam/robots/"


def options(**kw) -> SessionOptions:
    base = dict(record=False, publish=False, map_period_s=0.05)
    base.update(kw)
    return SessionOptions(**base)


class Direct:
    """An Ingest without Zenoh and its manager; accounting as LiveService computes it."""

    def __init__(self, opts: SessionOptions, default_config: RunConfig | None = None) -> None:
        self.manager = SessionManager(None, None, opts, default_config)
        self.ingest = Ingest(None, self.manager)

    def idle(self) -> None:
        for _ in range(3):  # the admin thread may start sessions while sessions drain: until both are idle
            assert self.ingest.wait_idle(WAIT) and self.manager.wait_idle(WAIT)
        assert self.ingest.stats()["admin_pending"] == 0

    def accounting(self) -> dict[str, int]:
        return combine_accounting(self.ingest.stats(), self.manager.accounting())

    def close(self) -> None:
        self.ingest.close()
        self.manager.close()


@pytest.fixture
def direct():
    d = Direct(options(max_sessions=4, max_particles=200, max_starts_per_minute=3, max_payload_bytes=4096,
                       max_map_payload_bytes=8192), RunConfig(particles=5))
    try:
        yield d
    finally:
        d.close()


def assert_identity(acc: dict[str, int]) -> None:
    assert acc.get("pending", 0) == 0 and acc.get("ingest:admin_pending", 0) == 0
    assert acc["handled"] == sum(v for k, v in acc.items() if k != "handled"), acc


def test_every_message_class_lands_in_exactly_one_counter(direct):
    cfg, seq = scenario("v", n_controls=120)
    msgs = stream(cfg, seq)
    ing = direct.ingest
    sent = 0

    def put(key: str, payload: bytes) -> None:
        nonlocal sent
        ing.handle(key, payload)
        sent += 1

    put(P + "v/config", msgs[0].to_json())
    half = len(msgs) // 2
    for m in msgs[1:half]:
        put(P + f"v/{CHANNEL[type(m)]}", m.to_json())
    first_control = next(m for m in msgs if isinstance(m, Control))
    hostile = [
        ("elsewhere/robots/v/control", b"{}"),  # unknown key
        (P + "v\n/control", first_control.to_json()),  # robot id with a trailing newline
        (P + "v/nonsense", b"{}"),  # unknown channel (robot with a session)
        (P + "nobody/nonsense", b"{}"),  # unknown channel (no session)
        (P + "v/control", b"[" * 5000),  # too large, robot with a session
        (P + "v/truth/map", b" " * 9000),  # too large on the map key
        (P + "w1/control", b"x" * 5000),  # too large, no session
        (P + "v/config", b"x" * 5000),  # config too large
        (P + "v/config", b"{not json"),  # config malformed
        (P + "v/config", RunConfig(robot_id="other").to_json()),  # robot_id_mismatch
        (P + "v/config", RunConfig(robot_id="v", particles=201).to_json()),  # max_particles
        (P + "w2/control", b'{"stamp_ns": "1000", "seq": 0, "u": [1, 0]}'),  # first message invalid: no session
        (P + "w3/control", first_control.to_json()),  # default sessions until max_sessions (4)
        (P + "w4/observations", json.dumps({"stamp_ns": 1, "seq": 0, "observations": []}).encode()),
        (P + "w5/truth", json.dumps({"stamp_ns": 1, "seq": 0, "x": 0, "y": 0, "theta": 0}).encode()),
        (P + "w6/control", first_control.to_json()),  # max_sessions
        (P + "w7/control", first_control.to_json()),  # max_sessions
        (P + "v/control", first_control.to_json()),  # duplicate (dropped by the worker)
        (P + "v/control", b'{"stamp_ns": 1, "seq": 1, "u": [1e400, 0]}'),  # rejected by the worker
    ]
    for key, payload in hostile:
        put(key, payload)
    for m in msgs[half:]:
        put(P + f"v/{CHANNEL[type(m)]}", m.to_json())
    direct.idle()
    acc = direct.accounting()
    assert acc["handled"] == sent
    assert_identity(acc)
    st = direct.ingest.stats()
    assert st["configs"] == 1
    for reason in ("too_large", "malformed_json", "robot_id_mismatch", "max_particles"):
        assert st[f"config_rejected:{reason}"] == 1, (reason, st)
    assert st["rejected:unknown_key"] == 1 and st["rejected:invalid_robot_id"] == 1
    assert st["rejected:unknown_channel"] == 1 and st["rejected:too_large"] == 1
    assert st["rejected:max_sessions"] == 2 and st["rejected:wrong_type"] == 1
    assert direct.manager.robot_ids() == ["v", "w3", "w4", "w5"]
    v = direct.manager.get("v")
    vs = v.status()
    n_data = len(msgs) - 1
    assert vs.received == n_data + 5  # its stream, unknown channel, two too large, duplicate, worker-rejected: no config
    assert vs.rejected.get("too_large") == 2 and vs.rejected.get("unknown_channel") == 1
    assert vs.config_errors == 4
    assert_same_estimate(v.estimate(), offline(cfg, seq))


def test_a_config_then_data_at_once_applies_before_the_data(direct):
    """The config and the first controls of a new robot, and of a restart, are applied in order."""
    cfg, seq = scenario("o", n_controls=60)
    msgs = stream(cfg, seq)
    gate = threading.Event()
    real = direct.manager.configure

    def slow_configure(config):
        gate.wait(WAIT)  # the admin thread is busy: data arrives while the config is pending
        return real(config)

    direct.manager.configure = slow_configure  # type: ignore[method-assign]
    for m in msgs:
        assert direct.ingest.handle(P + f"o/{'config' if isinstance(m, RunConfig) else CHANNEL[type(m)]}", m.to_json())
    assert direct.manager.get("o") is None
    gate.set()
    direct.idle()
    s1 = direct.manager.get("o")
    assert not s1.is_default_config and s1.config.seed == cfg.seed
    assert_same_estimate(s1.estimate(), offline(cfg, seq))
    gate.clear()
    cfg2 = cfg.model_copy(update={"seed": cfg.seed + 1})
    assert direct.ingest.handle(P + "o/config", cfg2.to_json())
    for m in msgs[1:]:
        assert direct.ingest.handle(P + f"o/{CHANNEL[type(m)]}", m.to_json())
    assert direct.manager.get("o") is s1  # the restart is pending; its data waits behind it
    gate.set()
    direct.idle()
    s2 = direct.manager.get("o")
    assert s2 is not s1 and s2.config.seed == cfg2.seed
    assert s2.status().received == len(msgs) - 1 and s1.status().received == len(msgs) - 1
    assert_same_estimate(s2.estimate(), offline(cfg2, seq))
    assert_identity(direct.accounting())


def test_admin_queue_overflow_is_counted_and_loses_nothing_else():
    d = Direct(options(admin_queue_size=5, admin_queue_bytes=1 << 20), RunConfig(particles=5))
    try:
        gate = threading.Event()
        real = d.manager.configure
        d.manager.configure = lambda c: (gate.wait(WAIT), real(c))[1]  # type: ignore[method-assign]
        assert d.ingest.handle(P + "q/config", RunConfig(robot_id="q", particles=5).to_json())
        deadline = time.monotonic() + WAIT
        while d.ingest.stats()["admin_pending"] != 1 or d.ingest.admin_queue_bytes:  # taken by the admin thread
            assert time.monotonic() < deadline
            time.sleep(0.001)
        taken = [d.ingest.handle(P + "q/control", Control(stamp_ns=25_000_000 * (i + 1), seq=i, u=[1, 0]).to_json())
                 for i in range(8)]
        assert taken == [True] * 5 + [False] * 3
        gate.set()
        d.idle()
        acc = d.accounting()
        assert acc["ingest:dropped:admin_queue_full"] == 3 and acc["processed:control"] == 5
        assert acc["handled"] == 9
        assert_identity(acc)
    finally:
        d.close()


def test_payload_limit_is_inclusive(direct):
    direct.ingest.handle(P + "s/config", RunConfig(robot_id="s", particles=5).to_json())
    direct.idle()
    body = Control(stamp_ns=25_000_000, seq=0, u=[1.0, 0.0]).to_json()
    at_limit = body + b" " * (4096 - len(body))  # JSON allows trailing whitespace
    assert len(at_limit) == 4096
    assert direct.ingest.handle(P + "s/control", at_limit)
    assert not direct.ingest.handle(P + "s/control", at_limit + b" ")
    direct.idle()
    st = direct.manager.get("s").status()
    assert st.controls_processed == 1 and st.rejected == {"too_large": 1}


def zenoh_live(opts: SessionOptions, default_config: RunConfig | None = None):
    """A LiveService on a free loopback port; its sessions answer the state queryable (publish_messages needs it)."""
    opts = SessionOptions(**{**opts.__dict__, "publish": True})
    ep = free_endpoint()
    return LiveService(make_config(listen=[ep]), None, opts, default_config), ep


def test_many_new_robots_do_not_stall_a_valid_one_and_never_run_on_the_callback():
    n_ids, limit = 300, 256
    svc, ep = zenoh_live(options(max_sessions=limit), RunConfig(particles=5))
    creators: list[str] = []
    real_start = svc.manager._start

    def recording_start(config, *, default):
        creators.append(threading.current_thread().name)
        return real_start(config, default=default)

    svc.manager._start = recording_start  # type: ignore[method-assign]
    cfg, seq = scenario("valid", n_controls=200)
    try:
        with open_client_session([ep]) as zs:
            flood_done = threading.Event()

            def flood() -> None:
                body = Control(stamp_ns=25_000_000, seq=0, u=[1.0, 0.0]).to_json()
                with open_client_session([ep]) as zf:
                    time.sleep(0.5)
                    for i in range(n_ids):
                        zf.put(f"{P}flood{i:03d}/control", body, congestion_control=zenoh.CongestionControl.BLOCK)
                    time.sleep(0.5)  # session.close() does not flush
                flood_done.set()

            t = threading.Thread(target=flood)
            t.start()
            res = publish_messages(zs, stream(cfg, seq), rate=0, window=200, wait_timeout=WAIT, config_timeout=WAIT)
            t.join(WAIT)
            assert flood_done.is_set()
        assert svc.wait_idle(WAIT)
        acc = svc.accounting()
        deadline = time.monotonic() + 10.0
        while acc["handled"] < 1 + res.sent_data + n_ids and time.monotonic() < deadline:  # the last puts in flight
            time.sleep(0.05)
            assert svc.wait_idle(WAIT)
            acc = svc.accounting()
    finally:
        svc.close()
    assert res.completed and res.status.controls_processed == seq.n_controls
    assert_same_estimate(svc.manager.get("valid").estimate(), offline(cfg, seq))
    st = svc.ingest.stats()
    assert len(svc.manager.robot_ids()) == limit
    assert st["rejected:max_sessions"] == n_ids - (limit - 1) >= 44
    # handled counts messages (a batch as its members), the ingest's received counts samples
    assert acc["handled"] == st["received"] - st["routed"] + svc.manager.accounting()["received"]
    assert acc["handled"] >= 1 + res.sent_data + n_ids
    assert_identity(acc)
    assert creators and set(creators) == {"ingest-admin"}, set(creators)


def test_identity_over_real_zenoh_with_hostile_messages():
    svc, ep = zenoh_live(options(max_sessions=8, max_payload_bytes=2048), RunConfig(particles=5))
    cfg, seq = scenario("zv", n_controls=80)
    hostile = [
        ("sofastslam/robots/zv/control", b"not json"),
        ("sofastslam/robots/zv/control", b"x" * 3000),
        ("sofastslam/robots/zv/config", b'{"robot_id": "zv", "particles": 100000}'),
        ("sofastslam/robots/zv/nonsense", b"{}"),
        ("sofastslam/robots/zz/observations", b'{"stamp_ns": 18446744073709551616, "seq": 0, "observations": []}'),
        ("sofastslam/robots/zw/control", Control(stamp_ns=1, seq=0, u=[1.0, 0.0]).to_json()),
        ("sofastslam/robots/bad.id/control", b"{}"),
    ]
    try:
        with open_client_session([ep]) as zs:
            res = publish_messages(zs, stream(cfg, seq), rate=0, wait_timeout=WAIT, config_timeout=WAIT,
                                   batch=1)  # single messages: max_payload_bytes is 2 KiB here
            for key, payload in hostile:
                zs.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            expected = 1 + res.sent_data + len(hostile)
            deadline = time.monotonic() + WAIT
            while svc.ingest.stats()["received"] < expected and time.monotonic() < deadline:
                time.sleep(0.02)
        assert svc.wait_idle(WAIT)
        acc = svc.accounting()
    finally:
        svc.close()
    st = svc.ingest.stats()
    valid_configs = st["configs"] + st.get("config_rejected:restart_rate", 0)  # publish_messages may resend it
    assert valid_configs >= 1
    assert acc["handled"] == res.sent_data + len(hostile) + valid_configs
    assert_identity(acc)
    assert st["config_rejected:max_particles"] == 1 and st["rejected:invalid_robot_id"] == 1
    assert st["rejected:out_of_range"] == 1  # a stamp beyond int64, robot without a session
    assert svc.manager.robot_ids() == ["zv", "zw"]
    zv = svc.manager.get("zv").status()
    assert zv.rejected == {"malformed_json": 1, "too_large": 1, "unknown_channel": 1}
    assert zv.config_errors == 1 and zv.controls_processed == seq.n_controls


def test_a_rejected_config_keeps_the_outputs_and_is_published_as_an_event(monkeypatch):
    """Issue 11, point 7: a config rejected before or after validation leaves the session's
    pose publication and state queryable as they were; the rejection is an event on Zenoh."""
    import service.session as session_mod
    from clients.publish import query_status
    from service.messages import PoseEstimate, SessionEvent, parse

    real = session_mod.make_estimator

    def failing(name, fcfg, rng):
        if fcfg.particles == 13:
            raise RuntimeError("no estimator (test)")
        return real(name, fcfg, rng)

    monkeypatch.setattr(session_mod, "make_estimator", failing)
    svc, ep = zenoh_live(options(max_particles=100), RunConfig(particles=5))
    cfg, seq = scenario("kept", n_controls=120)
    msgs = stream(cfg, seq)
    half = len(msgs) // 2
    poses: list[bytes] = []
    events: list[bytes] = []
    try:
        with open_client_session([ep]) as zs:
            sub_p = zs.declare_subscriber("sofastslam/slam/kept/pose", lambda s: poses.append(s.payload.to_bytes()))
            sub_e = zs.declare_subscriber("sofastslam/slam/kept/events", lambda s: events.append(s.payload.to_bytes()))
            try:
                time.sleep(0.3)  # declarations propagate asynchronously
                res1 = publish_messages(zs, msgs[:half], rate=0, wait_timeout=WAIT, config_timeout=WAIT)
                digest = res1.status.config_digest
                for bad in (cfg.model_copy(update={"particles": 101}), cfg.model_copy(update={"particles": 13})):
                    zs.put("sofastslam/robots/kept/config", bad.to_json(), congestion_control=zenoh.CongestionControl.BLOCK)
                deadline = time.monotonic() + WAIT
                while time.monotonic() < deadline:
                    st = query_status(zs, "kept")
                    if st is not None and st.config_errors == 2:
                        break
                    time.sleep(0.02)
                n_before = len(poses)
                pubs = {ch: zs.declare_publisher(f"sofastslam/robots/kept/{ch}",
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
                        for ch in set(CHANNEL.values())}
                for m in msgs[half:]:
                    pubs[CHANNEL[type(m)]].put(m.to_json())
                deadline = time.monotonic() + WAIT
                while time.monotonic() < deadline:
                    st = query_status(zs, "kept")
                    if st is not None and st.received == len(msgs) - 1 and st.pending == 0:
                        break
                    time.sleep(0.02)
                deadline = time.monotonic() + 10.0
                while time.monotonic() < deadline and len(events) < 3:
                    time.sleep(0.02)
            finally:
                sub_p.undeclare()
                sub_e.undeclare()
        session = svc.manager.get("kept")
        estimate = session.estimate()
    finally:
        svc.close()
    assert st.config_digest == digest and st.config_errors == 2 and "config_error" in (st.last_config_error or "")
    assert st.controls_processed == seq.n_controls and st.received == len(msgs) - 1
    assert len(poses) > n_before and parse(PoseEstimate, poses[-1]).controls_processed == seq.n_controls
    assert_same_estimate(estimate, offline(cfg, seq))
    got = [(e.kind, e.reason) for e in (parse(SessionEvent, b) for b in events)]
    assert ("config_rejected", "max_particles") in got and ("config_rejected", "config_error") in got
