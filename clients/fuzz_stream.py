"""Stream a valid robot's messages with hostile ones (``clients.hostile``) interleaved, over Zenoh.

Shared by ``sofastslam fuzz`` and ``tests/test_fuzz_ingest.py``. One Zenoh session sends
everything with ``CongestionControl.BLOCK`` (nothing is lost on the way), so the service's
subscriber sees the messages in the order they were put; the valid robot's keys each get one
declared publisher (a duplicate always arrives after its original). The valid robot's status
(a callable: the state queryable, or the session itself in a test) gives flow control (at most
``window`` messages pending in its session) and the stamp its session has processed, from which
late messages are made (:attr:`clients.hostile.Context.late_stamp_ns`).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from clients.hostile import CLASSES, Context, Draw, HostileClass, draw_hostile, reorder_valid

__all__ = ["FuzzResult", "Sender", "stream_with_hostile"]

log = logging.getLogger(__name__)

StatusFn = Callable[[], Any]  # -> SessionStatus | None


@dataclass
class FuzzResult:
    """What was put: totals, by class and by target (``valid``, ``own``, ``other``); ``refused``:
    messages whose key Zenoh itself refused (not sent, not counted in ``sent``)."""

    sent: int = 0
    sent_valid: int = 0
    sent_hostile: int = 0
    refused: int = 0
    by_class: Counter = field(default_factory=Counter)
    by_target: Counter = field(default_factory=Counter)
    refused_keys: set[str] = field(default_factory=set)
    wall_s: float = 0.0
    stalled: bool = False


class Sender:
    """Puts with BLOCK congestion control; one declared publisher per key of the valid robot."""

    def __init__(self, zs: Any, valid_robot: str) -> None:
        import zenoh

        self._zs = zs
        self._zenoh = zenoh
        self._own_prefix = f"sofastslam/robots/{valid_robot}/"
        self._pubs: dict[str, Any] = {}
        self.sent = 0  # puts Zenoh took (also when the stream is interrupted)

    def put(self, key: str, payload: bytes) -> bool:
        """Put one message; False when Zenoh refuses the key (e.g. an empty chunk or a '#')."""
        z = self._zenoh
        try:
            if key.startswith(self._own_prefix) and "*" not in key:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._zs.declare_publisher(
                        key, congestion_control=z.CongestionControl.BLOCK, reliability=z.Reliability.RELIABLE
                    )
                    self._pubs[key] = pub
                pub.put(payload)
            else:
                self._zs.put(key, payload, congestion_control=z.CongestionControl.BLOCK)
        except z.ZError as exc:
            log.debug("zenoh refused key %r: %s", key, exc)
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing
                log.debug("undeclare failed", exc_info=True)
        self._pubs.clear()


def _wait_config(status: StatusFn, digest: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = status()
        if st is not None and st.config_digest == digest:
            return
        time.sleep(0.02)
    raise TimeoutError(f"the valid robot's session did not start with config digest {digest} within {timeout:.0f} s")


def _processed_valid(st: Any) -> int:
    """Messages of the valid stream the session has taken (it drops none of them)."""
    return (st.controls_processed + st.observations_processed + st.truth_received
            + getattr(st, "truth_maps_received", 0))


def _throttle(status: StatusFn, ctx: Context, res: FuzzResult, window: int, stall_timeout: float) -> None:
    """Wait while ``window`` or more of the valid robot's messages are in flight (put and not yet
    taken by its session: on the way, on the ingest's admin queue or in the session's queue); note
    the processed stamp for late messages. A session that makes no progress for ``stall_timeout``
    (it lost valid messages) ends the throttling for the rest of the run (``res.stalled``)."""
    if res.stalled:
        return
    last, since = -1, time.monotonic()
    while True:
        st = status()
        if st is not None:
            ctx.note_processed(st.last_processed_stamp_ns)
            done = _processed_valid(st)
            if res.sent_valid - 1 - done < window:  # the config is not a data message
                return
            if done > last:
                last, since = done, time.monotonic()
        if time.monotonic() - since > stall_timeout:
            log.warning("the valid robot's session took nothing for %.0f s (%d of %d valid messages taken); "
                        "no more flow control", stall_timeout, max(last, 0), res.sent_valid - 1)
            res.stalled = True
            return
        time.sleep(0.005)


def stream_with_hostile(
    sender: Sender,
    messages: Sequence[Any],
    ctx: Context,
    draw: Draw,
    n_hostile: int,
    status: StatusFn,
    *,
    classes: Sequence[HostileClass] = CLASSES,
    window: int = 40,
    check_every: int = 20,
    reorder_every: int = 3,
    config_timeout: float = 300.0,
    stall_timeout: float = 120.0,
    on_hostile: Callable[[Any], None] | None = None,
) -> FuzzResult:
    """Put ``messages`` (a RunConfig of ``ctx.valid_robot`` first, then its data as schema
    messages) with ``n_hostile`` hostile messages spread evenly between them; returns what was put.

    With ``reorder_every`` k > 0, about one observation epoch in k is sent after the control that
    follows it (:func:`clients.hostile.reorder_valid`), the two back to back (no hostile message
    between them): the session's reorder buffer puts them back in order as long as they arrive
    within its ``reorder_window_s`` of wall time, which a heavily loaded service may not manage
    (then the observation is late and the estimate differs from the offline run).

    The config is sent once and awaited (``status().config_digest``) before anything else, so
    the valid session exists before the first hostile message aims at it. The small default
    ``window`` keeps the stream within about half a second of stamps of what the session has
    processed, so late messages can be made most of the time; hostile messages are not throttled.
    """
    from clients.publish import channel_of
    from service.session import config_digest

    res = FuzzResult()
    t0 = time.perf_counter()
    config = messages[0]
    body = reorder_valid(messages[1:], draw, reorder_every) if reorder_every > 0 else list(messages[1:])
    own = ctx.own_key

    def put(key: str, payload: bytes, cls: str, target: str) -> None:
        if sender.put(key, payload):
            res.sent += 1
            res.by_class[cls] += 1
            res.by_target[target] += 1
            if target != "valid":
                res.sent_hostile += 1
            else:
                res.sent_valid += 1
        else:
            res.refused += 1
            res.refused_keys.add(key)

    put(own("config"), config.to_json(), "valid", "valid")
    _wait_config(status, config_digest(config), config_timeout)
    n = len(body)
    debt = 0
    prev_stamp = -1
    for i, msg in enumerate(body):
        debt += (i + 1) * n_hostile // n - i * n_hostile // n
        stamp = getattr(msg, "stamp_ns", prev_stamp)
        swapped = stamp < prev_stamp  # the second of a swapped pair: right after the first
        prev_stamp = max(prev_stamp, stamp)
        while debt > 0 and not swapped:
            batch = draw_hostile(draw, ctx, classes)
            for h in batch:
                put(h.key, h.payload, h.cls, h.target)
                if on_hostile is not None:
                    on_hostile(h)
            debt -= len(batch)
        ch = channel_of(msg)
        payload = msg.to_json()
        put(own(ch), payload, "valid", "valid")
        ctx.note_valid(ch, payload)
        if i % check_every == 0 or i == n - 1:
            _throttle(status, ctx, res, window, stall_timeout)
    while debt > 0:  # hostile messages still owed (a valid stream shorter than the count)
        batch = draw_hostile(draw, ctx, classes)
        for h in batch:
            put(h.key, h.payload, h.cls, h.target)
        debt -= len(batch)
    res.wall_s = time.perf_counter() - t0
    return res

