"""Batched samples (``sofastslam/robots/<id>/batch``, service/messages_batch.py; docs/messages.md, "Batches").

In process (an Ingest without Zenoh, as test_ingest_accounting does): a stream sent in batches
gives exactly the estimate of the same stream sent as single messages and of the offline run;
a malformed batch is one reject with the reason of its first bad member and changes nothing; a
member beyond the config's limits is rejected alone; the size limit applies to the whole sample;
the accounting identity holds with batches. Over Zenoh: ``publish_messages`` batches by default,
the live run equals the offline one, the recording holds every message on its own channel, and
the poses of each worker pass arrive as one PoseBatch on ``.../poses``.
"""

from __future__ import annotations

import json
import time

import pytest

from _live import CHANNEL, assert_same_estimate, offline, scenario, stream
from clients.publish import open_client_session, publish_messages
from service.ingest import Ingest, LiveService, combine_accounting
from service.manager import SessionManager
from service.mcaplog import read_log, sequence_from_log
from service.messages import Control, GroundTruth, MessageError, Observations, PoseEstimate, RunConfig, TrueMap, parse
from service.messages_batch import MAX_BATCH_MESSAGES, Batch, PoseBatch, batch_payload
from service.options import SessionOptions
from service.zenoh_config import free_endpoint, make_config

WAIT = 300.0  # a cold numba compile on a busy machine
P = "sofastslam/robots/"


class Direct:
    def __init__(self, opts: SessionOptions) -> None:
        self.manager = SessionManager(None, None, opts, RunConfig(particles=5))
        self.ingest = Ingest(None, self.manager)

    def idle(self) -> None:
        for _ in range(3):
            assert self.ingest.wait_idle(WAIT) and self.manager.wait_idle(WAIT)

    def accounting(self) -> dict[str, int]:
        return combine_accounting(self.ingest.stats(), self.manager.accounting())

    def close(self) -> None:
        self.ingest.close()
        self.manager.close()


@pytest.fixture
def direct():
    d = Direct(SessionOptions(record=False, publish=False, map_period_s=0.05, max_payload_bytes=64 * 1024))
    try:
        yield d
    finally:
        d.close()


def chunks(msgs: list, n: int) -> list[list]:
    return [msgs[i:i + n] for i in range(0, len(msgs), n)]


def send_batched(ing: Ingest, rid: str, data: list, n: int) -> int:
    """Send ``data`` (no config, no true map) in batches of ``n``; returns the samples sent."""
    k = 0
    for part in chunks(data, n):
        assert ing.handle(P + f"{rid}/batch", batch_payload([(m, m.to_json()) for m in part]))
        k += 1
    return k


def assert_identity(acc: dict[str, int]) -> None:
    assert acc.get("pending", 0) == 0 and acc.get("ingest:admin_pending", 0) == 0
    assert acc["handled"] == sum(v for k, v in acc.items() if k != "handled"), acc


def test_batch_model_schema_and_payload():
    c = Control(stamp_ns=5, seq=0, u=[1.0, 0.1])
    o = Observations(stamp_ns=5, seq=0, observations=[])
    g = GroundTruth(stamp_ns=5, seq=0, x=1.0, y=2.0, theta=0.5)
    b = parse(Batch, batch_payload([(c, c.to_json()), (g, g.to_json()), (o, o.to_json())]))
    assert b.control == [c] and b.observations == [o] and b.truth == [g] and len(b) == 3
    schema = Batch.json_schema()
    assert set(schema["properties"]) == {"control", "observations", "truth"}
    assert schema["properties"]["control"]["maxItems"] == MAX_BATCH_MESSAGES
    with pytest.raises(ValueError, match="cannot be in a batch"):
        batch_payload([(TrueMap(stamp_ns=0, landmarks=[]), b"{}")])
    with pytest.raises(ValueError, match="1 to"):
        batch_payload([])
    bad = [
        (b"{}", "schema"),  # no member
        (b"[1]", "malformed_json"),
        (b'{"control": [{"stamp_ns": 1, "seq": 0, "u": [1e300, 0]}]}', "out_of_range"),
        (b'{"control": 5}', "wrong_type"),
        (b'{"speed": []}', "unknown_field"),
        (b'{"truth": [{"stamp_ns": 1, "seq": 0, "x": NaN, "y": 0}]}', "non_finite"),
        (b'{"control": [{"stamp_ns": "1", "seq": 0, "u": [1, 0]}]}', "wrong_type"),
    ]
    for payload, reason in bad:
        with pytest.raises(MessageError) as ei:
            parse(Batch, payload)
        assert ei.value.reason == reason, (payload, ei.value)
    many = {"control": [{"stamp_ns": i, "seq": i, "u": [0, 0]} for i in range(MAX_BATCH_MESSAGES + 1)]}
    with pytest.raises(MessageError):
        parse(Batch, json.dumps(many).encode())


