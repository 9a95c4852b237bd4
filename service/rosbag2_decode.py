"""ROS 2 messages of a bag to numbers: the decoding half of "ROS 2 bags are logs" (docs/rosbag2.md).

Decoding is done by ``rosbags`` (its CDR deserialiser and type store, no hand-written CDR):

- :func:`check_connection` verifies a topic before any of its messages is read: the type is
  one of those expected for its role, the serialisation is ``cdr``, and when the bag carries
  the type's definition (MCAP schemas, rosbag2 ``metadata.yaml``) its RIHS01 hash, computed by
  rosbags from that definition, equals the hash of the type this project knows;
- :func:`odometry_pose`, :func:`pose_stamped`, :func:`range_bearing` turn one deserialised
  message into plain numbers and check them (finite, unit quaternion, matching lengths).

Every rejection is a :class:`BagError` naming the topic, the message and what was expected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from .ros2_geometry import header_stamp_ns, planar_yaw
from .ros2_types import ODOMETRY, POSE_STAMPED, RANGE_BEARING_ARRAY, typestore

__all__ = [
    "ODOMETRY",
    "POSE_STAMPED",
    "RANGE_BEARING",
    "ROLE_TYPES",
    "BagError",
    "StampedPose",
    "RangeBearing",
    "check_connection",
    "deserialize",
    "odometry_pose",
    "pose_stamped",
    "range_bearing",
    "stamp_ns",
    "yaw_of",
]

RANGE_BEARING = RANGE_BEARING_ARRAY

#: the message types accepted for each mapped topic
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "odom": (ODOMETRY,),
    "landmarks": (RANGE_BEARING,),
    "truth": (ODOMETRY, POSE_STAMPED),
}


class BagError(ValueError):
    """A ROS 2 bag is not a log this project can read; the text says what was expected."""


@dataclass(frozen=True)
class StampedPose:
    """A planar pose from a ROS 2 message: ``header.stamp`` in ns, x, y, yaw and the twist's variances."""

    stamp_ns: int
    x: float
    y: float
    yaw: float
    twist_var: tuple[float, float, float] | None = None  # (vx, vy, wz) variances; None when unknown (all zero)


@dataclass(frozen=True)
class RangeBearing:
    """One RangeBearingArray: its stamp, ranges (m), bearings (rad), ids (-1: unknown) and 2x2 covariances."""

    stamp_ns: int
    ranges: NDArray[np.float64]
    bearings: NDArray[np.float64]
    ids: NDArray[np.int64]
    covariances: NDArray[np.float64] | None  # (n, 2, 2), None when the message has none


def deserialize(data: bytes | memoryview, msgtype: str, where: str, ts: Typestore | None = None) -> Any:
    """``msgtype`` decoded from CDR ``data`` by rosbags; a :class:`BagError` naming ``where`` if it is malformed."""
    ts = ts or typestore()
    try:
        return ts.deserialize_cdr(data, msgtype)
    except Exception as exc:  # rosbags raises SerdeError, struct.error, ... on malformed input
        raise BagError(f"{where}: malformed CDR, expected a {msgtype} message ({exc})") from None


def _bag_hash(msgtype: str, definition: str, fmt: str) -> str:
    """RIHS01 hash of ``msgtype`` as defined in the bag (``fmt``: "msg" or "idl"), computed by rosbags."""
    scratch = get_typestore(Stores.EMPTY)
    if fmt == "idl":
        types = get_types_from_idl(definition)
    else:
        types = get_types_from_msg(definition, msgtype)
    scratch.register(types)
    return scratch.hash_rihs01(msgtype)


def check_connection(
    role: str,
    topic: str,
    msgtype: str,
    *,
    serialization: str = "cdr",
    definition: str | None = None,
    definition_format: str = "msg",
    digest: str | None = None,
    ts: Typestore | None = None,
) -> None:
    """Raise :class:`BagError` unless ``topic`` (mapped to ``role``) can be decoded as this project expects.

    ``definition``: the type's definition as the bag stores it (concatenated ``.msg`` text with
    ``MSG:`` sections, or IDL); ``digest``: a RIHS01 hash the bag declares. Either, when given,
    must match the hash of this project's definition of ``msgtype``.
    """
    ts = ts or typestore()
    allowed = ROLE_TYPES[role]
    if msgtype not in allowed:
        raise BagError(f"topic {topic} ({role}) has type {msgtype}; expected {' or '.join(allowed)}")
    if serialization != "cdr":
        raise BagError(f"topic {topic} is serialised as {serialization!r}; expected 'cdr'")
    ours = ts.hash_rihs01(msgtype)
    if definition:
        try:
            theirs = _bag_hash(msgtype, definition, definition_format)
        except Exception as exc:  # a definition rosbags cannot parse
            raise BagError(f"topic {topic}: the bag's definition of {msgtype} cannot be parsed ({exc}); expected {ours}") from None
        if theirs != ours:
            raise BagError(
                f"topic {topic}: the bag defines {msgtype} differently ({theirs}); expected {ours} "
                "(docs/rosbag2.md, the interface package service/ros2_msgs/sofastslam_msgs)"
            )
    if digest and digest.startswith("RIHS01_") and digest != ours:
        raise BagError(f"topic {topic}: the bag declares {msgtype} with type hash {digest}; expected {ours}")


