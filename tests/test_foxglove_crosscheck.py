"""The live cross-check's channels on Foxglove live (docs/foxglove-live.md "Channels"): the causal
reference's ``/<robot>/reference/estimate`` and ``/reference/pose`` and the reports on
``/<robot>/crosscheck`` carry byte for byte what a recording holds on the same topics, a late
subscriber gets the newest at once, and outputs of a robot without live channels are dropped."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk not installed: pip install -e '.[dev]'")
pytest.importorskip("websockets", reason="websockets not installed: pip install -e '.[dev]'")
from _foxglove_client import WAIT_S, FoxgloveClient  # noqa: E402
from _foxglove_client import connect as _connect  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from service import foxglove_live  # noqa: E402
from service.foxglove_live import FoxgloveLive, robot_topic  # noqa: E402
from service.messages_crosscheck import CrosscheckFigures, CrosscheckReport, ReferencePose  # noqa: E402

TOPICS = ("/reference/estimate", "/reference/pose", "/crosscheck")


def _reference(stamp: int, x: float) -> tuple[int, bytes, float, float, float]:
    ref = ReferencePose(robot_id="r1", stamp_ns=stamp, x=x, y=-2.0, theta=0.4, keyframes=3, controls=40, epochs=3)
    return stamp, ref.to_json(), ref.x, ref.y, ref.theta


def _report(stamp: int) -> tuple[int, bytes]:
    rep = CrosscheckReport(robot_id="r1", check_index=0, window_start_stamp_ns=0, stamp_ns=stamp, controls=40, epochs=3,
                           verdict="consistent", filter_vs_smoother=CrosscheckFigures(position_rmse_m=0.2, poses=40),
                           filter_vs_reference=CrosscheckFigures(position_rmse_m=0.3, poses=3), duration_s=0.1)
    return stamp, rep.to_json()


def _recorded(tmp: Path, refs: list[tuple[int, bytes, float, float, float]], reports: list[tuple[int, bytes]]) -> dict[str, list[tuple[int, bytes]]]:
    from service.recorder import Recorder

    from test_foxglove_live import _config

    path = tmp / "r1.mcap"
    with Recorder(path) as rec:
        rec.write_input(_config())
        for r in refs:
            rec.write_reference(*r)
        for c in reports:
            rec.write_crosscheck(*c)
    out: dict[str, list[tuple[int, bytes]]] = {t: [] for t in TOPICS}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=list(TOPICS)):
            out[channel.topic].append((message.log_time, message.data))
    return out


async def _wait_subscribers(live: FoxgloveLive, topics: list[str]) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + WAIT_S
    while any(live.stats()["r1"]["topics"][t]["subscribers"] != 1 for t in topics):
        assert loop.time() < end, "the server never counted the subscriptions"
        await asyncio.sleep(0.01)


def test_reference_and_reports_are_the_recordings_bytes(tmp_path: Path) -> None:
    refs = [_reference(10**9 + i * 10**8, float(i)) for i in range(5)]
    reports = [_report(2 * 10**9)]
    recorded = _recorded(tmp_path, refs, reports)
    assert [len(recorded[t]) for t in TOPICS] == [5, 5, 1]
    with FoxgloveLive("127.0.0.1", 0, install=True) as live:
        foxglove_live.write_reference("r1", *refs[0])  # no live channels for r1 yet: dropped, no error
        sink = live.robot("r1")
        topics = [robot_topic("r1", t) for t in TOPICS]

        async def run() -> tuple[FoxgloveClient, FoxgloveClient]:
            async with _connect(live.url) as ws:
                c = FoxgloveClient(ws)
                await c.subscribe(*topics)
                await _wait_subscribers(live, topics)
                for r in refs:
                    foxglove_live.write_reference("r1", *r)
                for rep in reports:
                    foxglove_live.write_crosscheck("r1", *rep)
                await c.until(lambda: [len(c.of(t)) for t in topics] == [5, 5, 1], "every output")
                await c.drain(0.3)
            async with _connect(live.url) as ws:  # a late subscriber gets the newest of each at once
                late = FoxgloveClient(ws)
                await late.subscribe(*topics)
                await late.until(lambda: all(late.of(t) for t in topics), "the latched outputs")
                await late.drain(0.3)
            return c, late

        c, late = asyncio.run(run())
        for t, topic in zip(TOPICS, topics):
            assert c.of(topic) == recorded[t], t
            assert late.of(topic) == recorded[t][-1:], t
            assert c.channels[topic]["schemaName"] == {"/reference/estimate": "sofastslam.ReferencePose",
                                                       "/reference/pose": "foxglove.PoseInFrame",
                                                       "/crosscheck": "sofastslam.CrosscheckReport"}[t]
        assert live.stats()["r1"]["errors"] == 0
        sink.close()
        foxglove_live.write_crosscheck("r1", *reports[0])  # after the robot's last sink: dropped
    foxglove_live.write_crosscheck("r1", *reports[0])  # no server installed: nothing


def test_a_failing_output_is_counted_never_raised() -> None:
    with FoxgloveLive("127.0.0.1", 0) as live:
        sink = live.robot("r1")
        live.feed_output("r1", "reference", 1, b"{}", 1.0)  # a pose without y and theta
        live.feed_output("r1", "nonsense", 1, b"{}")
        assert live.stats()["r1"]["errors"] == 2
        sink.write_reference(1, b"{}", float("nan"), 0.0, 0.0)  # kept for a subscriber, never sent as a pose
        sink.write_crosscheck(2, b"{}")
        assert live.stats()["r1"]["errors"] == 2
        sink.close()
        sink.write_crosscheck(3, b"{}")  # after close: ignored
