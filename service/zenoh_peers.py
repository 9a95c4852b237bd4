"""What the service can count about Zenoh peers: transports opened and closed (docs/security.md).

zenoh 1.10 reports to the application only transports that passed the handshake (authentication
included), through ``session.info.declare_transport_events_listener``. A peer refused during the
handshake (no credentials, unknown user, wrong password, no client certificate) never becomes a
transport, and a message dropped by the access-control list never reaches the application: the
Python wheel is built without zenoh's ``stats`` feature (``@/<zid>/<mode>/metrics`` answers only
the build info), and zenoh's own log records of refusals go to stdout (``RUST_LOG``), not to the
process. :class:`PeerMonitor` therefore counts what is observable, and docs/security.md says where
the refusals can be seen.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

__all__ = ["PeerMonitor"]

log = logging.getLogger(__name__)


class PeerMonitor:
    """Counts the Zenoh transports of ``session``: opened, closed, open now (by remote zid).

    Close it (or the session) before the interpreter exits: zenoh runs the callback on a
    non-daemon thread.
    """

    def __init__(self, session: Any) -> None:
        import zenoh

        self._put = zenoh.SampleKind.PUT
        self._lock = threading.Lock()
        self._open: set[str] = set()
        self._opened = 0
        self._closed = 0
        self._listener = session.info.declare_transport_events_listener(self._on_event, history=True)

    def _on_event(self, event: Any) -> None:
        try:
            zid = str(event.transport.zid)
            opened = event.kind == self._put
        except Exception:  # noqa: BLE001 - never raise into zenoh's thread
            log.debug("unexpected zenoh transport event %r", event, exc_info=True)
            return
        with self._lock:
            if opened:
                self._opened += 1
                self._open.add(zid)
            else:
                self._closed += 1
                self._open.discard(zid)
        log.info("zenoh peer %s %s", zid, "connected" if opened else "disconnected")

    def stats(self) -> dict[str, int]:
        """``transports_opened``, ``transports_closed`` and ``peers`` (open now)."""
        with self._lock:
            return {"transports_opened": self._opened, "transports_closed": self._closed, "peers": len(self._open)}

    def close(self) -> None:
        try:
            self._listener.undeclare()
        except Exception:  # noqa: BLE001 - the session may be closed already
            log.debug("transport events listener: undeclare failed", exc_info=True)
