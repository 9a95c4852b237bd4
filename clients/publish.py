"""Publish a robot's message stream over Zenoh to a sofastslam service.

:func:`publish_messages` sends the config first (and waits until the service's state
queryable shows it took effect, resending if the service had not subscribed yet), then the
stream on ``sofastslam/robots/<id>/<channel>`` with ``CongestionControl.BLOCK``:

- ``rate`` 1.0 = real time (by the stamps), X = X times faster, 0 = as fast as possible;
- a flow-control window: at most ``window`` messages in flight beyond what the session has
  handled (read from its ``state`` queryable), so an as-fast-as-possible stream never
  overflows the session's bounded queue;
- batched samples (``batch`` > 1; the commands' ``--batch`` defaults to 64, this function's
  ``batch`` to 1): the data messages due at the same time (at real time the control, truth pose
  and observation epoch of one control period; flat out the next ``batch`` messages) go in one :class:`~service.messages_batch.Batch` on
  ``sofastslam/robots/<id>/batch``, at most ``batch_bytes`` of JSON a sample (docs/messages.md,
  "Batches"); ``batch=1`` (``--batch 1``) sends single messages as before. The true map is
  always sent alone;
- before returning, an application-level completion check: poll the state queryable until
  every message sent is handled (``received - pending``), bounded by ``wait_timeout`` —
  ``session.close()`` does not flush zenoh's queues, so closing right after the last put
  would lose messages.

The shared CLI flags and the client's Zenoh session are in :mod:`clients.publish_args` (re-exported
here: ``add_publish_arguments``, ``security_from_args``, ``open_client_session``, ...).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from service.messages import (
    Control,
    GroundTruth,
    MessageError,
    Observations,
    RunConfig,
    SessionStatus,
    TrueMap,
    parse,
)
from service.messages_batch import MAX_BATCH_MESSAGES, batch_payload
from service.session import KEY_PREFIX, config_digest
from clients.publish_args import (
    DEFAULT_BATCH,
    DEFAULT_BATCH_BYTES,
    add_publish_arguments,
    add_zenoh_client_arguments,
    open_client_session,
    parse_rate,
    security_from_args,
)

__all__ = [
    "PublishResult",
    "PublishError",
    "publish_messages",
    "query_status",
    "open_client_session",
    "add_publish_arguments",
    "add_zenoh_client_arguments",
    "security_from_args",
    "parse_rate",
    "channel_of",
    "Encoded",
]

log = logging.getLogger(__name__)

_CHANNEL: dict[type, str] = {
    Control: "control",
    Observations: "observations",
    GroundTruth: "truth",
    TrueMap: "truth/map",
}

PutHook = Callable[[str, Any, float], None]



@dataclass(frozen=True)
class Encoded:
    """A data message with its JSON already encoded (``msg.to_json()``, or its bytes as read
    from a log): :func:`publish_messages` puts ``payload`` as is instead of encoding ``msg``."""

    msg: Any
    payload: bytes


class PublishError(RuntimeError):
    """The service did not take the config, stopped making progress, or did not finish in time."""

    user_error = True  # the CLI prints it as one line (clients/cli.py), not a traceback


@dataclass
class PublishResult:
    robot_id: str
    sent: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    completed: bool = False
    status: SessionStatus | None = None

    @property
    def sent_data(self) -> int:
        return sum(v for k, v in self.sent.items() if k != "config")


def channel_of(msg: Any) -> str:
    """The key suffix of a schema message."""
    if isinstance(msg, RunConfig):
        return "config"
    try:
        return _CHANNEL[type(msg)]
    except KeyError:
        raise ValueError(f"cannot publish {type(msg).__name__}: expected RunConfig, Control, Observations, GroundTruth or TrueMap") from None


def query_status(zs: Any, robot_id: str, timeout: float = 2.0) -> SessionStatus | None:
    """The session's status from its ``state`` queryable, or None if nobody answered."""
    for reply in zs.get(f"{KEY_PREFIX}/slam/{robot_id}/state?fields=status", timeout=timeout):
        if reply.ok is None:
            continue
        try:
            return parse(SessionStatus, reply.ok.payload.to_bytes())
        except MessageError as exc:
            log.warning("state of %s: unexpected answer: %s", robot_id, exc)
    return None


