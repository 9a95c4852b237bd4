"""Which WebSocket subprotocols the Foxglove live server accepts (docs/foxglove-live.md "Subprotocol"):
foxglove-sdk's server takes only ``foxglove.sdk.v1`` (a constant of its handshake, with no option),
and speaks the ``foxglove.websocket.v1`` protocol under that name. A client offering only the old name
is refused with HTTP 400; a client offering both (what the Foxglove app, Lichtblick and this project's
test client send) gets ``foxglove.sdk.v1`` and decodes ``foxglove.websocket.v1`` messages. If a
foxglove-sdk upgrade starts accepting the old name, the first test fails and the docs must change."""

from __future__ import annotations

import asyncio
import json
import math

import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk not installed: pip install -e '.[dev]'")
pytest.importorskip("websockets", reason="websockets not installed: pip install -e '.[dev]'")
import jsonschema  # noqa: E402
import websockets  # noqa: E402
from _foxglove_client import WAIT_S, FoxgloveClient, theta  # noqa: E402

from service import foxglove as fx  # noqa: E402
from service.foxglove_live import FoxgloveLive, robot_topic  # noqa: E402


@pytest.fixture
def live():
    with FoxgloveLive("127.0.0.1", 0) as lv:
        yield lv


async def _refused(url: str, subprotocols: list[str] | None) -> tuple[int, bytes]:
    with pytest.raises(websockets.InvalidStatus) as exc:
        async with websockets.connect(url, subprotocols=subprotocols, proxy=None, open_timeout=WAIT_S):
            pass
    return exc.value.response.status_code, exc.value.response.body


@pytest.mark.parametrize("offered", [["foxglove.websocket.v1"], None, ["foxglove.sdk.v2"]])
def test_only_the_sdk_name_is_accepted(live: FoxgloveLive, offered: list[str] | None) -> None:
    import foxglove

    status, body = asyncio.run(_refused(live.url, offered))
    assert status == 400 and body == b"Missing expected sec-websocket-protocol header", (foxglove.__file__, status, body)


@pytest.mark.parametrize("offered", [["foxglove.websocket.v1", "foxglove.sdk.v1"], ["foxglove.sdk.v1"]])
def test_a_client_offering_both_names_speaks_websocket_v1(live: FoxgloveLive, offered: list[str]) -> None:
    """Whatever the order, the server picks foxglove.sdk.v1; what follows is the foxglove.websocket.v1
    protocol (serverInfo, advertise, subscribe, binary MessageData with opcode 1), decoded by the
    ws-protocol client of tests/_foxglove_client.py into a valid foxglove.PoseInFrame."""
    sink = live.robot("r1")
    topic = robot_topic("r1", "/slam/pose")
    stamp, x, y, th = 2_500_000_001, 3.25, -1.5, 0.75

    async def run() -> tuple[str | None, FoxgloveClient]:
        async with websockets.connect(live.url, subprotocols=offered, proxy=None, open_timeout=WAIT_S) as ws:
            c = FoxgloveClient(ws)
            await c.subscribe(topic)
            loop = asyncio.get_running_loop()
            end = loop.time() + WAIT_S
            while live.stats()["r1"]["topics"][topic]["subscribers"] != 1:
                assert loop.time() < end, "the server never counted the subscription"
                await asyncio.sleep(0.01)
            sink.write_estimate(stamp, b'{"robot_id":"r1"}', x, y, th, foxglove_pose=True)
            await c.until(lambda: len(c.of(topic)) >= 1, "the pose")
            return ws.subprotocol, c

    chosen, c = asyncio.run(run())
    sink.close()
    assert chosen == "foxglove.sdk.v1"
    assert c.server_info is not None and c.server_info["op"] == "serverInfo"
    assert c.channels[topic]["schemaName"] == "foxglove.PoseInFrame"
    (log_time, payload), = c.of(topic)
    msg = json.loads(payload)
    jsonschema.Draft202012Validator(fx.schema("foxglove.PoseInFrame")).validate(msg)
    assert log_time == stamp and msg["pose"]["position"] == {"x": x, "y": y, "z": 0.0}
    assert math.isclose(theta(msg["pose"]["orientation"]), th, abs_tol=1e-12)
