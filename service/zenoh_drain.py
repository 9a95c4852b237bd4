"""A Zenoh subscriber whose samples one thread takes in bursts, one GIL acquisition per burst.

zenoh-python runs a Python callback (``declare_subscriber(key, fn)``) on a thread of its own, and
hands it each sample separately: the thread takes the GIL for every sample. With 100 robots at real
time that is about 4,000 hand-overs of the GIL a second, each one a futex wait and wake while the
session workers hold the GIL (docs/live-performance.md, "GIL hand-overs"). A
:class:`zenoh.handlers.FifoChannel` handler instead queues the samples inside Zenoh; the drain thread
blocks in ``recv()`` (GIL released) for the first sample of a burst and takes the rest with
``try_recv()``, which does not release the GIL (measured: 2.7 us a sample with another thread
spinning on the GIL), so a burst of samples costs one acquisition.

The channel is bounded (``capacity`` samples): when the drain thread falls that far behind, Zenoh's
receiving thread waits for room (back-pressure to the publishers, whose congestion control decides
whether they drop or wait) instead of queueing without bound in memory.

The drain thread reads the channel's handler, not the subscriber, so :meth:`undeclare` from another
thread is safe (the subscriber object itself must not be shared with a thread blocked in its
``recv()``: zenoh-python raises "Already borrowed"); undeclaring closes the channel, and the thread
ends once it has taken what was queued.
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable

__all__ = ["DrainedSubscriber", "DEFAULT_CAPACITY"]

log = logging.getLogger(__name__)

#: samples queued inside Zenoh before its receiving thread waits for the drain thread
DEFAULT_CAPACITY = 1024


class DrainedSubscriber:
    """``zenoh_session.declare_subscriber(key)`` with ``on_sample(sample)`` called for every sample,
    in arrival order, from one thread named ``name`` (see the module docstring)."""

    def __init__(self, zenoh_session: Any, key: str, on_sample: Callable[[Any], None], *,
                 capacity: int = DEFAULT_CAPACITY, name: str = "zenoh-drain", **declare: Any) -> None:
        import zenoh

        if capacity < 1:
            raise ValueError(f"DrainedSubscriber: expected a capacity >= 1, got {capacity}")
        self.key = key
        self._on_sample = on_sample
        self._sub = zenoh_session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity), **declare)
        self._handler = self._sub.handler
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        handler, on_sample = self._handler, self._on_sample
        while True:
            try:
                sample = handler.recv()  # blocks without the GIL; raises once closed and empty
                while sample is not None:
                    on_sample(sample)
                    sample = handler.try_recv()  # None when empty; does not release the GIL
            except Exception as exc:  # noqa: BLE001 - zenoh's ZError: the channel is closed
                if "closed" in str(exc):
                    return
                log.exception("%s: unexpected error draining %s", self._thread.name, self.key)

    def undeclare(self, timeout: float = 5.0) -> None:
        """Undeclare the subscriber; the thread ends after the samples already queued."""
        try:
            self._sub.undeclare()
        finally:
            if threading.current_thread() is not self._thread:
                self._thread.join(timeout)
