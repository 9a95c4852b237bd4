"""A state query that reaches a session while it is still being built gets a reply, not an error.

Zenoh may call the ``.../state`` queryable's handler as soon as it is declared, before
``RobotSession.__init__`` returns (a client polling a robot's status while its config is applied:
``bench-service`` does). The fake Zenoh session below calls the handler from inside
``declare_queryable``, the earliest moment a real one could, and asserts that the status query was
answered with the robot's status.
"""

from __future__ import annotations

import json
from types import SimpleNamespace
from typing import Any

from _live import scenario
from service.options import SessionOptions
from service.session import RobotSession


class _Query:
    def __init__(self, parameters: str) -> None:
        self.parameters = parameters
        self.key_expr = "sofastslam/slam/early/state"
        self.replies: list[bytes] = []
        self.errors: list[str] = []

    def reply(self, key: str, payload: bytes) -> None:
        self.replies.append(payload)

    def reply_err(self, text: str) -> None:
        self.errors.append(text)


class _Publisher:
    matching_status = SimpleNamespace(matching=False)

    def declare_matching_listener(self, fn: Any) -> Any:
        return SimpleNamespace(undeclare=lambda: None)

    def put(self, payload: bytes) -> None:
        pass

    def undeclare(self) -> None:
        pass


class _EarlyQueryZenoh:
    """Declares publishers, and a queryable whose handler it calls at once with a status query."""

    def __init__(self) -> None:
        self.queries: list[_Query] = []

    def declare_publisher(self, key: str, **kw: Any) -> _Publisher:
        return _Publisher()

    def declare_queryable(self, key: str, handler: Any) -> Any:
        q = _Query("fields=status")
        self.queries.append(q)
        handler(q)
        return SimpleNamespace(undeclare=lambda: None)


def test_a_status_query_during_construction_is_answered() -> None:
    cfg, _seq = scenario("early", n_controls=20, particles=5)
    zs = _EarlyQueryZenoh()
    s = RobotSession(cfg, options=SessionOptions(), zenoh_session=zs)
    try:
        assert len(zs.queries) == 1
        q = zs.queries[0]
        assert q.errors == []
        assert len(q.replies) == 1
        status = json.loads(q.replies[0])
        assert status["robot_id"] == cfg.robot_id
        assert status["controls_processed"] == 0
    finally:
        s.close()