def stamp_ns(header: Any, where: str) -> int:
    """``header.stamp`` as nanoseconds (non-negative; service/ros2_geometry.py)."""
    try:
        return header_stamp_ns(header)
    except ValueError as exc:
        raise BagError(f"{where}: {exc}") from None


def yaw_of(q: Any, where: str, *, unknown_ok: bool = False) -> float:
    """Yaw of a geometry_msgs/Quaternion, which must be finite and of unit norm (service/ros2_geometry.py);
    with ``unknown_ok`` the all-zero quaternion means "no heading" (NaN)."""
    try:
        return planar_yaw(q, unknown_ok=unknown_ok)
    except ValueError as exc:
        raise BagError(f"{where}: {exc}") from None


def _xy(p: Any, where: str) -> tuple[float, float]:
    x, y = float(p.x), float(p.y)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise BagError(f"{where}: position ({x}, {y}); expected finite numbers")
    return x, y


def odometry_pose(msg: Any, where: str, *, unknown_heading_ok: bool = False) -> StampedPose:
    """A nav_msgs/Odometry's stamp, planar pose and twist variances (vx, vy, wz)."""
    x, y = _xy(msg.pose.pose.position, where)
    cov = np.asarray(msg.twist.covariance, dtype=np.float64)
    var: tuple[float, float, float] | None = None
    if cov.shape == (36,) and np.all(np.isfinite(cov)) and np.any(cov != 0) and cov[0] >= 0:
        diag = (float(cov[0]), float(cov[7]), float(cov[35]))
        if min(diag) < 0:
            raise BagError(f"{where}: twist covariance diagonal {diag}; expected non-negative variances")
        var = diag
    yaw = yaw_of(msg.pose.pose.orientation, where, unknown_ok=unknown_heading_ok)
    return StampedPose(stamp_ns(msg.header, where), x, y, yaw, var)


def pose_stamped(msg: Any, where: str, *, unknown_heading_ok: bool = False) -> StampedPose:
    """A geometry_msgs/PoseStamped's stamp and planar pose."""
    x, y = _xy(msg.pose.position, where)
    yaw = yaw_of(msg.pose.orientation, where, unknown_ok=unknown_heading_ok)
    return StampedPose(stamp_ns(msg.header, where), x, y, yaw)


_NO_IDS = np.zeros(0, dtype=np.int64)
_NO_FLOATS = np.zeros(0, dtype=np.float64)


def range_bearing(msg: Any, where: str) -> RangeBearing:
    """A sofastslam_msgs/RangeBearingArray's observations, checked (docs/rosbag2.md)."""
    r = np.asarray(msg.ranges, dtype=np.float64).reshape(-1)
    b = np.asarray(msg.bearings, dtype=np.float64).reshape(-1)
    ids = np.asarray(msg.ids, dtype=np.int64).reshape(-1)
    cov = np.asarray(msg.covariances, dtype=np.float64).reshape(-1)
    n = r.shape[0]
    if b.shape[0] != n:
        raise BagError(f"{where}: {n} ranges and {b.shape[0]} bearings; expected one bearing per range")
    if ids.shape[0] not in (0, n):
        raise BagError(f"{where}: {ids.shape[0]} ids for {n} observations; expected none or one per observation")
    if cov.shape[0] not in (0, 4 * n):
        raise BagError(f"{where}: {cov.shape[0]} covariance numbers for {n} observations; expected none or 4 per observation")
    stamp = stamp_ns(msg.header, where)
    if n == 0:  # an epoch without detections: nothing else to check
        return RangeBearing(stamp, _NO_FLOATS, _NO_FLOATS, _NO_IDS, None)
    if not (np.isfinite(r).all() and (r >= 0).all() and np.isfinite(b).all()):
        raise BagError(f"{where}: ranges {r.tolist()[:8]}, bearings {b.tolist()[:8]}; expected finite ranges >= 0 and finite bearings")
    if ids.shape[0] == 0:
        ids = np.full(n, -1, dtype=np.int64)
    covs: NDArray[np.float64] | None = None
    if cov.shape[0]:
        covs = cov.reshape(n, 2, 2)
        d = np.diagonal(covs, axis1=1, axis2=2)
        if not (np.isfinite(cov).all() and (d >= 0).all()):
            raise BagError(f"{where}: covariances with negative or non-finite variances; expected 2x2 covariances (range, bearing)")
        if not d.any():
            covs = None
    return RangeBearing(stamp, r, b, ids, covs)
