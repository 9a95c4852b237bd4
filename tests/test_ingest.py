"""Zenoh ingest end to end on loopback (free ports): publish client, bad payloads, two robots, outputs.

Every zenoh session is closed in a fixture's ``finally`` (a callback subscriber left open
hangs the interpreter at exit) and every wait is bounded.
"""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from _live import CHANNEL, assert_same_estimate, offline, position_error, scenario, stream
from clients.publish import PublishError, open_client_session, publish_messages, query_status
from service.ingest import LiveService
from service.messages import Control, MapEstimate, PoseEstimate, SessionState, parse
from service.messages_batch import PoseBatch
from service.options import SessionOptions
from service.zenoh_config import exposure_warnings, free_endpoint, is_loopback_endpoint, make_config, parse_override
from service.zenoh_security import ZenohExposureError

WAIT = 60.0


@pytest.fixture
def live(tmp_path):
    ep = free_endpoint()
    svc = LiveService(make_config(listen=[ep]), tmp_path, SessionOptions(map_period_s=0.05))
    try:
        yield svc, ep
    finally:
        svc.close()


@pytest.fixture
def client(live):
    _svc, ep = live
    with open_client_session([ep]) as zs:
        yield zs


def test_config_is_loopback_only_and_overridable():
    cfg = make_config(listen=["tcp/127.0.0.1:7447"], overrides=["transport/link/tx/lease:12000"])
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 12000
    assert exposure_warnings(cfg) == []
    with pytest.raises(ZenohExposureError, match="beyond loopback"):
        make_config(listen=["tcp/0.0.0.0:7447"])
    wide = make_config(listen=["tcp/0.0.0.0:7447"], insecure=True)
    assert len(exposure_warnings(wide)) == 1 and "beyond loopback" in exposure_warnings(wide)[0]
    authed = make_config(
        listen=["tcp/0.0.0.0:7447"],
        overrides=['transport/auth/usrpwd/user:"u"', 'transport/auth/usrpwd/password:"p"'],
    )
    assert exposure_warnings(authed) == []
    assert is_loopback_endpoint("tcp/[::1]:1") and is_loopback_endpoint("udp/127.0.0.2:5")
    assert not is_loopback_endpoint("tcp/192.168.1.2:7447")
    assert parse_override('mode:"client"') == ("mode", '"client"')
    with pytest.raises(ValueError, match="KEY:JSON5"):
        parse_override("mode")
    with pytest.raises(ValueError, match="zenoh config"):
        make_config(overrides=["no/such/key:1"])


