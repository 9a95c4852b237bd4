"""Foxglove live (service/foxglove_live.py, service/foxglove_live_sink.py): a real WebSocket client
(the ``websockets`` library, Foxglove WebSocket protocol: tests/_foxglove_client.py) connects to the
foxglove-sdk server, reads what it advertises and decodes what it sends (docs/foxglove-live.md).
``serve --foxglove`` itself: tests/test_foxglove_serve.py."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk not installed: pip install -e '.[dev]'")
pytest.importorskip("websockets", reason="websockets not installed: pip install -e '.[dev]'")
import jsonschema  # noqa: E402
import websockets  # noqa: E402
from _foxglove_client import WAIT_S, FoxgloveClient, theta  # noqa: E402
from _foxglove_client import connect as _connect  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from service import foxglove as fx  # noqa: E402
from service.foxglove_live import CHANNEL_SUFFIXES, FoxgloveLive, robot_topic  # noqa: E402
from service.messages import (  # noqa: E402
    Bicycle, Control, GroundTruth, LandmarkEstimate, MapEstimate, PoseEstimate, RunConfig, SensorModel, TrueLandmark,
    TrueMap,
)
from service.recorder_writer import _map_views  # noqa: E402


def connect(live: FoxgloveLive) -> Any:
    return _connect(live.url)


async def wait_subscribers(live: FoxgloveLive, topic: str, n: int) -> None:
    robot = topic.split("/")[1]
    loop = asyncio.get_running_loop()
    end = loop.time() + WAIT_S
    while live.stats().get(robot, {}).get("topics", {}).get(topic, {}).get("subscribers") != n:
        assert loop.time() < end, f"the server never counted {n} subscriber(s) of {topic}"
        await asyncio.sleep(0.01)


@pytest.fixture
def live():
    with FoxgloveLive("127.0.0.1", 0) as lv:
        yield lv


def _config(robot: str = "r1") -> RunConfig:
    return RunConfig(robot_id=robot, motion_model=Bicycle(wheelbase_m=4.0), control_noise=[0.3, 0.03],
                     sensor=SensorModel(sigma_range_m=0.5, sigma_bearing_rad=0.02, max_range_m=30.0, fov_rad=3.0),
                     observations_have_ids=True, start_stamp_ns=10**9, initial_pose=(0.0, 0.0, 0.0),
                     estimator="sofastslam", particles=10, seed=1)


def _map(stamp: int, n: int = 3, robot: str = "r1") -> MapEstimate:
    rng = np.random.default_rng(5)
    lms = []
    for i in range(n):
        a = rng.normal(size=(2, 2))
        cov = (a @ a.T + 0.1 * np.eye(2)).reshape(4)
        lms.append(LandmarkEstimate(id=10 + i, x=float(rng.uniform(-50, 50)), y=float(rng.uniform(-50, 50)),
                                    covariance=[float(v) for v in cov]))
    return MapEstimate(robot_id=robot, stamp_ns=stamp, update_index=7, x=1.0, y=2.0, theta=0.3,
                       covariance=[0.1, 0, 0, 0, 0.1, 0, 0, 0, 0.01], n_eff=5.0, particles=10, landmarks=lms)


def test_subprotocol_and_channels_match_a_recording(live: FoxgloveLive, tmp_path: Path) -> None:
    """Every advertised channel of a robot has the recording's topic (prefixed by the robot), schema
    name, schema bytes and encoding, read from a real recording made by service.recorder."""
    from service.recorder import Recorder

    path = tmp_path / "r1.mcap"
    with Recorder(path) as rec:
        rec.write_input(_config())
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    recorded = {ch.topic: (summary.schemas[ch.schema_id], ch.message_encoding) for ch in summary.channels.values()}
    assert set(recorded) == set(CHANNEL_SUFFIXES)

    sinks = [live.robot("r1"), live.robot("r2")]

    async def run() -> FoxgloveClient:
        async with connect(live) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            c = FoxgloveClient(ws)
            want = {robot_topic(r, s) for r in ("r1", "r2") for s in CHANNEL_SUFFIXES}
            await c.until(lambda: want <= set(c.channels), "every channel advertised")
            return c

    c = asyncio.run(run())
    assert c.server_info is not None and c.server_info["capabilities"] == []  # read-only: no publish, no services
    assert set(c.channels) == {robot_topic(r, s) for r in ("r1", "r2") for s in CHANNEL_SUFFIXES}
    for robot in ("r1", "r2"):
        for suffix, (schema, encoding) in recorded.items():
            ch = c.channels[robot_topic(robot, suffix)]
            assert ch["encoding"] == encoding == "json"
            assert ch["schemaName"] == schema.name
            assert ch["schemaEncoding"] == schema.encoding == "jsonschema"
            assert ch["schema"].encode() == schema.data
    assert sorted(live.topics()) == sorted(c.channels)
    for s in sinks:
        s.close()


def test_pose_subscription_decodes_valid_pose_in_frame(live: FoxgloveLive) -> None:
    """Subscribed to /r1/slam/pose: exactly the fed poses with foxglove_pose set, as valid
    foxglove.PoseInFrame messages with the fed stamp, position and heading; the same bytes the
    recording holds; nothing of the other robot."""
    sink, other = live.robot("r1"), live.robot("r2")
    validator = jsonschema.Draft202012Validator(fx.schema("foxglove.PoseInFrame"))
    rng = np.random.default_rng(11)
    fed = []
    for i in range(200):
        stamp = 10**9 + i * 25_000_000 + int(rng.integers(0, 1000))
        x, y = (float(v) for v in rng.uniform(-100, 100, size=2))
        th = float(rng.uniform(-math.pi, math.pi))
        fed.append((stamp, x, y, th, bool(i % 3)))  # every third without its Foxglove pose
    topic = robot_topic("r1", "/slam/pose")

    async def run() -> FoxgloveClient:
        async with connect(live) as ws:
            c = FoxgloveClient(ws)
            await c.subscribe(topic)
            await wait_subscribers(live, topic, 1)
            for stamp, x, y, th, fox in fed:
                data = b'{"robot_id":"r1"}'
                if stamp % 2:
                    sink.write_update("/control", stamp, b'{"c":1}', data, x, y, th, fox)
                else:
                    sink.write_estimate(stamp, data, x, y, th, foxglove_pose=fox)
                other.write_estimate(stamp, data, -x, -y, th)
            n = sum(f[4] for f in fed)
            await c.until(lambda: len(c.of(topic)) >= n, f"{n} poses")
            await c.drain(0.3)
            return c

    c = asyncio.run(run())
    got = c.of(topic)
    want = [f for f in fed if f[4]]
    assert len(got) == len(want), (len(got), len(want), got[:2])
    assert {m[0] for m in c.messages} == {topic}
    for (log_time, payload), (stamp, x, y, th, _fox) in zip(got, want):
        msg = json.loads(payload)
        validator.validate(msg)
        assert log_time == stamp
        assert msg["timestamp"] == {"sec": stamp // 10**9, "nsec": stamp % 10**9}
        assert msg["frame_id"] == "map"
        assert msg["pose"]["position"] == {"x": x, "y": y, "z": 0.0}
        assert math.isclose(math.remainder(theta(msg["pose"]["orientation"]) - th, 2 * math.pi), 0.0, abs_tol=1e-12)
        assert payload == fx.pose_in_frame_json(stamp, x, y, th)  # what the recorder's writer writes
    st = live.stats()
    assert st["r1"]["topics"][topic] == {"subscribers": 0, "sent": len(want)}  # the client disconnected
    assert st["r2"]["topics"][robot_topic("r2", "/slam/pose")]["sent"] == 0


def test_nothing_is_encoded_without_a_subscriber(live: FoxgloveLive, monkeypatch: pytest.MonkeyPatch) -> None:
    """With no client, or a client on another topic, the encoders are never called and nothing is sent."""
    calls: dict[str, int] = {"pose": 0, "scene": 0, "path": 0}

    def counting(name: str, fn: Any) -> Any:
        def wrapped(*a: Any, **k: Any) -> Any:
            calls[name] += 1
            return fn(*a, **k)
        return wrapped

    monkeypatch.setattr(fx, "pose_in_frame_json", counting("pose", fx.pose_in_frame_json))
    monkeypatch.setattr(fx, "scene_update", counting("scene", fx.scene_update))
    monkeypatch.setattr(fx, "poses_in_frame", counting("path", fx.poses_in_frame))
    sink = live.robot("r1")
    path = np.zeros((5, 3))

    def feed(k: int) -> None:
        for i in range(k):
            sink.write_update("/observations", 10**9 + i, b"{}", b"{}", 1.0, 2.0, 0.5, True)
        sink.write_map(_map(10**9 + k), path)

    feed(100)
    assert calls == {"pose": 0, "scene": 0, "path": 0}
    assert all(t["sent"] == 0 for t in live.stats()["r1"]["topics"].values())
    assert not sink.subscribed
    est = robot_topic("r1", "/slam/estimate")

    async def run() -> None:
        async with connect(live) as ws:
            c = FoxgloveClient(ws)
            await c.subscribe(est)
            await wait_subscribers(live, est, 1)
            await c.until(lambda: len(c.of(est)) == 1, "the latched estimate")
            feed(50)
            await c.until(lambda: len(c.of(est)) == 51, "50 estimates")

    asyncio.run(run())
    assert calls == {"pose": 0, "scene": 0, "path": 0}  # only the estimate was wanted: passed through as is
    sent = {t: v["sent"] for t, v in live.stats()["r1"]["topics"].items()}
    assert sent.pop(est) == 51 and set(sent.values()) == {0}


def test_new_subscriber_gets_the_newest_state_in_recording_bytes(live: FoxgloveLive) -> None:
    """Subscribing after the data was fed: config, true map, map, landmarks, path and pose arrive at
    once (latched), each valid against its schema and byte-equal to what the recording writes."""
    sink = live.robot("r1")
    cfg = _config()
    sink.write_input(cfg)
    tm = TrueMap(stamp_ns=10**9, landmarks=[TrueLandmark(id=1, x=3.0, y=4.0)])
    sink.write_input(tm, tm.to_json())
    sink.write_input(Control(stamp_ns=2 * 10**9, seq=0, u=[1.0, 0.0]), b"{}")  # inputs are not latched
    sink.write_input(GroundTruth(stamp_ns=2 * 10**9, seq=0, x=0.0, y=0.0, theta=0.0), None)
    m = _map(3 * 10**9, n=4)
    path = np.column_stack([np.linspace(0, 9, 10), np.linspace(0, 4, 10), np.linspace(0, 1, 10)])
    sink.write_map(_map(2 * 10**9, n=2), path[:3])
    sink.write_map(m, path)
    est = PoseEstimate(robot_id="r1", stamp_ns=3 * 10**9 + 5, update_index=3, trigger="observations",
                       x=1.5, y=-2.5, theta=0.25).to_json()
    sink.write_estimate(3 * 10**9 + 5, est, 1.5, -2.5, 0.25)
    want = {
        "/config": cfg.to_json(),
        "/truth/map": tm.to_json(),
        "/slam/map": m.to_json(),
        **dict(_map_views(int(m.stamp_ns), m.to_json(), path.tobytes())),  # the writer's landmarks and path
        "/slam/estimate": est,
        "/slam/pose": fx.pose_in_frame_json(3 * 10**9 + 5, 1.5, -2.5, 0.25),
    }
    topics = [robot_topic("r1", s) for s in [*want, "/control", "/truth"]]

    async def run() -> FoxgloveClient:
        async with connect(live) as ws:
            c = FoxgloveClient(ws)
            await c.subscribe(*topics)
            await c.until(lambda: all(c.of(robot_topic("r1", s)) for s in want), "every latched message")
            await c.drain(0.5)
            return c

    c = asyncio.run(run())
    for suffix, payload in want.items():
        got = c.of(robot_topic("r1", suffix))
        assert [p for _t, p in got] == [payload], suffix
        jsonschema.Draft202012Validator(json.loads(CHANNEL_SUFFIXES[suffix][1])).validate(json.loads(payload))
    assert {s: CHANNEL_SUFFIXES[s][0] for s in ("/slam/landmarks", "/slam/path", "/slam/pose")} == {
        "/slam/landmarks": "foxglove.SceneUpdate", "/slam/path": "foxglove.PosesInFrame",
        "/slam/pose": "foxglove.PoseInFrame"}
    assert not c.of(robot_topic("r1", "/control")) and not c.of(robot_topic("r1", "/truth"))
    scene = json.loads(want["/slam/landmarks"])
    assert len(scene["entities"][0]["spheres"]) == 4 and len(scene["entities"][0]["lines"]) == 4


def test_latched_resend_only_without_a_newer_message(live: FoxgloveLive) -> None:
    """The latch sends the newest state only if nothing went out on the channel since the client
    subscribed (it got that message then): never a duplicate, never an older message after a newer one."""
    sink = live.robot("r1")
    pose = robot_topic("r1", "/slam/pose")
    feed = sink._f  # the robot's shared state: its resend is what the latch thread runs
    sink.write_estimate(5, b"{}", 1.0, 2.0, 0.5)

    async def run() -> FoxgloveClient:
        async with connect(live) as ws:
            c = FoxgloveClient(ws)
            await c.subscribe(pose)
            await c.until(lambda: len(c.of(pose)) == 1, "the latched pose")
            sent = feed.t["/slam/pose"].sent
            assert sent == 1
            sink.write_estimate(6, b"{}", 1.5, 2.5, 0.5)  # a newer message to every subscriber
            feed.resend("/slam/pose", sent)  # a latch queued before it: skipped
            sink.write_estimate(7, b"{}", 1.7, 2.7, 0.5, foxglove_pose=False)  # newest state, no pose sent
            feed.resend("/slam/pose", feed.t["/slam/pose"].sent)  # nothing newer went out: sent
            await c.until(lambda: len(c.of(pose)) == 3, "two more poses")
            await c.drain(0.3)
            return c

    c = asyncio.run(run())
    assert [t for t, _p in c.of(pose)] == [5, 6, 7]


def test_map_json_given_is_sent_as_is(live: FoxgloveLive) -> None:
    """``write_map(..., data=)`` (the session encodes a map once for Zenoh and the recording) sends
    those bytes on /slam/map without encoding again; no path, no /slam/path message."""
    sink = live.robot("r1")
    topics = [robot_topic("r1", s) for s in ("/slam/map", "/slam/path")]

    async def run() -> FoxgloveClient:
        async with connect(live) as ws:
            c = FoxgloveClient(ws)
            await c.subscribe(*topics)
            for t in topics:
                await wait_subscribers(live, t, 1)
            sink.write_map(_map(9), None, data=b'{"given":1}')
            await c.until(lambda: len(c.of(topics[0])) == 1, "the map")
            await c.drain(0.3)
            return c

    c = asyncio.run(run())
    assert c.of(topics[0]) == [(9, b'{"given":1}')] and c.of(topics[1]) == []


def test_channels_follow_the_sinks(live: FoxgloveLive) -> None:
    """A robot's channels stay while one of its sinks is open (a restarted session overlaps the old
    one) and are unadvertised to connected clients when the last closes; writes after close are ignored."""
    a, b = live.robot("r1"), live.robot("r1")
    r2 = live.robot("r2")
    r1_topics = {robot_topic("r1", s) for s in CHANNEL_SUFFIXES}

    async def run() -> FoxgloveClient:
        async with connect(live) as ws:
            c = FoxgloveClient(ws)
            await c.until(lambda: r1_topics <= set(c.channels), "r1 advertised")
            ids = {c.channels[t]["id"] for t in r1_topics}
            a.close()
            a.close()  # idempotent
            assert r1_topics <= set(live.topics())
            b.close()
            await c.until(lambda: ids <= set(c.unadvertised), "r1 unadvertised")
            a.write_update("/control", 1, b"{}", b"{}", 0.0, 0.0, 0.0, True)  # ignored
            c2 = live.robot("r1")  # a later session of the same robot: advertised again
            await c.until(lambda: r1_topics <= set(c.channels), "r1 advertised again")
            c2.close()
            return c

    c = asyncio.run(run())
    assert set(live.topics()) == {robot_topic("r2", s) for s in CHANNEL_SUFFIXES}
    assert {t for t in c.channels if t.startswith("/r2/")} == set(live.topics())
    r2.close()
    assert live.topics() == []


def test_closing_while_subscribed(live: FoxgloveLive) -> None:
    """The last sink of a robot, and then the server, close while a client is subscribed (the SDK calls
    on_unsubscribe in the closing thread): both return, and the client sees the channels go."""
    import threading

    a, b = live.robot("r1"), live.robot("r2")
    topics = [robot_topic("r1", "/slam/pose"), robot_topic("r2", "/slam/pose")]

    def closes(fn: Any) -> None:
        t = threading.Thread(target=fn, daemon=True)
        t.start()
        t.join(WAIT_S)
        assert not t.is_alive(), f"{fn} did not return (deadlock)"

    async def run() -> FoxgloveClient:
        async with connect(live) as ws:
            c = FoxgloveClient(ws)
            await c.subscribe(*topics)
            for t in topics:
                await wait_subscribers(live, t, 1)
            id_a, id_b = (c.channels[t]["id"] for t in topics)
            closes(a.close)
            await c.until(lambda: id_a in c.unadvertised, "r1's channel unadvertised")
            closes(live.close)
            # the server going away ends the connection; the SDK may or may not unadvertise first
            try:
                await c.until(lambda: id_b in c.unadvertised, "r2's channel unadvertised")
            except websockets.exceptions.ConnectionClosed:
                pass
            return c

    asyncio.run(run())
    assert live.closed and live.topics() == [] and not b.subscribed


def test_failures_are_counted_never_raised(live: FoxgloveLive) -> None:
    """A bad call from a session (unknown topic, non-finite pose) neither raises nor sends anything bad."""
    sink = live.robot("r1")
    pose = robot_topic("r1", "/slam/pose")

    async def run() -> FoxgloveClient:
        async with connect(live) as ws:
            c = FoxgloveClient(ws)
            sink.write_estimate(1, b"{}", 0.0, 0.0, 0.0)
            await c.subscribe(pose)
            await c.until(lambda: len(c.of(pose)) == 1, "the latched pose")
            sink.write_update("/nope", 1, b"{}", b"{}", 0.0, 0.0, 0.0, True)
            sink.write_estimate(2, b"{}", float("nan"), 0.0, 0.0)
            sink.write_estimate(3, b"{}", 1.0, 0.0, 0.0)
            await c.until(lambda: len(c.of(pose)) == 2, "the finite pose")
            await c.drain(0.3)
            return c

    c = asyncio.run(run())
    assert [t for t, _p in c.of(pose)] == [1, 3]
    assert live.stats()["r1"]["errors"] == 1
