"""Planar geometry of ROS 2 messages, shared by the live decoder (service/ros2_ingest.py) and the bag
reader (service/rosbag2_decode.py): a ``std_msgs/Header`` stamp in nanoseconds and the yaw of a
``geometry_msgs/Quaternion`` (docs/ros2.md, docs/rosbag2.md). Both raise ``ValueError`` naming what
was expected; the callers turn it into their own counted rejection or ``BagError``."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["QUATERNION_NORM_TOL", "header_stamp_ns", "planar_yaw"]

QUATERNION_NORM_TOL = 1e-3  #: |norm - 1| accepted for an orientation (float32 writers round to ~1e-7)


def header_stamp_ns(header: Any) -> int:
    """``header.stamp`` (``builtin_interfaces/Time``) as non-negative integer nanoseconds."""
    sec, nsec = int(header.stamp.sec), int(header.stamp.nanosec)
    if sec < 0 or not 0 <= nsec < 1_000_000_000:
        raise ValueError(f"header.stamp {sec} s {nsec} ns; expected sec >= 0 and 0 <= nanosec < 1e9")
    return sec * 1_000_000_000 + nsec


def planar_yaw(q: Any, *, unknown_ok: bool = False) -> float:
    """The yaw [rad] (rotation about z) of a finite unit quaternion ``q`` (fields x, y, z, w).

    With ``unknown_ok`` the all-zero quaternion means "no heading" and gives NaN (the bag exporter
    writes a truth pose without a heading that way).
    """
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    if unknown_ok and x == y == z == w == 0.0:
        return math.nan
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or abs(norm - 1.0) > QUATERNION_NORM_TOL:
        raise ValueError(f"orientation ({x}, {y}, {z}, {w}) has norm {norm}; expected a unit quaternion")
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
