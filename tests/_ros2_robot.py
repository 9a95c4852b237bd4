"""A ROS 2 robot for the tests, written without the service's ROS 2 code (service/ros2_*.py).

It plays the paper's simulated world (``clients.simulator``) as an rmw_zenoh node would: CDR by
rosbags' own type store (the standard Jazzy types plus ``sofastslam_msgs`` parsed from the
interface package's ``.msg`` file), RIHS01 hashes by rosbags, data keys
``<domain>/<topic>/<pkg>::msg::dds_::<Type>_/<hash>`` and the 33-byte attachment
(int64 sequence number, int64 source timestamp, 16-byte gid) by zenoh-ext's serializer, as
rmw_zenoh's design and attachment code lay them out.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
import zenoh.ext as zext
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from clients.simulator import SimConfig, simulate

MSG = Path(__file__).resolve().parents[1] / "service" / "ros2_msgs" / "sofastslam_msgs" / "msg" / "RangeBearingArray.msg"
T0_NS = 1_765_000_000 * 1_000_000_000  # a ROS-like wall-clock epoch for the stamps


def robot_typestore() -> Any:
    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg(MSG.read_text(), "sofastslam_msgs/msg/RangeBearingArray"))
    return ts


@dataclass
class World:
    """A short run: odometry poses (dead-reckoned from the noisy controls) and observation epochs."""

    odom_stamps: list[int]            # stamp of odometry pose k (k = 0 is the reference)
    odom_poses: np.ndarray            # (N+1, 3)
    epoch_stamps: list[int]
    epochs: list[tuple[np.ndarray, np.ndarray]]  # (z (k, 2) range/bearing, ids (k,))
    sigma_range_m: float
    sigma_bearing_rad: float
    max_range_m: float
    fov_rad: float


def short_world(n_controls: int = 160, seed: int = 7) -> World:
    """The first ``n_controls`` steps of the simulator's world (Bailey's configfile defaults)."""
    from estimators.models import bicycle

    _cfg, seq = simulate(SimConfig(seed=seed, loops=1))
    n = min(n_controls, seq.n_controls)
    dts = seq.dts()
    poses = [np.asarray(seq.initial_pose, dtype=np.float64)]
    for k in range(n):
        poses.append(bicycle(poses[-1], seq.controls[k], float(dts[k]), seq.motion_params))
    stamps = [T0_NS + int(seq.start_stamp_ns)] + [T0_NS + int(s) for s in seq.control_stamps_ns[:n]]
    last = int(seq.control_stamps_ns[n - 1])
    epochs, estamps = [], []
    for e in range(seq.n_epochs):
        if int(seq.epoch_stamps_ns[e]) > last:
            break
        z, ids = seq.epoch(e)
        epochs.append((np.array(z, dtype=np.float64), np.array(ids, dtype=np.int64)))
        estamps.append(T0_NS + int(seq.epoch_stamps_ns[e]))
    return World(stamps, np.array(poses), estamps, epochs, seq.sigma_range_m, seq.sigma_bearing_rad,
                 seq.max_range_m, seq.fov_rad)


class Ros2Robot:
    """Publishes Odometry and RangeBearingArray on ``/<ns>/odom`` and ``/<ns>/landmarks`` of ``domain``."""

    def __init__(self, zs: Any, namespace: str, domain: int = 0) -> None:
        self.ts = robot_typestore()
        self.zs = zs
        self.domain = domain
        self.ns = namespace.strip("/")
        self._pubs: dict[str, Any] = {}
        self._seq: dict[str, int] = {}
        self.gid = bytes(range(16))

    def key(self, topic: str, typename: str, type_hash: str | None = None) -> str:
        pkg, _, name = typename.split("/")
        h = type_hash or self.ts.hash_rihs01(typename)
        return f"{self.domain}/{self.ns}/{topic}/{pkg}::msg::dds_::{name}_/{h}"

    def put_raw(self, key: str, payload: bytes, seq: int | None = None, attachment: bytes | None = None) -> None:
        if attachment is None:
            s = self._seq.get(key, 0) + 1 if seq is None else seq
            self._seq[key] = s
            attachment = zext.z_serialize((zext.Int64(s), zext.Int64(time.time_ns()), self.gid)).to_bytes()
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.zs.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(payload, attachment=attachment)

    def _header(self, stamp_ns: int, frame: str) -> Any:
        T = self.ts.types
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame)

    def odometry(self, stamp_ns: int, x: float, y: float, th: float) -> bytes:
        T = self.ts.types
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(th / 2), w=math.cos(th / 2)),
        )
        zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        msg = T["nav_msgs/msg/Odometry"](
            header=self._header(stamp_ns, f"{self.ns}/odom"), child_frame_id=f"{self.ns}/base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)),
        )
        return bytes(self.ts.serialize_cdr(msg, "nav_msgs/msg/Odometry"))

    def landmarks(self, stamp_ns: int, z: np.ndarray, ids: np.ndarray) -> bytes:
        C = self.ts.types["sofastslam_msgs/msg/RangeBearingArray"]
        msg = C(header=self._header(stamp_ns, f"{self.ns}/base_link"), ranges=np.ascontiguousarray(z[:, 0]),
                bearings=np.ascontiguousarray(z[:, 1]), ids=ids.astype(np.int64), covariances=np.zeros(0))
        return bytes(self.ts.serialize_cdr(msg, "sofastslam_msgs/msg/RangeBearingArray"))

    def play(self, world: World) -> int:
        """Publish the world in stamp order (odometry before landmarks at a stamp); the number of samples."""
        items: list[tuple[int, int, int]] = [(s, 0, k) for k, s in enumerate(world.odom_stamps)]
        items += [(s, 1, e) for e, s in enumerate(world.epoch_stamps)]
        odom_key = self.key("odom", "nav_msgs/msg/Odometry")
        lm_key = self.key("landmarks", "sofastslam_msgs/msg/RangeBearingArray")
        for stamp, kind, i in sorted(items):
            if kind == 0:
                x, y, th = (float(v) for v in world.odom_poses[i])
                self.put_raw(odom_key, self.odometry(stamp, x, y, th))
            else:
                z, ids = world.epochs[i]
                self.put_raw(lm_key, self.landmarks(stamp, z, ids))
        return len(items)
