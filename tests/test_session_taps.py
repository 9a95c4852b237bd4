"""Session taps (service/session_taps.py): every registered tap sees the config, every processed input with
the pose after it, the maps and the close; a tap that raises is counted and never changes the estimate."""

from __future__ import annotations

import json
from typing import Any

import pytest

from _live import KIND, assert_same_estimate, offline, scenario, stream
from service.manager import SessionManager
from service.messages import PoseEstimate, RunConfig
from service.options import SessionOptions
from service.session_taps import register_tap_factory, taps_for

WAIT = 300.0  # a cold numba compile on a busy machine


class Tap:
    def __init__(self, robot_id: str, fail: bool = False) -> None:
        self.robot_id, self.fail = robot_id, fail
        self.inputs: list[Any] = []
        self.updates: list[tuple[str, int, bytes, bytes]] = []
        self.maps = 0
        self.closed = False

    def write_input(self, msg: Any, raw: bytes | None = None) -> None:
        self.inputs.append(msg)

    def write_estimate(self, stamp_ns: int, data: bytes, x: float, y: float, theta: float, *,
                       foxglove_pose: bool = True) -> None:
        self.updates.append(("estimate", stamp_ns, b"", data))

    def write_update(self, topic: str, stamp_ns: int, raw: bytes, data: bytes, x: float, y: float, theta: float,
                     foxglove_pose: bool = True) -> None:
        if self.fail:
            raise RuntimeError("a broken tap")
        self.updates.append((topic, stamp_ns, raw, data))

    def write_map(self, m: Any, path_poses: Any | None = None, *, data: bytes | None = None) -> None:
        self.maps += 1

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def taps():
    made: dict[str, Tap] = {}

    def factory(robot_id: str, config: Any) -> Tap | None:
        if robot_id == "skip":
            return None
        if robot_id == "boom":
            raise ValueError("a factory that fails")
        made[robot_id] = Tap(robot_id, fail=robot_id.startswith("bad"))
        return made[robot_id]

    unregister = register_tap_factory(factory)
    try:
        yield made
    finally:
        unregister()


def test_a_tap_sees_every_update_in_order_and_the_close(tmp_path, taps):
    cfg, seq = scenario("r1")
    m = SessionManager(None, tmp_path, SessionOptions(map_period_s=0.05))
    try:
        s = m.configure(cfg)
        msgs = stream(cfg, seq)[1:]
        for msg in msgs:
            assert s.submit(KIND[type(msg)], msg)
        assert s.wait_idle(WAIT)
        tap = taps["r1"]
        assert isinstance(tap.inputs[0], RunConfig) and tap.inputs[0].robot_id == "r1"
        processed = [u for u in tap.updates if u[0] != "estimate"]
        assert len(processed) == seq.n_controls + seq.n_epochs
        stamps = [u[1] for u in processed]
        assert stamps == sorted(stamps)
        last = PoseEstimate.model_validate_json(processed[-1][3])
        assert (last.x, last.y, last.theta) == (s.pose().x, s.pose().y, s.pose().theta)
        assert json.loads(processed[0][2])["stamp_ns"] == processed[0][1]
        assert tap.maps >= 1
        assert_same_estimate(s.estimate(), offline(cfg, seq))
    finally:
        m.close()
    assert taps["r1"].closed


def test_a_failing_tap_is_counted_and_changes_nothing(tmp_path, taps):
    cfg, seq = scenario("bad1")
    m = SessionManager(None, tmp_path, SessionOptions(map_period_s=0.05))
    try:
        s = m.configure(cfg)
        for msg in stream(cfg, seq)[1:]:
            assert s.submit(KIND[type(msg)], msg)
        assert s.wait_idle(WAIT)
        assert_same_estimate(s.estimate(), offline(cfg, seq))
        assert s.status().internal_errors == seq.n_controls + seq.n_epochs
        assert s.status().state != "closed"
    finally:
        m.close()


def test_factories_that_skip_or_fail_give_no_tap(taps):
    cfg, _ = scenario("skip")
    assert taps_for("skip", cfg) == ()
    assert taps_for("boom", cfg) == ()
    assert len(taps_for("r9", cfg)) == 1
