"""The service's ROS 2 output messages, built as rosbags objects from its estimates (docs/ros2.md).

- ``geometry_msgs/msg/PoseWithCovarianceStamped``: the weighted-mean pose in the map frame; the
  service's 3x3 (x, y, theta) world-frame covariance fills rows/columns (x, y, yaw) = (0, 1, 5)
  of the 6x6 (x, y, z, roll, pitch, yaw) covariance; z, roll and pitch are unknown (-1 on the
  diagonal would mean "no pose", so they get a zero row and column instead);
- ``nav_msgs/msg/Path``: the best particle's path;
- ``visualization_msgs/msg/MarkerArray``: a DELETEALL marker, then per landmark a flat cylinder
  whose x/y scale and orientation are its 95 % covariance ellipse (diameters
  ``2 * sqrt(chi2(2, 0.95) * eigenvalue)``) and a text marker with its id;
- ``tf2_msgs/msg/TFMessage``: ``map -> <robot>/odom`` (or ``map -> <robot>/base_link`` for a robot
  without odometry).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from .ros2_types import (
    MARKER_ARRAY, PATH, POSE_WITH_COVARIANCE_STAMPED, TF_MESSAGE, msg_class,
)

__all__ = [
    "ELLIPSE_CHI2_95",
    "header",
    "pose_msg",
    "pose_with_covariance",
    "path_msg",
    "markers_msg",
    "tf_msg",
    "compose",
    "inverse",
]

ELLIPSE_CHI2_95 = 5.991464547107979
"""chi2.ppf(0.95, 2): the squared Mahalanobis radius of the 95 % ellipse."""


class _Types:
    """The rosbags classes of one distro (looked up once)."""

    def __init__(self, distro: str) -> None:
        g = lambda name: msg_class(name, distro)  # noqa: E731
        self.Time = g("builtin_interfaces/msg/Time")
        self.Duration = g("builtin_interfaces/msg/Duration")
        self.Header = g("std_msgs/msg/Header")
        self.ColorRGBA = g("std_msgs/msg/ColorRGBA")
        self.Point = g("geometry_msgs/msg/Point")
        self.Quaternion = g("geometry_msgs/msg/Quaternion")
        self.Vector3 = g("geometry_msgs/msg/Vector3")
        self.Pose = g("geometry_msgs/msg/Pose")
        self.PoseStamped = g("geometry_msgs/msg/PoseStamped")
        self.PoseWithCovariance = g("geometry_msgs/msg/PoseWithCovariance")
        self.PoseWithCovarianceStamped = g(POSE_WITH_COVARIANCE_STAMPED)
        self.Path = g(PATH)
        self.Marker = g("visualization_msgs/msg/Marker")
        self.MarkerArray = g(MARKER_ARRAY)
        self.MeshFile = g("visualization_msgs/msg/MeshFile")
        self.CompressedImage = g("sensor_msgs/msg/CompressedImage")
        self.Transform = g("geometry_msgs/msg/Transform")
        self.TransformStamped = g("geometry_msgs/msg/TransformStamped")
        self.TFMessage = g(TF_MESSAGE)


_TYPES: dict[str, _Types] = {}


def types(distro: str) -> _Types:
    t = _TYPES.get(distro)
    if t is None:
        t = _TYPES[distro] = _Types(distro)
    return t


def header(t: _Types, stamp_ns: int, frame_id: str) -> Any:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return t.Header(stamp=t.Time(sec=sec, nanosec=nsec), frame_id=frame_id)


def _quat(t: _Types, yaw: float) -> Any:
    return t.Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))


def pose_msg(t: _Types, x: float, y: float, theta: float) -> Any:
    return t.Pose(position=t.Point(x=float(x), y=float(y), z=0.0), orientation=_quat(t, float(theta)))


def compose(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """SE(2) ``a * b``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], math.remainder(a[2] + b[2], 2 * math.pi))


