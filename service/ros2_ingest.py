"""ROS 2 input: rmw_zenoh samples decoded (CDR) into the service's messages, fed to the one ingest pipeline.

A second decoder in front of :class:`service.ingest.Ingest`: each sample of a mapped topic
(:class:`service.ros2_mapping.Ros2Mapping`) is checked (key layout, type name, RIHS01 hash,
attachment, payload size), deserialised with rosbags (:mod:`service.ros2_types`), turned into
the JSON message of the robot's channel and handed to :meth:`Ingest.handle`, so the schema
validation, limits, counters and the reorder buffer are exactly those of the JSON path:

=====================================  ====================  =====================================
ROS 2 type                             channel               fields
=====================================  ====================  =====================================
``nav_msgs/msg/Odometry``              ``control``           body-frame increment from the previous
                                                             message (``odometry`` motion model)
``geometry_msgs/msg/TwistStamped``     ``control``           ``(twist.linear.x, twist.angular.z)``
                                                             (``unicycle``)
``sofastslam_msgs/msg/RangeBearingArray``  ``observations``  ranges, bearings, ids (-1: unknown)
``nav_msgs/msg/Odometry`` or
``geometry_msgs/msg/PoseStamped``      ``truth``             x, y, yaw
=====================================  ====================  =====================================

Stamps come from ``header.stamp``, ``seq`` from the rmw_zenoh attachment's sequence number.
A robot's first decoded message is preceded by its RunConfig (from the mapping, with
``start_stamp_ns`` the message's stamp). The first odometry message is the reference of the
increments (counted ``ros2:odometry_reference``); a repeated sequence number re-sends the same
control (dropped as a duplicate downstream); an older one is rejected
(``ros2_odometry_out_of_order``: an increment cannot be taken against a message already used).
Rejected before decoding, and counted by reason (``GET /v1/ingest``, or the robot's status):
``ros2_unknown_topic``, ``ros2_wrong_type``, ``ros2_type_hash``, ``ros2_bad_attachment``,
``too_large``, ``ros2_malformed_cdr``, ``ros2_bad_stamp``, ``ros2_bad_orientation``, ``ros2_shape``. docs/ros2.md.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from bisect import bisect_right
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from .ingest import Ingest
from .ros2_geometry import header_stamp_ns, planar_yaw
from .ros2_graph import AttachmentError, decode_attachment, parse_topic_key
from .ros2_mapping import Ros2Mapping, topic_name
from .ros2_types import (
    ODOMETRY, POSE_STAMPED, RANGE_BEARING_ARRAY, TWIST_STAMPED, Ros2TypeError, deserialize, type_hash,
)
from .session import KEY_PREFIX

__all__ = ["Ros2Ingest", "Route", "body_increment", "ODOM_HISTORY"]

log = logging.getLogger(__name__)

ODOM_HISTORY = 4096
"""Odometry poses kept per robot for the outputs' ``map -> odom`` transform (by stamp)."""


@dataclass(frozen=True)
class Route:
    """What a mapped topic is: its robot, role (odometry, twist, landmarks, truth) and ROS type."""

    robot_id: str
    role: str
    typename: str
    type_hash: str


@dataclass
class _Robot:
    configured: bool = False
    odom_seq: int | None = None
    odom_pose: tuple[float, float, float] | None = None
    last_control: bytes | None = None
    odom_stamps: deque[int] = field(default_factory=lambda: deque(maxlen=ODOM_HISTORY))
    odom_poses: deque[tuple[float, float, float]] = field(default_factory=lambda: deque(maxlen=ODOM_HISTORY))


