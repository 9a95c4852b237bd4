"""ROS 2 messages of a planar run, built as rosbags message objects (docs/rosbag2.md).

Every builder returns an instance of the type store's class (``service.ros2_types.msg_class``),
serialised by rosbags' CDR (``service.ros2_types.serialize``). Poses are planar: z = 0, the
heading is a rotation about z. Covariances of (x, y, yaw) go into the 6x6 ROS layout
(x, y, z, roll, pitch, yaw) at rows/columns 0, 1, 5.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.foxglove import ellipse_points
from service.ros2_types import (
    MARKER_ARRAY,
    ODOMETRY,
    PATH,
    POSE_STAMPED,
    POSE_WITH_COVARIANCE_STAMPED,
    RANGE_BEARING_ARRAY,
    TF_MESSAGE,
    msg_class,
)

__all__ = [
    "header",
    "quaternion",
    "odometry",
    "range_bearing_array",
    "pose_stamped",
    "pose_with_covariance",
    "path",
    "landmark_markers",
    "tf_message",
    "planar_cov6",
]

_POSE_INDEX = (0, 1, 5)  # x, y, yaw in the 6x6 (x, y, z, rot x, rot y, rot z) layout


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


def planar_cov6(cov3: NDArray[np.float64]) -> NDArray[np.float64]:
    """A (x, y, yaw) 3x3 covariance in the row-major 6x6 ROS layout (36,)."""
    out = np.zeros((6, 6))
    out[np.ix_(_POSE_INDEX, _POSE_INDEX)] = np.asarray(cov3, dtype=np.float64).reshape(3, 3)
    return out.reshape(36)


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


def pose_with_covariance(stamp_ns: int, pose: NDArray[np.float64], cov3: NDArray[np.float64], frame_id: str = "map") -> Any:
    """``geometry_msgs/PoseWithCovarianceStamped`` (a non-finite covariance is written as zeros: unknown)."""
    cov = np.asarray(cov3, dtype=np.float64)
    c6 = planar_cov6(cov) if np.all(np.isfinite(cov)) else np.zeros(36)
    return _m(POSE_WITH_COVARIANCE_STAMPED)(
        header=header(stamp_ns, frame_id),
        pose=_m("geometry_msgs/msg/PoseWithCovariance")(pose=_pose(*pose), covariance=c6),
    )


def path(stamp_ns: int, stamps_ns: NDArray[np.int64], poses: NDArray[np.float64], frame_id: str = "map") -> Any:
    """``nav_msgs/Path`` of ``poses`` (P, 3) at ``stamps_ns`` (P,)."""
    return _m(PATH)(
        header=header(stamp_ns, frame_id),
        poses=[pose_stamped(int(t), p, frame_id) for t, p in zip(stamps_ns.tolist(), poses)],
    )


def _color(r: float, g: float, b: float, a: float = 1.0) -> Any:
    return _m("std_msgs/msg/ColorRGBA")(r=r, g=g, b=b, a=a)


def _marker(stamp_ns: int, frame_id: str, ns: str, mid: int, mtype: int, action: int = 0, **kw: Any) -> Any:
    m = _m("visualization_msgs/msg/Marker")
    fields = {
        "header": header(stamp_ns, frame_id),
        "ns": ns,
        "id": int(mid),
        "type": mtype,
        "action": action,
        "pose": _pose(0.0, 0.0, 0.0),
        "scale": _vec(1.0, 1.0, 1.0),
        "color": _color(1.0, 1.0, 1.0),
        "lifetime": _m("builtin_interfaces/msg/Duration")(sec=0, nanosec=0),
        "frame_locked": False,
        "points": [],
        "colors": [],
        "texture_resource": "",
        "texture": _m("sensor_msgs/msg/CompressedImage")(
            header=header(0, ""), format="", data=np.zeros(0, dtype=np.uint8)
        ),
        "uv_coordinates": [],
        "text": "",
        "mesh_resource": "",
        "mesh_file": _m("visualization_msgs/msg/MeshFile")(filename="", data=np.zeros(0, dtype=np.uint8)),
        "mesh_use_embedded_materials": False,
    }
    fields.update(kw)
    return m(**fields)


def landmark_markers(
    stamp_ns: int,
    ids: NDArray[np.int64],
    means: NDArray[np.float64],
    covs: NDArray[np.float64],
    *,
    frame_id: str = "map",
    n_sigma: float = 2.0,
    sphere_m: float = 0.5,
) -> Any:
    """``visualization_msgs/MarkerArray``: DELETEALL, then a sphere and a closed ``n_sigma`` ellipse per landmark."""
    m = _m("visualization_msgs/msg/Marker")
    markers = [_marker(stamp_ns, frame_id, "", 0, 0, action=m.DELETEALL)]
    means = np.asarray(means, dtype=np.float64).reshape(-1, 2)
    if means.shape[0]:
        rings = ellipse_points(means, np.asarray(covs, dtype=np.float64).reshape(-1, 2, 2), n_sigma)
        for lid, (mx, my), ring in zip(np.asarray(ids).tolist(), means.tolist(), rings):
            markers.append(
                _marker(stamp_ns, frame_id, "landmarks", lid, m.SPHERE, pose=_pose(mx, my, 0.0),
                        scale=_vec(sphere_m, sphere_m, sphere_m), color=_color(0.1, 0.6, 1.0))
            )
            pts = [_vec(px, py, 0.0, "Point") for px, py in ring.tolist()]
            markers.append(
                _marker(stamp_ns, frame_id, "landmark_ellipses", lid, m.LINE_STRIP, scale=_vec(0.05, 0.0, 0.0),
                        color=_color(0.1, 0.6, 1.0, 0.8), points=pts + pts[:1])
            )
    return _m(MARKER_ARRAY)(markers=markers)


def tf_message(stamp_ns: int, parent: str, child: str, pose: NDArray[np.float64]) -> Any:
    """``tf2_msgs/TFMessage`` with one transform ``parent -> child`` (the child's pose in the parent frame)."""
    x, y, yaw = (float(v) for v in pose)
    t = _m("geometry_msgs/msg/TransformStamped")(
        header=header(stamp_ns, parent),
        child_frame_id=child,
        transform=_m("geometry_msgs/msg/Transform")(translation=_vec(x, y, 0.0), rotation=quaternion(yaw)),
    )
    return _m(TF_MESSAGE)(transforms=[t])