def inverse(a: Sequence[float]) -> tuple[float, float, float]:
    """SE(2) ``a^-1``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2])


def pose_with_covariance(t: _Types, stamp_ns: int, frame: str, x: float, y: float, theta: float,
                         cov3: Sequence[float] | None) -> Any:
    cov = np.zeros(36, dtype=np.float64)
    if cov3 is not None:
        c = np.asarray(cov3, dtype=np.float64).reshape(3, 3)
        idx = (0, 1, 5)
        for i in range(3):
            for j in range(3):
                cov[6 * idx[i] + idx[j]] = c[i, j]
    return t.PoseWithCovarianceStamped(
        header=header(t, stamp_ns, frame),
        pose=t.PoseWithCovariance(pose=pose_msg(t, x, y, theta), covariance=cov),
    )


def path_msg(t: _Types, stamp_ns: int, frame: str, poses: np.ndarray, stamps: Sequence[int]) -> Any:
    """``poses`` (N, 3); ``stamps`` one per pose (0 where unknown: then ``stamp_ns``)."""
    out = []
    for (x, y, th), s in zip(np.asarray(poses, dtype=np.float64).reshape(-1, 3), stamps):
        out.append(t.PoseStamped(header=header(t, int(s) or stamp_ns, frame), pose=pose_msg(t, x, y, th)))
    return t.Path(header=header(t, stamp_ns, frame), poses=out)


def _marker(t: _Types, hdr: Any, ns: str, mid: int, kind: int, action: int, pose: Any, scale: tuple[float, float, float],
            color: tuple[float, float, float, float], text: str = "") -> Any:
    return t.Marker(
        header=hdr, ns=ns, id=mid, type=kind, action=action, pose=pose,
        scale=t.Vector3(x=scale[0], y=scale[1], z=scale[2]),
        color=t.ColorRGBA(r=color[0], g=color[1], b=color[2], a=color[3]),
        lifetime=t.Duration(sec=0, nanosec=0), frame_locked=False,
        points=[], colors=[], texture_resource="",
        texture=t.CompressedImage(header=hdr, format="", data=np.zeros(0, dtype=np.uint8)),
        uv_coordinates=[], text=text, mesh_resource="",
        mesh_file=t.MeshFile(filename="", data=np.zeros(0, dtype=np.uint8)),
        mesh_use_embedded_materials=False,
    )


def ellipse(cov2: Sequence[float]) -> tuple[float, float, float]:
    """(major diameter, minor diameter, angle of the major axis) of a 2x2 covariance's 95 % ellipse."""
    c = np.asarray(cov2, dtype=np.float64).reshape(2, 2)
    c = 0.5 * (c + c.T)
    w, v = np.linalg.eigh(c)
    w = np.clip(w, 0.0, None)
    k = 2.0 * math.sqrt(ELLIPSE_CHI2_95)
    return k * math.sqrt(w[1]), k * math.sqrt(w[0]), math.atan2(v[1, 1], v[0, 1])


def markers_msg(t: _Types, stamp_ns: int, frame: str, landmarks: Sequence[Any]) -> Any:
    """A DELETEALL, then an ellipse (cylinder) and an id label per landmark (``id, x, y, covariance``)."""
    hdr = header(t, stamp_ns, frame)
    M = t.Marker
    ident = pose_msg(t, 0.0, 0.0, 0.0)
    out = [_marker(t, hdr, "", 0, M.CUBE, M.DELETEALL, ident, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 0.0))]
    for lm in landmarks:
        major, minor, ang = ellipse(lm.covariance)
        pose = pose_msg(t, lm.x, lm.y, ang)
        out.append(_marker(t, hdr, "landmarks", int(lm.id), M.CYLINDER, M.ADD, pose,
                           (max(major, 1e-3), max(minor, 1e-3), 0.02), (0.1, 0.6, 1.0, 0.6)))
        out.append(_marker(t, hdr, "landmark_ids", int(lm.id), M.TEXT_VIEW_FACING, M.ADD,
                           pose_msg(t, lm.x, lm.y, 0.0), (0.0, 0.0, 0.5), (1.0, 1.0, 1.0, 1.0), str(lm.id)))
    return t.MarkerArray(markers=out)


def tf_msg(t: _Types, stamp_ns: int, parent: str, child: str, pose: Sequence[float]) -> Any:
    x, y, th = pose
    tr = t.Transform(translation=t.Vector3(x=float(x), y=float(y), z=0.0), rotation=_quat(t, float(th)))
    return t.TFMessage(transforms=[t.TransformStamped(header=header(t, stamp_ns, parent), child_frame_id=child, transform=tr)])
