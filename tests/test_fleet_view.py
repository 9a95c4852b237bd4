"""FleetView's bookkeeping from liveliness samples alone (docs/fleet.md, "Ownership"): a fake Zenoh
session delivers the samples in the orders the router may deliver them."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import pytest
import zenoh

from service.fleet_keys import robot_token
from service.fleet_view import FleetView


class _Liveliness:
    def __init__(self) -> None:
        self.callback: Any = None

    def declare_subscriber(self, key: str, callback: Any, history: bool) -> Any:
        self.callback = callback
        return SimpleNamespace(undeclare=lambda: None)

    def get(self, key: str, timeout: float) -> list[Any]:
        return []


class _Session:
    def __init__(self) -> None:
        self.lv = _Liveliness()

    def liveliness(self) -> _Liveliness:
        return self.lv

    def token(self, key: str, alive: bool) -> None:
        kind = zenoh.SampleKind.PUT if alive else zenoh.SampleKind.DELETE
        self.lv.callback(SimpleNamespace(key_expr=key, kind=kind))


@pytest.mark.parametrize("first,second", [("a", "s"), ("s", "a")])
def test_the_last_owner_of_an_orphan_is_the_claim_s_winner(first: str, second: str) -> None:
    """Two instances claim r-1 at once, the larger name withdraws, then the winner dies: the orphan's last owner is the winner."""
    zs = _Session()
    with FleetView(zs) as view:
        zs.token(robot_token(first, "r-1"), True)
        zs.token(robot_token(second, "r-1"), True)
        zs.token(robot_token("s", "r-1"), False)  # the tie-break: the smaller name keeps it
        assert view.owner("r-1") == "a" and not view.is_orphaned("r-1")
        zs.token(robot_token("a", "r-1"), False)  # SIGKILL of a
        assert view.is_orphaned("r-1")
        assert view.orphaned()["r-1"][0] == "a"
