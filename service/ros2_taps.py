"""ROS 2 output: a session tap per mapped robot publishes its estimate over rmw_zenoh (docs/ros2.md).

For each robot of the mapping (:class:`service.ros2_mapping.Ros2Mapping`), on topics relative
to its namespace unless absolute (defaults ``slam/pose``, ``slam/path``, ``slam/landmarks``, ``/tf``):
the pose (and the transform) after each update, as the session's own Zenoh pose, and the path and landmark markers at each map publication, plus the transform
``map -> <robot>/odom`` (from the estimate and the robot's odometry pose at the same stamp).
Each publisher has its rmw_zenoh liveliness token (``MP``) so ``ros2 topic list`` shows it, and
its samples carry the rmw_zenoh attachment (sequence number, source timestamp, gid).

The session calls the tap on its worker thread: the tap only enqueues; one publisher thread per
:class:`Ros2Publisher` builds, serialises (rosbags CDR) and puts. A full queue (``queue_size``)
drops the newest item (counted in :attr:`Ros2Publisher.dropped`); publishing errors are logged,
rate-limited, and counted in :attr:`Ros2Publisher.errors`.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import deque
from typing import Any, Callable

import numpy as np

from .options import RateLimitedLog
from .ros2_graph import DEFAULT_QOS, encode_attachment, entity_token, make_gid, topic_key
from .ros2_mapping import Ros2Mapping, topic_name
from .ros2_out_msgs import compose, inverse, markers_msg, path_msg, pose_with_covariance, tf_msg, types
from .ros2_types import MARKER_ARRAY, PATH, POSE_WITH_COVARIANCE_STAMPED, TF_MESSAGE, serialize, type_hash

__all__ = ["Ros2Publisher", "Ros2RobotTap", "OdomLookup"]

log = logging.getLogger(__name__)

OdomLookup = Callable[[str, int], "tuple[float, float, float] | None"]


class _Topic:
    """One rmw_zenoh publisher: a Zenoh publisher, its liveliness token, its sequence counter and gid."""

    def __init__(self, zs: Any, mapping: Ros2Mapping, node_id: int, entity_id: int, topic: str, typename: str) -> None:
        zid = str(zs.zid())
        h = type_hash(typename, mapping.distro)
        self.typename = typename
        self.key = topic_key(mapping.domain, topic, typename, h)
        self.pub = zs.declare_publisher(self.key)
        self.token = zs.liveliness().declare_token(entity_token(
            "MP", mapping.domain, zid, node_id, entity_id, "", mapping.node_name, topic, typename, h, DEFAULT_QOS,
        ))
        self.gid = make_gid(zid, entity_id)
        self.seq = 0

    def put(self, msg: Any, distro: str) -> None:
        self.seq += 1
        att = encode_attachment(self.seq, time.time_ns(), self.gid)
        self.pub.put(serialize(msg, self.typename, distro), attachment=att)

    def close(self) -> None:
        for x in (self.token, self.pub):
            try:
                x.undeclare()
            except Exception:  # noqa: BLE001 - the zenoh session may be closed already
                log.debug("ros2 outputs: undeclare failed", exc_info=True)


class Ros2Publisher:
    """The publisher thread and topics of every robot's ROS 2 outputs; :meth:`tap_factory` makes the taps."""

    def __init__(self, zenoh_session: Any, mapping: Ros2Mapping, odom_lookup: OdomLookup | None = None, *,
                 node_id: int = 0, first_entity_id: int = 100, queue_size: int = 1024) -> None:
        self.zenoh = zenoh_session
        self.mapping = mapping
        self.odom_lookup = odom_lookup
        self._types = types(mapping.distro)
        self._node_id = node_id
        self._next_entity = first_entity_id
        self._topics: dict[tuple[str, str], _Topic] = {}
        self._q: queue.Queue[tuple[Callable[..., None], tuple[Any, ...]] | None] = queue.Queue(queue_size)
        self._rlog = RateLimitedLog(log)
        self.dropped = 0
        self.errors = 0
        self.published = 0
        self._thread = threading.Thread(target=self._run, name="ros2-outputs", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ the session side
    def tap_factory(self, robot_id: str, config: Any) -> "Ros2RobotTap | None":
        """A tap for a robot of the mapping (None for any other robot)."""
        if robot_id not in self.mapping.robots:
            return None
        return Ros2RobotTap(self, robot_id)

    def submit(self, fn: Callable[..., None], *args: Any) -> None:
        try:
            self._q.put_nowait((fn, args))
        except queue.Full:
            self.dropped += 1
            self._rlog.warning("ros2_out_full", "ros2 outputs: queue full; dropping an output")

    # ------------------------------------------------------------------ the publisher thread
    def _run(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is None:
                    return
                fn, args = item
                fn(*args)
                self.published += 1
            except Exception:  # noqa: BLE001 - an output failure never stops the others
                self.errors += 1
                self._rlog.warning("ros2_out_error", "ros2 outputs: publishing failed", exc_info=True)
            finally:
                self._q.task_done()

    def wait_idle(self, timeout: float) -> bool:
        """Wait (bounded) until every queued output was published."""
        deadline = time.monotonic() + timeout
        while self._q.unfinished_tasks:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def _topic(self, robot_id: str, name: str, typename: str) -> _Topic | None:
        if not name:
            return None
        full = topic_name(self.mapping.namespace(robot_id), name)
        t = self._topics.get((full, typename))
        if t is None:
            t = _Topic(self.zenoh, self.mapping, self._node_id, self._next_entity, full, typename)
            self._next_entity += 1
            self._topics[(full, typename)] = t
        return t

    def publish_pose(self, robot_id: str, stamp_ns: int, data: bytes, x: float, y: float, theta: float) -> None:
        out = self.mapping.robots[robot_id].outputs
        map_frame, odom_frame, base_frame = self.mapping.frames(robot_id)
        t = self._topic(robot_id, out.pose, POSE_WITH_COVARIANCE_STAMPED)
        if t is not None:
            cov = json.loads(data).get("covariance")
            t.put(pose_with_covariance(self._types, stamp_ns, map_frame, x, y, theta, cov), self.mapping.distro)
        tf = self._topic(robot_id, out.tf, TF_MESSAGE)
        if tf is None:
            return
        robot = self.mapping.robots[robot_id]
        if robot.twist:  # no odometry frame of the robot's own: the service places base_link
            tf.put(tf_msg(self._types, stamp_ns, map_frame, base_frame, (x, y, theta)), self.mapping.distro)
            return
        odom = self.odom_lookup(robot_id, stamp_ns) if self.odom_lookup is not None else None
        if odom is not None:
            tf.put(tf_msg(self._types, stamp_ns, map_frame, odom_frame, compose((x, y, theta), inverse(odom))),
                   self.mapping.distro)

    def publish_map(self, robot_id: str, m: Any, path: Any, stamps: list[int]) -> None:
        out = self.mapping.robots[robot_id].outputs
        map_frame = out.map_frame
        lt = self._topic(robot_id, out.landmarks, MARKER_ARRAY)
        if lt is not None:
            lt.put(markers_msg(self._types, m.stamp_ns, map_frame, m.landmarks), self.mapping.distro)
        pt = self._topic(robot_id, out.path, PATH)
        if pt is not None and path is not None:
            poses = np.asarray(path, dtype=np.float64).reshape(-1, 3)[-out.path_max_poses:]
            st = stamps[-len(poses):] if stamps else []
            st = [0] * (len(poses) - len(st)) + list(st)
            pt.put(path_msg(self._types, m.stamp_ns, map_frame, poses, st), self.mapping.distro)

    def close(self, timeout: float = 5.0) -> None:
        """Publish what is queued (bounded by ``timeout``), then undeclare every publisher and token."""
        try:
            self._q.put(None, timeout=timeout)
        except queue.Full:
            log.warning("ros2 outputs: queue still full at close; outputs lost")
        self._thread.join(timeout)
        for t in self._topics.values():
            t.close()
        self._topics.clear()


class Ros2RobotTap:
    """The session tap of one robot: enqueues its pose, path and landmarks for :class:`Ros2Publisher`."""

    def __init__(self, publisher: Ros2Publisher, robot_id: str) -> None:
        self._p = publisher
        self.robot_id = robot_id
        self._epoch_stamps: deque[int] = deque(maxlen=publisher.mapping.robots[robot_id].outputs.path_max_poses)

    def write_input(self, msg: Any, raw: bytes | None = None) -> None:
        return None

    def write_estimate(self, stamp_ns: int, data: bytes, x: float, y: float, theta: float, *,
                       foxglove_pose: bool = True) -> None:
        self._p.submit(self._p.publish_pose, self.robot_id, stamp_ns, data, x, y, theta)

    def write_update(self, topic: str, stamp_ns: int, raw: bytes, data: bytes, x: float, y: float, theta: float,
                     foxglove_pose: bool = True) -> None:
        if topic.endswith("observations"):
            self._epoch_stamps.append(stamp_ns)
        self._p.submit(self._p.publish_pose, self.robot_id, stamp_ns, data, x, y, theta)

    def write_map(self, m: Any, path_poses: Any | None = None, *, data: bytes | None = None) -> None:
        path = None if path_poses is None else np.array(path_poses, dtype=np.float64)  # a copy: the session keeps its own
        self._p.submit(self._p.publish_map, self.robot_id, m, path, list(self._epoch_stamps))

    def close(self) -> None:
        return None