def test_batched_stream_equals_single_messages_and_offline(direct):
    cfg_b, seq = scenario("bat", n_controls=160)
    cfg_s = cfg_b.model_copy(update={"robot_id": "one"})
    ing = direct.ingest
    msgs_b, msgs_s = stream(cfg_b, seq), stream(cfg_s, seq)
    ing.handle(P + "bat/config", msgs_b[0].to_json())
    ing.handle(P + "one/config", msgs_s[0].to_json())
    direct.idle()
    data_b = [m for m in msgs_b[1:] if not isinstance(m, TrueMap)]
    samples = send_batched(ing, "bat", data_b, 7)
    for m in msgs_s[1:]:
        if not isinstance(m, TrueMap):
            ing.handle(P + f"one/{CHANNEL[type(m)]}", m.to_json())
    direct.idle()
    bat, one = direct.manager.get("bat"), direct.manager.get("one")
    assert_same_estimate(bat.estimate(), one.estimate())
    assert_same_estimate(bat.estimate(), offline(cfg_b, seq))
    st = bat.status()
    assert st.received == len(data_b) and st.pending == 0 and not st.rejected and not st.dropped
    assert st.controls_processed == seq.n_controls and st.observations_processed == seq.n_epochs
    assert st.truth_received == sum(isinstance(m, GroundTruth) for m in data_b)
    stats = ing.stats()
    assert stats["routed"] == samples + len(data_b)  # the configs go to the admin thread (not routed)
    acc = direct.accounting()
    assert_identity(acc)
    assert acc["handled"] == 2 + 2 * len(data_b)


def test_a_malformed_batch_is_one_reject_and_changes_nothing(direct):
    cfg, seq = scenario("hb", n_controls=80)
    ing = direct.ingest
    msgs = stream(cfg, seq)
    ing.handle(P + "hb/config", msgs[0].to_json())
    direct.idle()
    data = [m for m in msgs[1:] if not isinstance(m, TrueMap)]
    first, rest = data[:10], data[10:]
    send_batched(ing, "hb", first, 10)
    direct.idle()
    ctl = next(m for m in rest if isinstance(m, Control))
    good = json.loads(ctl.to_json())
    hostile = [
        json.dumps({"control": [good, dict(good, u=[1e400, 0])]}).encode(),  # one bad member: all rejected
        json.dumps({"control": [good], "odometry": []}).encode(),  # unknown field
        b'{"control": [' + ctl.to_json() + b",",  # truncated
        b"\xff\xfe",  # not UTF-8
        b"{}",  # no member
        json.dumps({"control": [dict(good, seq="7")]}).encode(),  # strict int
        b" " * (64 * 1024 + 1),  # beyond max_payload_bytes: the whole sample
    ]
    for payload in hostile:
        ing.handle(P + "hb/batch", payload)
    direct.idle()
    st = direct.manager.get("hb").status()
    assert st.rejected == {"non_finite": 1, "unknown_field": 1, "malformed_json": 2, "schema": 1, "wrong_type": 1,
                           "too_large": 1}, st.rejected
    assert st.controls_processed == sum(isinstance(m, Control) for m in first)  # the good member was not applied
    send_batched(ing, "hb", rest, 25)
    direct.idle()
    s = direct.manager.get("hb")
    assert_same_estimate(s.estimate(), offline(cfg, seq))
    st = s.status()
    assert st.received == len(data) + len(hostile) and st.pending == 0
    assert_identity(direct.accounting())


