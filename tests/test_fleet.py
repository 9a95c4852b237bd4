"""A fleet of service instances behind a Zenoh router, in one process (docs/fleet.md).

A router session and three apps (``create_app`` with the fleet extra of ``serve``'s flags), every
Zenoh session a client of the router: ``a`` takes ``fa-*``, ``b`` takes ``fb-*``, ``c`` is a standby
for ``fa-*``. Two robots stream; each instance's REST answers both robots with the owner's pose,
map and status; the standby stays passive (counted); when ``a`` leaves, ``fa-1`` is reported
orphaned and ``c`` takes it over at its next config. tests/test_fleet_procs.py does the same with
processes and SIGKILL. The key-expression filter and the claim's tie-break are checked directly.
"""

from __future__ import annotations

import argparse
import contextlib
import threading

import pytest
import zenoh
from fastapi.testclient import TestClient

from _fleet import COLD, counts, robot_messages
from clients.publish import publish_messages
from clients.serve_fleet import add_fleet_arguments, fleet_extras_from_args, fleet_service_config
from service.api import create_app
from service.fleet_keys import RobotFilter, robots_keyexpr
from service.options import SessionOptions
from service.zenoh_config import free_endpoint, make_config
from service_helpers import api_config, wait_for

CLIENT = ('mode:"client"',)


def _app(tmp_path, name: str, robots: str, router: str, settle: float = 0.5):
    parser = argparse.ArgumentParser()
    parser.add_argument("--zenoh-listen", default=None)
    add_fleet_arguments(parser)
    args = parser.parse_args(["--robots", robots, "--instance", name, "--fleet-settle", str(settle)])
    config = api_config(tmp_path / name, zenoh_connect=(router,), session_options=SessionOptions(map_period_s=0.05))
    config = fleet_service_config(args, config)
    assert config.zenoh_overrides[0] == 'mode:"client"' and config.zenoh_listen == ()
    return create_app(config, extras=fleet_extras_from_args(args))


@pytest.fixture
def fleet(tmp_path):
    ep = free_endpoint()
    with contextlib.ExitStack() as stack:
        router = zenoh.open(make_config(mode="router", listen=[ep]))
        stack.callback(router.close)
        robots = zenoh.open(make_config(connect=[ep], overrides=CLIENT))
        stack.callback(robots.close)
        a = stack.enter_context(TestClient(_app(tmp_path, "a", "fa-*", ep)))
        b = stack.enter_context(TestClient(_app(tmp_path, "b", "fb-*", ep)))
        yield tmp_path, ep, robots, a, b, stack


def _publish(zs, msgs, rid):
    return publish_messages(zs, msgs, robot_id=rid, rate=0, wait_timeout=COLD, config_timeout=COLD)


def test_robots_filter_is_one_key_expression_chunk():
    assert robots_keyexpr("fleet-a-*") == "fleet-a-$*" == robots_keyexpr("fleet-a-$*")
    assert robots_keyexpr("*") == "*"
    f = RobotFilter("fleet-a-*")
    assert f.matches("fleet-a-1") and f.matches("fleet-a-") and not f.matches("fleet-b-1") and not f.matches("xfleet-a-1")
    assert f.subscription == "sofastslam/robots/fleet-a-$*/**"
    assert RobotFilter("r1").matches("r1") and not RobotFilter("r1").matches("r10")
    for bad in ("a/b", "**", "a b", "", "fleet-**"):
        with pytest.raises(ValueError, match="--robots"):
            robots_keyexpr(bad)