def test_publish_as_fast_as_possible_matches_offline_and_publishes_outputs(live, client):
    svc, _ep = live
    cfg, seq = scenario("z1")
    poses: list[bytes] = []
    batches: list[bytes] = []
    maps: list[bytes] = []
    sub_p = client.declare_subscriber("sofastslam/slam/z1/pose", lambda s: poses.append(s.payload.to_bytes()))
    sub_b = client.declare_subscriber("sofastslam/slam/z1/poses", lambda s: batches.append(s.payload.to_bytes()))
    sub_m = client.declare_subscriber("sofastslam/slam/z1/map", lambda s: maps.append(s.payload.to_bytes()))
    n_updates = seq.n_controls + seq.n_epochs
    try:
        time.sleep(0.3)  # let the subscriptions reach the service (declarations propagate asynchronously)
        res = publish_messages(client, stream(cfg, seq), rate=0, window=200, wait_timeout=WAIT)
        # the final pose, and the map of the last update: maps are put every map_period_s (0.5 s; the first at a
        # phase of it fixed by the robot id, possibly before any update), which a fast run may not have reached
        # when its last pose arrives
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not (
            poses and parse(PoseEstimate, poses[-1]).update_index == n_updates
            and maps and parse(MapEstimate, maps[-1]).update_index == n_updates
        ):
            time.sleep(0.01)
    finally:
        sub_p.undeclare()
        sub_b.undeclare()
        sub_m.undeclare()
    assert res.completed and res.status is not None
    st = res.status
    assert st.controls_processed == seq.n_controls and st.observations_processed == seq.n_epochs
    assert st.received == res.sent_data and not st.rejected and not st.dropped
    s = svc.manager.get("z1")
    assert_same_estimate(s.estimate(), offline(cfg, seq))
    assert position_error(s.estimate(), seq) < 2.0
    # a pose after every processed input, the poses of each worker pass in one PoseBatch on .../poses (consecutive
    # updates) and the latest on .../pose; outputs use DROP congestion control (a slow subscriber must not stall
    # the session), so under heavy load a whole sample may be dropped on the way: what arrives is in order, valid
    passes = [[p for p in parse(PoseBatch, b).poses] for b in batches]
    assert passes and all([p.update_index for p in ps] == list(range(ps[0].update_index, ps[0].update_index + len(ps)))
                          for ps in passes)
    got = [p for ps in passes for p in ps]
    latest = [parse(PoseEstimate, p) for p in poses]
    assert latest and [p.update_index for p in latest] == sorted(set(p.update_index for p in latest))
    idx = [p.update_index for p in got]
    assert idx == sorted(set(idx)) and idx[-1] <= n_updates
    assert all(p.robot_id == "z1" for p in got)
    final = s.pose()
    assert final.update_index == n_updates
    assert final.controls_processed == seq.n_controls and final.observations_processed == seq.n_epochs
    assert maps and parse(MapEstimate, maps[-1]).landmarks
    # the state queryable answers the full state
    replies = list(client.get("sofastslam/slam/z1/state", timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is not None
    state = parse(SessionState, replies[0].ok.payload.to_bytes())
    assert state.status.controls_processed == seq.n_controls
    assert state.pose is not None and state.map is not None and len(state.map.landmarks) > 0


def test_bad_payloads_over_zenoh_are_rejected_and_counted(live, client):
    svc, _ep = live
    cfg, seq = scenario("z2", n_controls=120)
    msgs = stream(cfg, seq)
    res = publish_messages(client, msgs[:40], rate=0, wait_timeout=WAIT)
    pub = client.declare_publisher("sofastslam/robots/z2/control", congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        for payload in (b"not json", b'{"stamp_ns": 1}', b'{"stamp_ns": 9000000000, "seq": 7777, "u": [NaN, 1]}'):
            pub.put(payload)
        last = msgs[39] if isinstance(msgs[39], Control) else next(m for m in reversed(msgs[:40]) if isinstance(m, Control))
        pub.put(last.to_json())  # duplicate
    finally:
        pub.undeclare()
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        st = query_status(client, "z2")
        if st is not None and st.received >= res.sent_data + 4 and st.pending == 0:
            break
        time.sleep(0.02)
    assert st.rejected == {"malformed_json": 1, "missing_field": 1, "non_finite": 1}
    assert st.dropped == {"duplicate": 1}
    # the rest of the stream on the same session: the result is the one without the bad messages
    pubs = {ch: client.declare_publisher(f"sofastslam/robots/z2/{ch}", congestion_control=zenoh.CongestionControl.BLOCK)
            for ch in set(CHANNEL.values())}
    try:
        for m in msgs[40:]:
            pubs[CHANNEL[type(m)]].put(m.to_json())
    finally:
        for p in pubs.values():
            p.undeclare()
    total = res.sent_data + 4 + len(msgs) - 40
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        st = query_status(client, "z2")
        if st is not None and st.received >= total and st.pending == 0:
            break
        time.sleep(0.02)
    assert st.received == total and st.controls_processed == seq.n_controls
    assert_same_estimate(svc.manager.get("z2").estimate(), offline(cfg, seq))


def test_encoded_messages_are_put_as_given(live, client):
    """publish_messages puts an Encoded message's payload unchanged (here: one it must reject)."""
    from clients.publish import Encoded

    svc, _ep = live
    cfg, seq = scenario("enc", n_controls=60)
    msgs = stream(cfg, seq, include_truth=False)
    first = next(i for i, m in enumerate(msgs) if isinstance(m, Control))
    items = [msgs[0]] + [Encoded(m, m.to_json()) for m in msgs[1:first]] + [Encoded(msgs[first], b'{"stamp_ns": 1}')]
    items += [Encoded(m, m.to_json()) for m in msgs[first + 1:]]
    res = publish_messages(client, items, rate=0, wait_timeout=WAIT, batch=1)
    st = res.status
    assert st.rejected == {"missing_field": 1} and st.controls_processed == seq.n_controls - 1
    # batched, the payload goes into a batch as given: the whole batch is rejected, as one message
    cfg2 = cfg.model_copy(update={"robot_id": "enc2"})
    items = [cfg2] + [Encoded(it.msg, it.payload) for it in items[1:]]
    res = publish_messages(client, items, rate=0, wait_timeout=WAIT, batch=16)
    st = res.status
    assert st.rejected == {"missing_field": 1}
    assert seq.n_controls - 16 <= st.controls_processed < seq.n_controls - 1
    assert st.received == res.sent_data - 15


def test_two_robots_streaming_at_once_are_independent_and_correct(live, tmp_path):
    svc, ep = live
    runs = {"ra": scenario("ra", seed=4), "rb": scenario("rb", seed=5, n_controls=200)}
    errors: list[BaseException] = []

    def go(rid: str) -> None:
        try:
            with open_client_session([ep]) as zs:
                cfg, seq = runs[rid]
                publish_messages(zs, stream(cfg, seq), rate=0, window=100, wait_timeout=WAIT)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=go, args=(rid,)) for rid in runs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT * 2)
    assert not errors, errors
    assert svc.manager.robot_ids() == ["ra", "rb"]
    for rid, (cfg, seq) in runs.items():
        assert_same_estimate(svc.manager.get(rid).estimate(), offline(cfg, seq))


def test_real_time_rate_paces_the_stream(live, client):
    cfg, seq = scenario("rt", n_controls=40)  # 1 s of data at 40 Hz
    res = publish_messages(client, stream(cfg, seq), rate=2.0, wait_timeout=WAIT)
    assert 0.45 <= res.wall_s <= 10.0  # 1 s of stamps at 2x takes >= ~0.5 s (+ config handshake; loaded CI)
    assert res.status.controls_processed == 40


def test_publisher_without_service_fails_with_a_clear_error():
    ep = free_endpoint()
    with open_client_session([ep]) as zs:
        cfg, seq = scenario("none", n_controls=8)
        with pytest.raises(PublishError, match="no zenoh peer connected"):
            publish_messages(zs, stream(cfg, seq), rate=0, config_timeout=0.5)


def test_channel_names_match_ingest():
    from service.ingest import CHANNELS

    assert set(CHANNEL.values()) | {"config", "batch"} == set(CHANNELS)


def test_replay_command_streams_a_log(live, tmp_path, capsys):
    from clients.cmd_replay import main as replay_main
    from service.mcaplog import write_sequence

    svc, ep = live
    cfg, seq = scenario("logged", n_controls=80)
    path = tmp_path / "run.mcap"
    write_sequence(path, cfg, seq)
    assert replay_main(path, robot="replayed", rate=0.0, connect=[ep], wait_timeout=WAIT) == 0
    assert "replayed" in capsys.readouterr().out
    s = svc.manager.get("replayed")
    assert s is not None and s.config.robot_id == "replayed" and s.config.seed == cfg.seed
    st = s.status()
    assert st.controls_processed == seq.n_controls and st.observations_processed == seq.n_epochs
    assert_same_estimate(s.estimate(), offline(cfg, seq))



def test_bench_service_smoke(tmp_path):
    """bench-service end to end on a tiny budget: its own service subprocess, 1 robot for 1 s at real time."""
    from clients.cli import build_parser
    from clients.cmd_bench_service import main as bench_main

    args = build_parser().parse_args(
        ["bench-service", "--skip-fast", "--robots", "1", "--duration", "1", "--particles", "10", "--no-record"]
    )
    res = bench_main(args)
    rt = res["realtime"][0]
    assert rt["errors"] == [] and rt["all_processed"]
    assert rt["latency_ms"]["n"] >= 4 and rt["latency_ms"]["p99"] < 1000.0
    assert res["service_exit_code"] == 0  # stopped cleanly on SIGTERM
