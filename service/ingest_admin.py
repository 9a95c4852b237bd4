"""The ingest's admin side: a queue bounded in messages and bytes, and the thread that empties it.

The Zenoh callback (:class:`service.ingest.Ingest`) puts here what it must not handle itself:
configs, and the messages of a robot without a session. One :class:`AdminWorker` thread takes
them in order: it validates a config and starts or restarts the session
(:meth:`~service.manager.SessionManager.configure`), or starts a default-config session for a
robot's first valid message (:meth:`~service.manager.SessionManager.get_or_create`). While a
robot has an item here (queued or being handled), its later data goes here too, behind it, so
a config followed at once by controls is applied before them (:meth:`AdminQueue.has_pending`).
Counter keys: docs/limits.md, "Accounting".
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from typing import Any, NamedTuple

from .manager import ConfigRejected, SessionManager
from .messages import MessageError, RunConfig, parse
from .options import RateLimitedLog

__all__ = ["AdminItem", "AdminQueue", "AdminWorker"]

log = logging.getLogger("service.ingest")


class AdminItem(NamedTuple):
    robot_id: str
    channel: str
    kind: str
    model: type
    #: the payload as received; None for a message already rejected on the callback (``reason``, ``text``):
    #: kind ``config`` (a config too large) or ``reject`` (a data message, counted in order)
    payload: bytes | None
    reason: str = ""
    text: str = ""


class AdminQueue:
    """A FIFO of :class:`AdminItem` bounded by ``max_items`` and ``max_bytes`` (payload bytes). Thread-safe.

    :meth:`put` refuses (returns False) past either bound; :meth:`get` blocks until an item or
    :meth:`close`; :meth:`done` after each item got from :meth:`get`.
    """

    def __init__(self, max_items: int, max_bytes: int) -> None:
        if max_items < 1 or max_bytes < 1:
            raise ValueError(f"AdminQueue: expected positive bounds, got {max_items} items, {max_bytes} bytes")
        self.max_items = int(max_items)
        self.max_bytes = int(max_bytes)
        self._q: deque[AdminItem] = deque()
        self._bytes = 0
        self._busy = 0  # items got and not yet done
        self._pending: dict[str, int] = {}  # robot -> items queued or being handled
        self._cond = threading.Condition()
        self._closed = False

    def has_pending(self, robot_id: str) -> bool:
        """True while an item of ``robot_id`` is queued or being handled.

        Read without the lock: only the (single) producer adds robots, so a False here stays
        False until that producer puts again.
        """
        return robot_id in self._pending

    def put(self, item: AdminItem) -> bool:
        n = 0 if item.payload is None else len(item.payload)
        with self._cond:
            if len(self._q) >= self.max_items or self._bytes + n > self.max_bytes:
                return False
            self._q.append(item)
            self._bytes += n
            self._pending[item.robot_id] = self._pending.get(item.robot_id, 0) + 1
            self._cond.notify()
        return True

    def get(self) -> AdminItem | None:
        """The next item, or None once closed and empty."""
        with self._cond:
            while not self._q:
                if self._closed:
                    return None
                self._cond.wait()
            item = self._q.popleft()
            self._bytes -= 0 if item.payload is None else len(item.payload)
            self._busy += 1
            return item

    def done(self, item: AdminItem) -> None:
        with self._cond:
            self._busy -= 1
            left = self._pending.get(item.robot_id, 0) - 1
            if left > 0:
                self._pending[item.robot_id] = left
            else:
                self._pending.pop(item.robot_id, None)
            self._cond.notify_all()

    def close(self) -> None:
        """No more items: :meth:`get` returns what is queued, then None."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def wait_idle(self, timeout: float) -> bool:
        """Wait until nothing is queued or being handled."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._q and not self._busy, timeout)

    @property
    def pending(self) -> int:
        """Items queued or being handled."""
        with self._cond:
            return len(self._q) + self._busy

    @property
    def queued_bytes(self) -> int:
        return self._bytes


class AdminWorker:
    """Handles :class:`AdminItem` s from ``queue`` until it is closed; every item ends in exactly one
    counter (``count(key)``) or is taken by a session (``routed``)."""

    def __init__(self, queue: AdminQueue, manager: SessionManager, count: Callable[[str], None]) -> None:
        self.queue = queue
        self.manager = manager
        self._count = count
        self._rlog = RateLimitedLog(log)
        #: the fleet's gate (service.ingest.IngestGate), set by Ingest.set_gate: claims a robot before its
        #: session starts here (docs/fleet.md)
        self.gate: Any = None

    def run(self) -> None:
        while True:
            item = self.queue.get()
            if item is None:
                return
            try:
                if item.kind == "config":
                    self._config(item)
                elif item.kind == "reject":
                    self._reject(item)
                else:
                    self._data(item)
            except Exception:  # noqa: BLE001 - one bad item must not stop the admin thread
                log.exception("ingest: unexpected error handling a %s message of robot %s", item.channel, item.robot_id)
                self._count("internal_error")
            finally:
                self.queue.done(item)

    def _config_rejected(self, robot_id: str, reason: str, text: str) -> None:
        self._count(f"config_rejected:{reason}")
        self.manager.note_config_rejected(robot_id, reason, text)

    def _config(self, item: AdminItem) -> None:
        rid = item.robot_id
        if item.payload is None:  # rejected on the callback (too_large), noted here in order
            self._config_rejected(rid, item.reason, item.text)
            return
        try:
            msg = parse(RunConfig, item.payload)
        except MessageError as exc:
            self._config_rejected(rid, exc.reason, f"config: {exc}")
            return
        if msg.robot_id != rid:
            self._config_rejected(
                rid, "robot_id_mismatch", f"config robot_id {msg.robot_id!r} does not match the key's robot id {rid!r}"
            )
            return
        gate = self.gate
        if gate is not None:
            reason = gate.claim(rid, config=True)
            if reason is not None:
                self._count(f"config_rejected:{reason}")
                return
        try:
            self.manager.configure(msg)  # notes and publishes its own rejections
        except ConfigRejected as exc:
            self._count(f"config_rejected:{exc.reason}")
            if gate is not None:
                gate.release(rid)
            return
        except RuntimeError:  # manager closing
            self._count("dropped:closed")
            return
        self._count("configs")

    def _reject(self, item: AdminItem) -> None:
        """A data message rejected on the callback while its robot had admin work pending."""
        session = self.manager.get(item.robot_id)
        if session is not None:
            self._count("routed")
            session.count_rejected(item.reason)
        else:
            self._count(f"rejected:{item.reason}")

    def _data(self, item: AdminItem) -> None:
        rid, channel, kind, model, payload = item.robot_id, item.channel, item.kind, item.model, item.payload
        if payload is None:
            raise ValueError(f"admin item of robot {rid}: a {channel} message without a payload")
        session = self.manager.get(rid)
        if session is not None:  # started by an item before this one
            self._count("routed")
            session.submit_raw(kind, model, payload, channel)
            return
        try:  # the robot's first message: only a valid one starts a (default) session
            msg = parse(model, payload)
        except MessageError as exc:
            self._count(f"rejected:{exc.reason}")
            self._rlog.warning(
                f"reject:{exc.reason}", "ingest: robot %s: rejected (%s): %s: %s", rid, exc.reason, channel, exc
            )
            return
        gate = self.gate
        if gate is not None:
            reason = gate.claim(rid, config=False)
            if reason is not None:
                self._count(f"rejected:{reason}")
                return
        try:
            session = self.manager.get_or_create(rid)
        except ConfigRejected as exc:
            self._count(f"rejected:{exc.reason}")
            self._rlog.warning(f"no_session:{exc.reason}", "ingest: robot %s: no session: %s", rid, exc.message)
            if gate is not None:
                gate.release(rid)
            return
        except RuntimeError:  # manager closing
            self._count("dropped:closed")
            return
        self._count("routed")
        session.submit(kind, msg, payload)