def body_increment(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """The pose ``b`` seen from ``a``: (dx, dy) in a's body frame and the wrapped heading change."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    dth = math.remainder(b[2] - a[2], 2.0 * math.pi)
    return (c * dx + s * dy, -s * dx + c * dy, dth)


class _BadOrientation(ValueError):
    """A pose whose orientation is not a unit quaternion (rejected as ``ros2_bad_orientation``)."""


def _pose2(pose: Any) -> tuple[float, float, float]:
    try:
        yaw = planar_yaw(pose.orientation)
    except ValueError as exc:
        raise _BadOrientation(str(exc)) from None
    return (float(pose.position.x), float(pose.position.y), yaw)


class Ros2Ingest:
    """Decode rmw_zenoh samples of ``mapping``'s topics into ``ingest``; subscribe with :meth:`subscribe`.

    :meth:`handle` is the whole decoder (also the Python API for tests): one call per sample,
    from one thread at a time (one subscriber per robot namespace, serialised by a lock).
    """

    def __init__(self, ingest: Ingest, mapping: Ros2Mapping, *, key_prefix: str = KEY_PREFIX) -> None:
        self.ingest = ingest
        self.mapping = mapping
        self._prefix = f"{key_prefix}/robots/"
        self._max_payload = ingest.manager.options.max_payload_bytes
        self._lock = threading.Lock()
        self._routes: dict[str, Route] = {}
        self._namespaces: dict[str, str] = {}  # namespace -> robot id (for unknown topics under it)
        self._robots: dict[str, _Robot] = {}
        distro = mapping.distro
        for rid, robot in mapping.robots.items():
            ns = mapping.namespace(rid)
            if ns:
                self._namespaces[ns] = rid
            self._robots[rid] = _Robot()
            roles = [("landmarks", robot.landmarks, RANGE_BEARING_ARRAY)]
            roles.append(("twist", robot.twist, TWIST_STAMPED) if robot.twist else ("odometry", robot.odometry, ODOMETRY))
            if robot.truth:
                roles.append(("truth", robot.truth, ODOMETRY if robot.truth_type == "odometry" else POSE_STAMPED))
            for role, topic, typename in roles:
                full = topic_name(ns, topic)
                if full in self._routes:
                    raise ValueError(f"robots.{rid}.{role}: topic /{full} is mapped twice")
                self._routes[full] = Route(rid, role, typename, type_hash(typename, distro))
        self._subs: list[Any] = []

    # ------------------------------------------------------------------ subscriptions
    def subscription_keys(self) -> list[str]:
        """One key expression per robot namespace (``<domain>/<ns>/**``), or per topic outside one."""
        d = self.mapping.domain
        keys = {f"{d}/{ns}/**" for ns in self._namespaces}
        for topic, route in self._routes.items():
            if not any(topic.startswith(f"{ns}/") for ns in self._namespaces):
                keys.add(f"{d}/{topic}/**")
        return sorted(keys)

    def subscribe(self, zenoh_session: Any) -> None:
        """Declare the subscribers (remote samples only: the service's own outputs never loop back)."""
        import zenoh

        for key in self.subscription_keys():
            self._subs.append(zenoh_session.declare_subscriber(key, self._on_sample, allowed_origin=zenoh.Locality.REMOTE))

    def routes(self) -> dict[str, Route]:
        return dict(self._routes)

    def close(self) -> None:
        subs, self._subs = self._subs, []
        for s in subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - the zenoh session may be closed already
                log.debug("ros2 ingest: undeclare failed", exc_info=True)

    def _on_sample(self, sample: Any) -> None:
        try:
            self.handle(str(sample.key_expr), sample.payload, sample.attachment)
        except Exception:  # noqa: BLE001 - never let an exception reach zenoh's thread
            log.exception("ros2 ingest: unexpected error on %s", sample.key_expr)
            self.ingest.reject(None, "internal_error", "ros2 decoder")

    # ------------------------------------------------------------------ odometry for the outputs
    def odom_pose_at(self, robot_id: str, stamp_ns: int) -> tuple[float, float, float] | None:
        """The robot's odometry pose of the latest message stamped at or before ``stamp_ns`` (None if none)."""
        with self._lock:
            r = self._robots.get(robot_id)
            if r is None or not r.odom_stamps:
                return None
            i = bisect_right(r.odom_stamps, stamp_ns)
            return r.odom_poses[i - 1] if i else None

    # ------------------------------------------------------------------ the decoder
    def handle(self, key: str, payload: Any, attachment: Any) -> bool:
        """Decode one sample and hand it to the ingest; True when the ingest took it (else it was counted)."""
        with self._lock:
            return self._handle(key, payload, attachment)

    def _handle(self, key: str, payload: Any, attachment: Any) -> bool:
        try:
            tk = parse_topic_key(key)
        except ValueError as exc:
            return self._reject(None, "ros2_unknown_topic", str(exc))
        route = self._routes.get(tk.topic) if tk.domain == self.mapping.domain else None
        if route is None:
            ns_robot = next((r for ns, r in self._namespaces.items() if tk.topic.startswith(f"{ns}/")), None)
            return self._reject(ns_robot, "ros2_unknown_topic",
                                f"topic /{tk.topic} (domain {tk.domain}) is not in the ROS 2 mapping")
        rid = route.robot_id
        if tk.typename != route.typename:
            return self._reject(rid, "ros2_wrong_type", f"/{tk.topic}: type {tk.typename}; expected {route.typename}")
        if tk.type_hash != route.type_hash:
            return self._reject(rid, "ros2_type_hash", f"/{tk.topic}: type hash {tk.type_hash[:20]}...; expected "
                                f"{route.type_hash} ({route.typename}, ROS 2 {self.mapping.distro})")
        try:
            seq = decode_attachment(attachment).sequence_number
        except AttachmentError as exc:
            return self._reject(rid, "ros2_bad_attachment", f"/{tk.topic}: {exc}")
        n = len(payload)
        if n > self._max_payload:
            return self._reject(rid, "too_large", f"/{tk.topic}: CDR payload of {n} bytes; expected at most "
                                f"{self._max_payload} bytes (--max-payload-bytes)")
        try:
            msg = deserialize(payload.to_bytes() if hasattr(payload, "to_bytes") else payload, route.typename,
                              self.mapping.distro)
            stamp = header_stamp_ns(msg.header)
        except Ros2TypeError as exc:
            return self._reject(rid, "ros2_malformed_cdr", f"/{tk.topic}: {exc}")
        except ValueError as exc:
            return self._reject(rid, "ros2_bad_stamp", f"/{tk.topic}: {exc}")
        try:
            return getattr(self, f"_{route.role}")(rid, msg, stamp, seq)
        except _BadOrientation as exc:
            return self._reject(rid, "ros2_bad_orientation", f"/{tk.topic}: {exc}")

    def _reject(self, robot_id: str | None, reason: str, text: str) -> bool:
        self.ingest.reject(robot_id, reason, text)
        return False

    def _ensure_config(self, robot_id: str, stamp: int) -> None:
        """Before a robot's first message: its RunConfig from the mapping, starting at ``stamp``."""
        r = self._robots[robot_id]
        if not r.configured:
            cfg = self.mapping.robots[robot_id].run_config(robot_id).model_copy(update={"start_stamp_ns": max(0, stamp)})
            self.ingest.handle(f"{self._prefix}{robot_id}/config", cfg.model_dump_json().encode())
            r.configured = True

    def _send(self, robot_id: str, channel: str, body: dict[str, Any], stamp: int) -> bool:
        self._ensure_config(robot_id, stamp)
        data = json.dumps(body).encode()
        if channel == "control":
            self._robots[robot_id].last_control = data
        return self.ingest.handle(f"{self._prefix}{robot_id}/{channel}", data)

    def _odometry(self, rid: str, msg: Any, stamp: int, seq: int) -> bool:
        r = self._robots[rid]
        pose = _pose2(msg.pose.pose)
        if r.odom_seq is not None and seq == r.odom_seq and r.last_control is not None:
            return self.ingest.handle(f"{self._prefix}{rid}/control", r.last_control)  # a duplicate, dropped downstream
        if r.odom_seq is not None and seq <= r.odom_seq:
            return self._reject(rid, "ros2_odometry_out_of_order",
                                f"odometry seq {seq} after seq {r.odom_seq}: an increment needs increasing seqs")
        if not all(math.isfinite(v) for v in pose):
            return self._reject(rid, "non_finite", f"odometry seq {seq}: pose {pose} is not finite")
        prev, r.odom_pose, r.odom_seq = r.odom_pose, pose, seq
        r.odom_stamps.append(stamp)
        r.odom_poses.append(pose)
        if prev is None:  # the reference of the increments
            self._ensure_config(rid, stamp)
            self.ingest.absorbed("ros2:odometry_reference")
            return True
        return self._send(rid, "control", {"stamp_ns": stamp, "seq": seq, "u": list(body_increment(prev, pose))}, stamp)

    def _twist(self, rid: str, msg: Any, stamp: int, seq: int) -> bool:
        u = [float(msg.twist.linear.x), float(msg.twist.angular.z)]
        return self._send(rid, "control", {"stamp_ns": stamp, "seq": seq, "u": u}, stamp)

    def _landmarks(self, rid: str, msg: Any, stamp: int, seq: int) -> bool:
        n = len(msg.ranges)
        ids, cov = msg.ids, msg.covariances
        if len(msg.bearings) != n or len(ids) not in (0, n) or len(cov) not in (0, 4 * n):
            return self._reject(rid, "ros2_shape", f"RangeBearingArray: {n} ranges, {len(msg.bearings)} bearings, "
                                f"{len(ids)} ids, {len(cov)} covariances; expected n, n, 0 or n, 0 or 4n")
        obs = []
        for i in range(n):
            o: dict[str, Any] = {"range_m": float(msg.ranges[i]), "bearing_rad": float(msg.bearings[i])}
            if len(ids) and int(ids[i]) != -1:
                o["landmark_id"] = int(ids[i])
            obs.append(o)
        return self._send(rid, "observations", {"stamp_ns": stamp, "seq": seq, "observations": obs}, stamp)

    def _truth(self, rid: str, msg: Any, stamp: int, seq: int) -> bool:
        x, y, th = _pose2(msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose)
        return self._send(rid, "truth", {"stamp_ns": stamp, "seq": seq, "x": x, "y": y, "theta": th}, stamp)
