"""Zenoh ingest: route every robot message to the robot's session; the callback only routes and enqueues.

One subscriber on ``sofastslam/robots/**`` (so one publisher's messages keep their order
across channels: a config sent before the first control is applied before it). The key
``sofastslam/robots/<id>/<channel>`` names the robot and the channel:

============================  =============================================================
``.../<id>/config``           :class:`~service.messages.RunConfig`: starts or restarts the session
``.../<id>/control``          :class:`~service.messages.Control`
``.../<id>/observations``     :class:`~service.messages.Observations`
``.../<id>/truth``            :class:`~service.messages.GroundTruth` (recorded, not used online)
``.../<id>/truth/map``        :class:`~service.messages.TrueMap` (recorded)
``.../<id>/batch``            :class:`~service.messages_batch.Batch`: several controls, observations
                              and truth poses in one sample (docs/messages.md, "Batches")
============================  =============================================================

On the subscriber's callback thread a message costs a cached route lookup, a size check on
the Zenoh payload before it is copied out (``len(sample.payload)``: larger than
``max_payload_bytes``, or ``max_map_payload_bytes`` on ``truth/map``, is rejected
``too_large``; for a batch the limit applies to the whole sample) and, for a robot with a session,
:meth:`~service.session.RobotSession.submit_raw` (validated by the session's worker: a batch in
one pass, as one queue item). A message of a robot without a session while
``max_sessions`` are running is rejected ``max_sessions`` at once. Configs, and the other
messages of a robot without a session, go to one admin thread through a bounded
:class:`~service.ingest_admin.AdminQueue` (overflow: dropped ``admin_queue_full``); while a
robot has admin work pending, its later data queues behind it, so order per robot is kept.
The admin thread validates a config, checks its ``robot_id`` against the key's
(``robot_id_mismatch``) and hands it to :meth:`~service.manager.SessionManager.configure`
(limits: :class:`~service.manager.ConfigRejected`); a robot's first valid message starts a
default-config session
(:meth:`~service.manager.SessionManager.get_or_create`). Payloads are JSON, validated with
pydantic exactly once and never re-serialised. Robot ids: :func:`service.messages.is_robot_id`.

In a fleet (docs/fleet.md) :meth:`Ingest.set_gate` narrows the subscription to the instance's
robots and lets the gate (:class:`service.fleet.FleetMember`) refuse a robot without a session
here (``rejected:fleet_*``, ``config_rejected:fleet_*``) or claim it before its session starts.
In a shard of a sharded service (docs/fleet.md "Shards") every robot's messages arrive and the
gate's ``foreign`` names the keys another shard counts: such a key is cached as foreign and its
messages only counted ``other_shard`` (a dict lookup and an integer increment on the callback
thread; the parent's sum leaves them out, so each message is counted once over the shards).

Every sample is counted exactly once: on its robot's session (``routed``, then in the
session's accounting, where a valid batch counts as its members) or in :meth:`Ingest.stats`.
:class:`service.ingest.LiveService` bundles this with a Zenoh session and a manager.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from typing import Any, Protocol

from .ingest_admin import AdminItem, AdminQueue, AdminWorker
from .manager import SessionManager
from .manager_limits import flag_text
from .messages import (
    ROBOT_ID_PATTERN, Control, GroundTruth, Observations, RunConfig, TrueMap, is_robot_id,
)
from .messages_batch import Batch
from .options import RateLimitedLog
from .session import KEY_PREFIX
from .zenoh_drain import DrainedSubscriber

__all__ = ["Ingest", "IngestGate", "CHANNELS"]

log = logging.getLogger("service.ingest")

_MAX_ROUTES = 4096
#: the route of a key whose robot another shard takes (docs/fleet.md "Shards")
_FOREIGN = ("", "", "", RunConfig, 0)

#: channel suffix -> (session kind, model)
CHANNELS: dict[str, tuple[str, type]] = {
    "config": ("config", RunConfig),
    "control": ("control", Control),
    "observations": ("observations", Observations),
    "truth": ("truth", GroundTruth),
    "truth/map": ("truth_map", TrueMap),
    "batch": ("batch", Batch),
}


class Ingest:
    """Subscribe to ``sofastslam/robots/**`` and route messages to ``manager``'s sessions.

    Use as a context manager or call :meth:`close` (undeclares the subscriber, drains the admin
    queue). With ``zenoh_session`` None nothing is subscribed and :meth:`handle` is the only
    input. :meth:`handle` is meant for one thread at a time (the subscriber's callback thread).
    """

    def __init__(self, zenoh_session: Any, manager: SessionManager, *, key_prefix: str = KEY_PREFIX,
                 subscribe: bool = True) -> None:
        self.manager = manager
        opts = manager.options
        self._prefix = f"{key_prefix}/robots/"
        self._max_payload = opts.max_payload_bytes
        self._max_map_payload = opts.max_map_payload_bytes
        self._rlog = RateLimitedLog(log)
        self._stats: Counter[str] = Counter()
        self._lock = threading.Lock()
        # key -> (robot_id, channel, kind, model, payload limit) of keys already seen to be valid:
        # the hot path is one dict lookup instead of a prefix check, a split, a regex and a channel lookup.
        self._routes: dict[str, tuple[str, str, str, type, int]] = {}
        # Written only by the thread that calls handle() (the subscriber's single callback thread), not
        # under the lock: messages handled, and those taken by a session on that thread.
        self._received = 0
        self._routed = 0
        self._foreign = 0  # of those, messages of robots another shard takes (docs/fleet.md "Shards")
        # One message at a time through the pipeline: the JSON subscriber's callback thread and the
        # ROS 2 decoder's (service.ros2_ingest) may differ; uncontended, this lock costs ~0.1 us.
        self._take_lock = threading.Lock()
        self._admin = AdminQueue(opts.admin_queue_size, opts.admin_queue_bytes)
        self._worker = AdminWorker(self._admin, manager, self._count)
        self._admin_thread = threading.Thread(target=self._worker.run, name="ingest-admin", daemon=True)
        self._admin_thread.start()
        #: who may take a robot without a session here (a fleet instance: service.fleet.FleetMember)
        self._gate: IngestGate | None = None
        self._foreign_of: Any = None  # the gate's foreign(robot_part), if it has one
        self._zs = zenoh_session
        self._sub = None
        if zenoh_session is not None and subscribe:  # else nothing until set_gate(...) subscribes
            try:
                self._sub = DrainedSubscriber(zenoh_session, f"{key_prefix}/robots/**", self._on_sample,
                                              name="ingest-drain")
            except BaseException:
                self._stop_admin(1.0)
                raise

    # ------------------------------------------------------------------ counters
    def stats(self) -> dict[str, int]:
        """Counters of the messages handled: ``received`` (all), ``routed`` (taken by a robot's session:
        counted there from then on), ``configs`` (applied), ``config_rejected:<reason>``,
        ``rejected:<reason>`` (data not attributed to a session), ``dropped:<reason>``
        (``admin_queue_full``, ``closed``), ``internal_error`` and ``admin_pending`` (on the admin
        queue or being handled). Once idle, ``received`` is the sum of all the others."""
        pending = self._admin.pending
        with self._lock:
            out = dict(self._stats)
        out["routed"] = out.get("routed", 0) + self._routed
        if self._foreign:
            out["other_shard"] = self._foreign
        out["admin_pending"] = pending
        out["received"] = self._received
        return out

    @property
    def admin_queue_bytes(self) -> int:
        """Payload bytes on the admin queue now."""
        return self._admin.queued_bytes

    def _count(self, key: str) -> None:
        with self._lock:
            self._stats[key] += 1

    def wait_idle(self, timeout: float) -> bool:
        """Wait until the admin queue is empty and its last item handled."""
        return self._admin.wait_idle(timeout)

    def set_gate(self, gate: IngestGate | None) -> None:
        """Let ``gate`` decide which robots without a session here this instance takes (docs/fleet.md).

        Data of such a robot that the gate refuses is counted ``rejected:<reason>`` on the callback
        thread; configs and a robot's first messages are claimed through ``gate.claim`` on the admin
        thread before any session starts. With a Zenoh session the subscription is narrowed to
        ``gate.subscription`` (declared before the broad one is undeclared: nothing is missed; a
        message arriving on both in that instant is seen twice and its copy counted ``duplicate``).
        A gate whose ``subscription`` is None (the parent of shards) ends the subscription; an ingest
        built with ``subscribe=False`` subscribes here first. A gate may name ``foreign`` keys (a
        shard's: the module docstring).
        """
        self._gate = gate
        self._worker.gate = gate
        self._foreign_of = getattr(gate, "foreign", None)
        self._routes.clear()  # routes cached before the gate knew nothing of foreign robots
        if self._zs is None or gate is None:
            return
        wanted = gate.subscription
        if wanted is None:
            old, self._sub = self._sub, None
            _undeclare(old)
            log.info("ingest: subscribed to no robot's data")
            return
        if self._sub is not None and wanted == f"{self._prefix}**":
            return
        new = DrainedSubscriber(self._zs, wanted, self._on_sample, name="ingest-drain")
        old, self._sub = self._sub, new
        _undeclare(old)
        log.info("ingest: subscribed to %s", wanted)

    # ------------------------------------------------------------------ callback side
    def _on_sample(self, sample: Any) -> None:
        try:
            with self._take_lock:
                self._take(str(sample.key_expr), sample.payload)
        except Exception:  # noqa: BLE001 - an exception here would only reach zenoh's thread
            log.exception("ingest: unexpected error on %s", sample.key_expr)
            self._count("internal_error")

    def handle(self, key: str, payload: bytes) -> bool:
        """Take one message as the Zenoh callback does; True when a session or the admin queue took it.

        False when it was rejected or dropped at once (counted). A config, or a message of a
        robot without a session, is handled later on the admin thread (:meth:`wait_idle`).
        Another decoder (the ROS 2 one, :mod:`service.ros2_ingest`) hands its messages, turned
        into this JSON schema, to the same pipeline here.
        """
        with self._take_lock:
            return self._take(key, payload)

    def reject(self, robot_id: str | None, reason: str, text: str) -> None:
        """Count one message another decoder could not turn into a message of this schema.

        It counts as handled (``received``) and rejected for ``reason``: on the robot's session
        when ``robot_id`` has one (in order with the robot's pending admin work), else here as
        ``rejected:<reason>``, so the accounting identity (docs/limits.md) holds for it too.
        """
        with self._take_lock:
            self._received += 1
            if robot_id is None:
                self._count(f"rejected:{reason}")
                self._rlog.warning(f"reject:{reason}", "ingest: rejected (%s): %s", reason, text)
            else:
                self._reject(robot_id, reason, text)

    def absorbed(self, key: str) -> None:
        """Count one message another decoder used up without producing a message of this schema (the
        ROS 2 decoder's first odometry message, the reference of the increments): ``received`` and ``key``."""
        with self._take_lock:
            self._received += 1
            self._count(key)

    def _take(self, key: str, payload: Any) -> bool:
        """``payload``: bytes, or a Zenoh ``ZBytes`` (copied out only once its size is checked)."""
        self._received += 1
        route = self._routes.get(key)
        if route is None:
            route = self._route(key)
            if route is None:
                return False
        if route is _FOREIGN:
            self._foreign += 1
            return False
        robot_id, channel, kind, model, limit = route
        n = len(payload)  # ZBytes.__len__ does not copy (docs/limits.md)
        if n > limit:
            return self._too_large(robot_id, channel, kind, n, limit)
        if kind != "config" and not self._admin.has_pending(robot_id):
            session = self.manager.get(robot_id)
            if session is not None:
                self._routed += 1
                return session.submit_raw(kind, model, bytes(payload), channel)
            if self._gate is not None and self._refused_by_gate(robot_id, "rejected:{}", channel):
                return False
            if self.manager.at_capacity():  # no session could start for it: refused here, unvalidated and uncopied
                self._count("rejected:max_sessions")
                self._rlog.warning(
                    "max_sessions", "ingest: robot %s: no session: %d sessions are running (%s)",
                    robot_id, self.manager.options.max_sessions, flag_text("max_sessions"),
                )
                return False
        if kind == "config" and self._gate is not None and self._refused_by_gate(robot_id, "config_rejected:{}", channel):
            return False
        return self._to_admin(AdminItem(robot_id, channel, kind, model, bytes(payload)))

    def _refused_by_gate(self, robot_id: str, key: str, channel: str) -> bool:
        """True (counted under ``key`` with the reason) when the gate keeps this instance passive for the
        robot: not among its robots, or owned by another live instance. An orphaned robot's config goes on
        to the admin thread, where it is claimed."""
        assert self._gate is not None
        reason = self._gate.passive_reason(robot_id)
        if reason is None or (reason == "fleet_orphaned" and key.startswith("config")):
            return False
        self._count(key.format(reason))
        log.debug("ingest: robot %s: %s message refused (%s)", robot_id, channel, reason)
        return True

    def _to_admin(self, item: AdminItem) -> bool:
        if self._admin.put(item):
            return True
        self._count("dropped:admin_queue_full")
        self._rlog.warning(
            "admin_queue_full", "ingest: admin queue full (%d messages, %d bytes); dropping a %s message of robot %s",
            self._admin.max_items, self._admin.max_bytes, item.channel, item.robot_id,
        )
        return False

    def _too_large(self, robot_id: str, channel: str, kind: str, n: int, limit: int) -> bool:
        opt = "max_map_payload_bytes" if kind == "truth_map" else "max_payload_bytes"
        text = f"{channel}: payload of {n} bytes; expected at most {limit} bytes ({flag_text(opt)})"
        if kind == "config":  # rejected on the admin thread, in order with the robot's other configs
            self._to_admin(AdminItem(robot_id, channel, kind, RunConfig, None, "too_large", text))
            return False
        self._reject(robot_id, "too_large", text)
        return False

    def _route(self, key: str) -> tuple[str, str, str, type, int] | None:
        """Check a key not seen before: its route, or None (rejected and counted)."""
        if not key.startswith(self._prefix):
            self._count("rejected:unknown_key")
            self._rlog.warning("unknown_key", "ingest: key %r is not under %r; message rejected", key, self._prefix)
            return None
        robot_id, _, channel = key[len(self._prefix):].partition("/")
        if self._foreign_of is not None and self._foreign_of(robot_id):
            if len(self._routes) >= _MAX_ROUTES:
                self._routes.clear()
            self._routes[key] = _FOREIGN
            return _FOREIGN
        if not is_robot_id(robot_id):
            self._count("rejected:invalid_robot_id")
            self._rlog.warning(
                "invalid_robot_id", "ingest: key %r: robot id must match %s as a whole; message rejected",
                key, ROBOT_ID_PATTERN,
            )
            return None
        spec = CHANNELS.get(channel)
        if spec is None:
            self._reject(robot_id, "unknown_channel", f"key {key!r}: expected one of the channels {sorted(CHANNELS)}")
            return None
        limit = self._max_map_payload if spec[0] == "truth_map" else self._max_payload
        route = (robot_id, channel, spec[0], spec[1], limit)
        if len(self._routes) >= _MAX_ROUTES:  # bounded: many robot ids only cost a re-check
            self._routes.clear()
        self._routes[key] = route
        return route

    def _reject(self, robot_id: str, reason: str, text: str) -> None:
        """A data message rejected before it was queued: counted on the robot's session if it has one.

        While the robot has admin work pending (its session may be about to start or restart), the
        rejection is counted by the admin thread in order, so it lands on the session the robot's
        messages around it land on.
        """
        self._rlog.warning(f"reject:{reason}", "ingest: robot %s: rejected (%s): %s", robot_id, reason, text)
        if self._admin.has_pending(robot_id):
            self._to_admin(AdminItem(robot_id, "", "reject", RunConfig, None, reason, text))
            return
        session = self.manager.get(robot_id)
        if session is not None:
            with self._lock:
                self._stats["routed"] += 1
            session.count_rejected(reason)
        else:
            self._count(f"rejected:{reason}")

    # ------------------------------------------------------------------ shutdown
    def _stop_admin(self, timeout: float) -> None:
        self._admin.close()
        self._admin_thread.join(timeout)
        if self._admin_thread.is_alive():
            log.error("ingest: admin thread did not finish within %.0f s (%d items left)", timeout, self._admin.pending)

    def close(self, timeout: float = 10.0) -> None:
        """Stop the subscriber, then handle what is on the admin queue (bounded by ``timeout``)."""
        sub, self._sub = self._sub, None
        _undeclare(sub)
        self._stop_admin(timeout)

    def __enter__(self) -> "Ingest":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class IngestGate(Protocol):
    """What :meth:`Ingest.set_gate` takes (implemented by :class:`service.fleet.FleetMember`)."""

    #: the ingest's Zenoh subscription; None: none (``foreign(robot_part) -> bool`` is optional)
    subscription: str | None

    def passive_reason(self, robot_id: str) -> str | None: ...

    def claim(self, robot_id: str, *, config: bool) -> str | None: ...

    def release(self, robot_id: str) -> None: ...


def _undeclare(sub: Any) -> None:
    """Undeclare a Zenoh subscriber if there is one; the session may be closed already (logged, not raised)."""
    if sub is None:
        return
    try:
        sub.undeclare()
    except Exception:  # noqa: BLE001 - the zenoh session may be closed already
        log.debug("ingest: undeclare failed", exc_info=True)