def test_two_instances_answer_for_the_whole_fleet_and_a_standby_takes_over(fleet):
    tmp_path, ep, zs, a, b, stack = fleet
    fa, fb = robot_messages("fa-1", 1), robot_messages("fb-1", 2)
    threads = [threading.Thread(target=_publish, args=(zs, m, m[0].robot_id)) for m in (fa, fb)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ca, oa = counts(fa)
    for client, rid, (nc, no) in ((a, "fa-1", (ca, oa)), (b, "fb-1", counts(fb))):
        st = wait_for(lambda: (lambda r: r.json() if r.status_code == 200 and r.json()["controls_processed"] == nc
                               and r.json()["observations_processed"] == no and r.json()["pending"] == 0 else None)(
            client.get(f"/v1/robots/{rid}/status")), COLD, f"{rid} processed")
        assert st["dropped"] == {} and st["rejected"] == {}

    # each instance answers for both robots, with the owner's estimate
    for rid, owner, other in (("fa-1", a, b), ("fb-1", b, a)):
        own = owner.get(f"/v1/robots/{rid}/pose")
        far = other.get(f"/v1/robots/{rid}/pose")
        assert own.status_code == far.status_code == 200
        assert far.json() == own.json()
        assert far.headers["x-sofastslam-owner"] == ("a" if rid == "fa-1" else "b")
        assert "x-sofastslam-owner" not in own.headers
        # the last map goes out at the next map period after the final update: wait for it to reach both answers
        wait_for(lambda: other.get(f"/v1/robots/{rid}/map").json()["landmarks"]
                 == owner.get(f"/v1/robots/{rid}/map").json()["landmarks"] or None, COLD, f"{rid}: the same map from both")
        assert other.get(f"/v1/robots/{rid}/trajectory").json() == owner.get(f"/v1/robots/{rid}/trajectory").json()
        s_far, s_own = other.get(f"/v1/robots/{rid}/status").json(), owner.get(f"/v1/robots/{rid}/status").json()
        assert s_far["controls_processed"] == s_own["controls_processed"] and s_far["config_digest"] == s_own["config_digest"]
    for client, me in ((a, "a"), (b, "b")):
        listing = client.get("/v1/robots").json()
        assert listing["instance"] == me and listing["orphaned"] == []
        assert {r["id"]: (r["owner"], r["local"]) for r in listing["robots"]} == {
            "fa-1": ("a", me == "a"), "fb-1": ("b", me == "b")}
        assert listing["instances"] == {"a": ["fa-$*"], "b": ["fb-$*"]}
    # the subscription is narrowed: b never saw fa-1's messages
    assert b.get("/v1/ingest").json()["accounting"]["handled"] == len(fb)
    # another decoder's message (the ROS 2 bridge hands them to ingest.handle) of a robot outside the filter
    assert b.app.state.services.live.ingest.handle("sofastslam/robots/fa-9/control", fb[1].to_json()) is False
    assert b.get("/v1/ingest").json()["rejected"] == {"fleet_not_owned": 1}
    assert b.app.state.services.live.manager.robot_ids() == ["fb-1"]
    assert b.get("/v1/robots/nope/pose").status_code == 404

    # a standby for fa-*: passive while a owns fa-1 (its configs and data refused, counted)
    c = stack.enter_context(TestClient(_app(tmp_path, "c", "fa-*", ep)))
    more = robot_messages("fa-1", 1, steps=300)
    _publish(zs, more, "fa-1")  # a restarts fa-1 with the config; c counts every message as owned elsewhere
    ing = wait_for(lambda: (lambda j: j if j["rejected"].get("fleet_owned_elsewhere") == len(more) - 1 else None)(
        c.get("/v1/ingest").json()), 30.0, "c saw the stream")
    assert set(ing["config_rejected"]) == {"fleet_owned_elsewhere"}  # the config (resent until a showed it)
    assert ing["received"] == ing["config_rejected"]["fleet_owned_elsewhere"] + len(more) - 1
    assert set(ing["rejected"]) == {"fleet_owned_elsewhere"} and c.app.state.services.live.manager.robot_ids() == []
    acc = ing["accounting"]  # every refused message is accounted for (docs/limits.md, "Accounting")
    assert acc["handled"] == ing["received"] == sum(v for k, v in acc.items() if k != "handled")
    assert c.get("/v1/robots/fa-1/pose").headers["x-sofastslam-owner"] == "a"

    # a leaves: fa-1 is orphaned, c takes it over at its next config
    a.__exit__(None, None, None)
    listing = wait_for(lambda: (lambda j: j if [o["id"] for o in j["orphaned"]] == ["fa-1"] else None)(
        b.get("/v1/robots").json()), 5.0, "fa-1 reported orphaned")
    assert listing["orphaned"][0]["last_owner"] == "a" and "a" not in listing["instances"]
    assert b.get("/v1/robots/fa-1/pose").status_code == 404 and "orphaned" in b.get("/v1/robots/fa-1/pose").json()["detail"]
    _publish(zs, fa, "fa-1")
    st = c.get("/v1/robots/fa-1/status").json()
    assert (st["controls_processed"], st["observations_processed"]) == (ca, oa)
    listing = b.get("/v1/robots").json()
    assert listing["orphaned"] == [] and {r["id"]: r["owner"] for r in listing["robots"]} == {"fa-1": "c", "fb-1": "b"}
    assert b.get("/v1/robots/fa-1/pose").json() == c.get("/v1/robots/fa-1/pose").json()


def test_two_instances_claiming_one_robot_at_once_leave_one_owner(tmp_path):
    """Two instances with the same filter see the same config at the same time: the smaller name keeps it."""
    ep = free_endpoint()
    with contextlib.ExitStack() as stack:
        router = zenoh.open(make_config(mode="router", listen=[ep]))
        stack.callback(router.close)
        zs = zenoh.open(make_config(connect=[ep], overrides=CLIENT))
        stack.callback(zs.close)
        y = stack.enter_context(TestClient(_app(tmp_path, "y", "t-*", ep)))
        x = stack.enter_context(TestClient(_app(tmp_path, "x", "t-*", ep)))
        msgs = robot_messages("t-1", 3, steps=40)
        _publish(zs, msgs, "t-1")
        wait_for(lambda: y.get("/v1/ingest").json()["admin_pending"] == 0 and x.get("/v1/ingest").json()["admin_pending"] == 0,
                 30.0, "both handled the config")
        assert x.app.state.services.live.manager.robot_ids() == ["t-1"]
        assert y.app.state.services.live.manager.robot_ids() == []
        ing = y.get("/v1/ingest").json()
        assert set(ing["config_rejected"]) == {"fleet_owned_elsewhere"} and ing["config_rejected"]["fleet_owned_elsewhere"] >= 1
        assert ing["rejected"].get("fleet_owned_elsewhere", 0) == len(msgs) - 1 and ing["configs"] == 0
        assert {r["id"]: r["owner"] for r in y.get("/v1/robots").json()["robots"]} == {"t-1": "x"}
