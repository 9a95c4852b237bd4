"""Test helper: the client side of the Foxglove WebSocket protocol over the ``websockets`` library
(tests/test_foxglove_live.py, tests/test_foxglove_serve.py; docs/foxglove-live.md "Protocol notes")."""

from __future__ import annotations

import asyncio
import json
import math
import struct
from typing import Any

import websockets

# foxglove-sdk accepts only the renamed subprotocol (docs/foxglove-live.md "Subprotocol"); offering both
# names, as Lichtblick does, works with it and with foxglove.websocket.v1 servers
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
WAIT_S = 60.0  # generous: the machine is shared


class FoxgloveClient:
    """The client side of the Foxglove WebSocket protocol (serverInfo, advertise/unadvertise,
    subscribe, binary MessageData frames: opcode 1, uint32 subscription id, uint64 log time)."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> advertised channel
        self.unadvertised: list[int] = []
        self.subs: dict[int, str] = {}  # subscription id -> topic
        self.messages: list[tuple[str, int, bytes]] = []  # (topic, log_time, payload)

    async def _one(self, timeout: float) -> None:
        frame = await asyncio.wait_for(self.ws.recv(), timeout)
        if isinstance(frame, bytes):
            op, sub_id, log_time = struct.unpack_from("<BIQ", frame)
            assert op == 1, f"unexpected binary opcode {op}"
            self.messages.append((self.subs[sub_id], log_time, frame[13:]))
            return
        msg = json.loads(frame)
        if msg["op"] == "serverInfo":
            self.server_info = msg
        elif msg["op"] == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch
        elif msg["op"] == "unadvertise":
            self.unadvertised.extend(msg["channelIds"])
            self.channels = {t: c for t, c in self.channels.items() if c["id"] not in msg["channelIds"]}

    async def until(self, predicate: Any, what: str, timeout: float = WAIT_S) -> None:
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while not predicate():
            left = end - loop.time()
            if left <= 0:
                raise AssertionError(f"timed out waiting for {what}")
            try:
                await self._one(left)
            except asyncio.TimeoutError:
                raise AssertionError(f"timed out waiting for {what}") from None

    async def drain(self, seconds: float) -> None:
        """Read whatever arrives within ``seconds`` (to see that nothing more, e.g. a duplicate, comes)."""
        loop = asyncio.get_running_loop()
        end = loop.time() + seconds
        while (left := end - loop.time()) > 0:
            try:
                await self._one(left)
            except asyncio.TimeoutError:
                return

    async def subscribe(self, *topics: str) -> None:
        await self.until(lambda: all(t in self.channels for t in topics), f"advertise of {topics}")
        subs = []
        for t in topics:
            sid = len(self.subs) + 1
            self.subs[sid] = t
            subs.append({"id": sid, "channelId": self.channels[t]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def of(self, topic: str) -> list[tuple[int, bytes]]:
        return [(t, p) for top, t, p in self.messages if top == topic]


def connect(url: str) -> Any:
    """A websockets connection to a Foxglove WebSocket server at ``url`` (no proxy)."""
    return websockets.connect(url, subprotocols=SUBPROTOCOLS, proxy=None, open_timeout=WAIT_S)


def theta(q: dict[str, float]) -> float:
    """The heading of a planar quaternion (rotation about z)."""
    return 2.0 * math.atan2(q["z"], q["w"])