def _wait_connected(zs: Any, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list(zs.info.peers_zid()) or list(zs.info.routers_zid()):
            return
        time.sleep(0.01)
    raise PublishError(
        f"no zenoh peer connected within {timeout:.0f} s; is the service running on the endpoint given, and "
        "do --zenoh-user/--zenoh-password (and --zenoh-tls-ca for tls/) match what it accepts? "
        "(a service with authentication refuses wrong or missing credentials, one without refuses any)"
    )


def publish_messages(
    zs: Any,
    messages: Iterable[Any],
    *,
    robot_id: str | None = None,
    rate: float = 1.0,
    window: int = 2000,
    wait_timeout: float = 60.0,
    config_timeout: float = 10.0,
    stall_timeout: float = 10.0,
    on_put: PutHook | None = None,
    wait: bool = True,
    batch: int = 1,
    batch_bytes: int = DEFAULT_BATCH_BYTES,
) -> PublishResult:
    """Publish ``messages`` (a RunConfig first, then data in stream order, each a schema message
    or an :class:`Encoded` one) as ``robot_id``.

    ``on_put(channel, msg, perf_counter_time)`` is called right after each put (latency
    measurement; for a batch, once per member after the batch's put). ``batch``: at most this many
    messages per sample, at most ``batch_bytes`` of JSON unless one message is larger (then it goes
    alone); the default 1 sends single messages, as before batches (the commands' ``--batch``
    defaults to :data:`DEFAULT_BATCH`). A subscriber of the robots' per-channel keys (the dashboard's
    truth) sees batched messages only on ``.../batch``. Raises :class:`PublishError` when the service does not take the config
    within ``config_timeout``, makes no progress for ``stall_timeout`` while the window is
    full, or (with ``wait``) has not handled everything ``wait_timeout`` after the last put.
    """
    import zenoh

    if rate < 0 or not math.isfinite(rate):
        raise ValueError(f"rate must be >= 0 (0 = as fast as possible), got {rate}")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    if not 1 <= batch <= MAX_BATCH_MESSAGES:
        raise ValueError(f"batch must be 1..{MAX_BATCH_MESSAGES} (1 = single messages), got {batch}")
    it = iter(messages)
    try:
        config = next(it)
    except StopIteration:
        raise ValueError("no messages to publish; expected a RunConfig first") from None
    if not isinstance(config, RunConfig):
        raise ValueError(f"the first message must be a RunConfig, got {type(config).__name__}")
    rid = robot_id or config.robot_id
    if config.robot_id != rid:
        config = config.model_copy(update={"robot_id": rid})
    base = f"{KEY_PREFIX}/robots/{rid}"
    result = PublishResult(robot_id=rid)
    pubs: dict[str, Any] = {}
    t_start = time.perf_counter()
    try:
        for ch in ("config", "control", "observations", "truth", "truth/map") + (("batch",) if batch > 1 else ()):
            pubs[ch] = zs.declare_publisher(
                f"{base}/{ch}",
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        _wait_connected(zs, config_timeout)
        _send_config(zs, pubs["config"], config, rid, config_timeout)
        result.sent["config"] = 1
        sent = 0
        next_check = max(1, window // 4)  # the sent count at which the window is checked next
        t0_wall: float | None = None
        t0_stamp: int | None = None
        pending: list[tuple[str, Any, bytes]] = []  # (channel, msg, payload) of the batch being filled
        pending_bytes = 0

        samples = 0

        def flush() -> None:
            nonlocal sent, samples, pending_bytes, next_check
            if not pending:
                return
            if len(pending) == 1:
                ch, msg, payload = pending[0]
                pubs[ch].put(payload)
            else:
                pubs["batch"].put(batch_payload([(m, p) for _c, m, p in pending]))
            t = time.perf_counter()
            for ch, msg, _p in pending:
                if on_put is not None:
                    on_put(ch, msg, t)
                result.sent[ch] = result.sent.get(ch, 0) + 1
            sent += len(pending)
            samples += 1
            pending.clear()
            pending_bytes = 0
            if sent >= next_check:  # every window/4 messages: block while `window` are in flight
                _throttle(zs, rid, sent, window, stall_timeout, samples if batch > 1 else None)
                next_check = sent + max(1, window // 4)

        for item in it:
            if type(item) is Encoded:
                msg, payload = item.msg, item.payload
            else:
                msg, payload = item, None
            ch = channel_of(msg)
            if ch == "config":
                raise ValueError("a second RunConfig in the stream; publish each run separately")
            stamp = int(getattr(msg, "stamp_ns", 0))
            if rate > 0:
                if t0_wall is None:
                    t0_wall, t0_stamp = time.perf_counter(), stamp
                due = t0_wall + (stamp - t0_stamp) * 1e-9 / rate  # type: ignore[operator]
                delay = due - time.perf_counter()
                if delay > 0:
                    flush()  # what was due before this one goes now
                    delay = due - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
            if payload is None:
                payload = msg.to_json()
            if ch == "truth/map" or batch == 1 or len(payload) > batch_bytes:
                flush()
                pending.append((ch, msg, payload))
                flush()
                continue
            if pending_bytes + len(payload) > batch_bytes:
                flush()
            pending.append((ch, msg, payload))
            pending_bytes += len(payload) + 1
            if len(pending) >= batch:
                flush()
        flush()
        result.wall_s = time.perf_counter() - t_start
        if wait:
            result.status = _wait_handled(zs, rid, sent, wait_timeout, samples if batch > 1 else None)
            result.completed = True
        return result
    finally:
        for p in pubs.values():
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001
                log.debug("undeclare publisher failed", exc_info=True)


def _send_config(zs: Any, pub: Any, config: RunConfig, rid: str, timeout: float) -> None:
    digest = config_digest(config)
    payload = config.to_json()
    deadline = time.monotonic() + timeout
    while True:
        pub.put(payload)
        poll_until = min(deadline, time.monotonic() + 1.0)  # a resend restarts the session: not too eager
        while time.monotonic() < poll_until:
            st = query_status(zs, rid, timeout=0.5)
            if st is not None and st.config_digest == digest:
                return
            time.sleep(0.02)
        if time.monotonic() >= deadline:
            raise PublishError(
                f"robot {rid}: the service did not take the config within {timeout:.0f} s "
                f"(no session with config digest {digest} answers on {KEY_PREFIX}/slam/{rid}/state)"
            )


def _handled(st: SessionStatus) -> int:
    return max(0, st.received - st.pending)


def _all_handled(st: SessionStatus, sent: int, samples: int | None) -> bool:
    """Everything sent is handled: nothing pending, and every message received (or, with batches,
    every sample: a rejected batch counts as one message received, its members unknown)."""
    return st.pending == 0 and (st.received >= sent or (samples is not None and st.samples_received >= samples))


def _throttle(zs: Any, rid: str, sent: int, window: int, stall_timeout: float, samples: int | None = None) -> int:
    """Wait until fewer than ``window`` messages are in flight (or all ``samples`` are handled);
    returns the handled count.

    While the window is full, the next status query is timed from the service's measured
    rate (when about a quarter of the window has drained, 2-50 ms), so a saturated service
    answers a few dozen queries per second instead of one every 2 ms.
    """
    last_handled = -1
    last_progress = first_t = time.monotonic()
    first_h = -1
    while True:
        st = query_status(zs, rid, timeout=2.0)
        now = time.monotonic()
        h = _handled(st) if st is not None else last_handled
        if h >= 0 and (sent - h < window or _all_handled(st, sent, samples)):  # type: ignore[arg-type]
            return h
        if h > last_handled:
            last_handled, last_progress = h, now
        elif now - last_progress > stall_timeout:
            raise PublishError(
                f"robot {rid}: the service handled nothing for {stall_timeout:.0f} s "
                f"({sent} sent, {max(h, 0)} handled)"
            )
        if first_h < 0 <= h:
            first_h, first_t = h, now
        delay = 0.002
        if 0 <= first_h < h and now > first_t:
            rate = (h - first_h) / (now - first_t)  # messages handled per second
            delay = min(0.05, max(0.002, (sent - h - (window - max(1, window // 4))) / rate))
        time.sleep(delay)


def _wait_handled(zs: Any, rid: str, sent: int, timeout: float, samples: int | None = None) -> SessionStatus:
    """Wait until the session has handled the ``sent`` messages (``samples``: in that many samples)."""
    deadline = time.monotonic() + timeout
    st: SessionStatus | None = None
    while time.monotonic() < deadline:
        st = query_status(zs, rid, timeout=min(2.0, max(0.1, deadline - time.monotonic())))
        if st is not None and _all_handled(st, sent, samples):
            return st
        time.sleep(0.01)
    got = "no answer" if st is None else f"received {st.received}, pending {st.pending}"
    raise PublishError(f"robot {rid}: the service had not handled all {sent} messages after {timeout:.0f} s ({got})")