def test_a_member_beyond_the_limits_is_rejected_alone(direct):
    cfg, seq = scenario("lim", n_controls=40)
    cfg = cfg.model_copy(update={"limits": cfg.limits.model_copy(update={"max_abs_control": 50.0})})
    ing = direct.ingest
    ing.handle(P + "lim/config", cfg.to_json())
    direct.idle()
    c0 = Control(stamp_ns=seq.start_stamp_ns + 10, seq=0, u=[1.0, 0.0])
    c1 = Control(stamp_ns=seq.start_stamp_ns + 20, seq=1, u=[60.0, 0.0])  # beyond max_abs_control
    c2 = Control(stamp_ns=seq.start_stamp_ns + 30, seq=2, u=[1.0, 0.0, 3.0])  # wrong size for the bicycle
    c3 = Control(stamp_ns=seq.start_stamp_ns + 40, seq=3, u=[1.0, 0.0])
    g = GroundTruth(stamp_ns=seq.start_stamp_ns + 40, seq=0, x=0.0, y=0.0)
    ing.handle(P + "lim/batch", batch_payload([(m, m.to_json()) for m in (c0, c1, c2, c3, g)]))
    direct.idle()
    st = direct.manager.get("lim").status()
    assert st.rejected == {"out_of_range": 1, "shape": 1}
    assert st.controls_processed == 2 and st.truth_received == 1 and st.received == 5
    assert_identity(direct.accounting())


def test_first_message_of_a_robot_may_be_a_batch(direct):
    """A robot without a session whose first sample is a batch: validated on the admin thread, then its members."""
    ing = direct.ingest
    c = Control(stamp_ns=1_000_000, seq=0, u=[1.0, 0.0])
    g = GroundTruth(stamp_ns=1_000_000, seq=0, x=0.0, y=0.0)
    ing.handle(P + "new/batch", batch_payload([(c, c.to_json()), (g, g.to_json())]))
    ing.handle(P + "nobody/batch", b'{"control": []}')  # invalid first message: no session
    direct.idle()
    st = direct.manager.get("new").status()
    assert st.received == 2 and st.controls_processed == 1 and st.truth_received == 1
    assert direct.manager.get("nobody") is None and ing.stats()["rejected:schema"] == 1
    assert_identity(direct.accounting())


def test_publish_batched_over_zenoh_records_each_message_and_publishes_pose_batches(tmp_path):
    ep = free_endpoint()
    svc = LiveService(make_config(listen=[ep]), tmp_path, SessionOptions(map_period_s=0.05))
    cfg, seq = scenario("zb", n_controls=240)
    msgs = stream(cfg, seq)
    batches: list[bytes] = []
    latest: list[bytes] = []
    try:
        with open_client_session([ep]) as zs:
            sub = zs.declare_subscriber("sofastslam/slam/zb/poses", lambda s: batches.append(s.payload.to_bytes()))
            sub1 = zs.declare_subscriber("sofastslam/slam/zb/pose", lambda s: latest.append(s.payload.to_bytes()))
            try:
                time.sleep(0.3)  # declarations propagate asynchronously
                res = publish_messages(zs, msgs, rate=0, window=400, wait_timeout=WAIT, config_timeout=WAIT, batch=32)
                n_updates = seq.n_controls + seq.n_epochs
                deadline = time.monotonic() + 10.0
                while time.monotonic() < deadline and not (
                        latest and parse(PoseEstimate, latest[-1]).update_index == n_updates):
                    time.sleep(0.01)
            finally:
                sub.undeclare()
                sub1.undeclare()
        s = svc.manager.get("zb")
        assert res.completed and res.status is not None
        st = res.status
        assert st.received == res.sent_data == len(msgs) - 1 and not st.rejected and not st.dropped
        assert_same_estimate(s.estimate(), offline(cfg, seq))
        rec = s.recording_path
    finally:
        svc.close()
    # every pose of a pass in one sample: consecutive updates; samples in order (DROP congestion control: under
    # load a whole sample may be lost on the way, so not every pass need arrive)
    got = [parse(PoseBatch, b) for b in batches]
    assert got and all(p.robot_id == "zb" for b in got for p in b.poses)
    for b in got:
        i = [p.update_index for p in b.poses]
        assert i == list(range(i[0], i[0] + len(i)))
    idx = [p.update_index for b in got for p in b.poses]
    assert idx == sorted(set(idx)) and 1 <= idx[-1] <= n_updates
    assert parse(PoseEstimate, latest[-1]).update_index == n_updates
    # the recording: each message on its own channel, as with single messages; it replays to the same estimate
    lg = read_log(rec)
    assert len(lg.controls) == seq.n_controls and len(lg.observations) == seq.n_epochs
    assert len(lg.truth) == sum(isinstance(m, GroundTruth) for m in msgs)
    assert [c.seq for c in lg.controls] == list(range(seq.n_controls))
    assert_same_estimate(offline(cfg, sequence_from_log(lg)), offline(cfg, seq))
