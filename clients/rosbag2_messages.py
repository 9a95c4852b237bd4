"""ROS 2 input messages of a planar run (odometry, landmarks, truth), built as rosbags objects (docs/rosbag2.md).

The outputs (pose, path, landmark markers, /tf) are built by the live ROS 2 output's builders
(``service/ros2_out_msgs.py``), so an exported bag shows what a live ROS 2 peer sees. Every builder
returns an instance of the type store's class (``service.ros2_types.msg_class``), serialised by
rosbags' CDR. Poses are planar: z = 0, the heading a rotation about z.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.ros2_types import ODOMETRY, POSE_STAMPED, RANGE_BEARING_ARRAY, msg_class

__all__ = ["header", "quaternion", "odometry", "range_bearing_array", "pose_stamped"]


@functools.lru_cache(maxsize=None)
def _m(name: str) -> Any:
    return msg_class(name)


def header(stamp_ns: int, frame_id: str) -> Any:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return _m("std_msgs/msg/Header")(stamp=_m("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec), frame_id=frame_id)


def quaternion(yaw: float) -> Any:
    """A rotation of ``yaw`` about z; a NaN yaw (unknown heading) gives the all-zero quaternion."""
    if math.isnan(yaw):
        return _m("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=0.0, w=0.0)
    return _m("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))


def _vec(x: float = 0.0, y: float = 0.0, z: float = 0.0, kind: str = "Vector3") -> Any:
    return _m(f"geometry_msgs/msg/{kind}")(x=float(x), y=float(y), z=float(z))


def _pose(x: float, y: float, yaw: float) -> Any:
    return _m("geometry_msgs/msg/Pose")(position=_vec(x, y, 0.0, "Point"), orientation=quaternion(yaw))


def odometry(
    stamp_ns: int,
    pose: NDArray[np.float64],
    twist: NDArray[np.float64],
    twist_var: NDArray[np.float64] | None,
    *,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
) -> Any:
    """``nav_msgs/Odometry``: pose (x, y, yaw) in ``frame_id``, body twist (vx, vy, wz) with its variances."""
    tcov = np.zeros((6, 6))
    if twist_var is not None:
        tcov[0, 0], tcov[1, 1], tcov[5, 5] = (float(v) for v in twist_var)
    return _m(ODOMETRY)(
        header=header(stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=_m("geometry_msgs/msg/PoseWithCovariance")(pose=_pose(*pose), covariance=np.zeros(36)),
        twist=_m("geometry_msgs/msg/TwistWithCovariance")(
            twist=_m("geometry_msgs/msg/Twist")(linear=_vec(twist[0], twist[1]), angular=_vec(0.0, 0.0, twist[2])),
            covariance=tcov.reshape(36),
        ),
    )


def range_bearing_array(
    stamp_ns: int, z: NDArray[np.float64], ids: NDArray[np.int64] | None, sigma_range_m: float, sigma_bearing_rad: float,
    *, frame_id: str = "base_link",
) -> Any:
    """``sofastslam_msgs/RangeBearingArray``: one epoch; ``ids`` None for no ids; the sensor model as covariances."""
    n = z.shape[0]
    cov = np.zeros((n, 2, 2))
    cov[:, 0, 0] = sigma_range_m**2
    cov[:, 1, 1] = sigma_bearing_rad**2
    return _m(RANGE_BEARING_ARRAY)(
        header=header(stamp_ns, frame_id),
        ranges=np.ascontiguousarray(z[:, 0], dtype=np.float64),
        bearings=np.ascontiguousarray(z[:, 1], dtype=np.float64),
        ids=np.zeros(0, dtype=np.int64) if ids is None else np.ascontiguousarray(ids, dtype=np.int64),
        covariances=cov.reshape(-1),
    )


def pose_stamped(stamp_ns: int, pose: NDArray[np.float64], frame_id: str = "map") -> Any:
    return _m(POSE_STAMPED)(header=header(stamp_ns, frame_id), pose=_pose(*pose))
