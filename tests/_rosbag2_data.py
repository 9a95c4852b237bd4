"""Small runs and hand-built ROS 2 bags for the rosbag2 tests (tests/test_rosbag2*.py).

The hand-built bags are written with rosbags' writer and message classes directly (not by
``clients/rosbag2_export.py``), so the importer is also checked against bags it did not write.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from estimators.models import observe, odometry
from estimators.sequence import Sequence
from service.mcaplog import sequence_fields
from service.messages import Odometry, RunConfig, SensorModel

DT_NS = 100_000_000
START_NS = 1_700_000_000_123_456_789  # a realistic epoch stamp: nanoseconds must survive exactly
T0_NS = 50 * 10**9  # the hand-built bags start here


def odometry_run(n_controls: int = 120, observe_every: int = 4, has_ids: bool = True, seed: int = 5) -> tuple[RunConfig, Sequence]:
    """An ``odometry``-model run: noisy increments, truth at every control, 12 landmarks, a true map."""
    rng = np.random.default_rng(seed)
    landmarks = np.column_stack([rng.uniform(-15, 15, 12), rng.uniform(-5, 25, 12)])
    ids_all = np.arange(100, 112, dtype=np.int64)
    u_true = np.column_stack([np.full(n_controls, 0.3), np.full(n_controls, 0.01), np.full(n_controls, 0.05)])
    cn = np.array([0.02, 0.01, 0.004])
    controls = u_true + rng.normal(size=u_true.shape) * cn
    pose = np.array([1.5, -2.0, 0.3])
    truth = np.empty((n_controls, 3))
    stamps = START_NS + DT_NS * np.arange(1, n_controls + 1, dtype=np.int64)
    epochs, offsets, zs, ids = [], [0], [], []
    for i in range(n_controls):
        pose = odometry(pose, u_true[i])
        truth[i] = pose
        if (i + 1) % observe_every == 0:
            z = observe(pose, landmarks)
            near = np.flatnonzero(z[:, 0] < 20.0)
            zs.append(z[near] + rng.normal(size=(near.size, 2)) * [0.1, 0.02])
            ids.append(ids_all[near])
            epochs.append(stamps[i])
            offsets.append(offsets[-1] + near.size)
    cfg = RunConfig(
        robot_id="bagbot",
        motion_model=Odometry(),
        control_noise=cn.tolist(),
        sensor=SensorModel(sigma_range_m=0.1, sigma_bearing_rad=0.02, max_range_m=20.0, fov_rad=2 * math.pi),
        observations_have_ids=has_ids,
        start_stamp_ns=int(START_NS),
        initial_pose=(1.5, -2.0, 0.3),
        seed=7,
        source="test:rosbag2",
    )
    z = np.concatenate(zs)
    obs_ids = np.concatenate(ids) if has_ids else np.full(z.shape[0], -1, dtype=np.int64)
    seq = Sequence(
        **sequence_fields(cfg),
        control_stamps_ns=stamps,
        controls=controls,
        epoch_stamps_ns=np.array(epochs, dtype=np.int64),
        obs_offsets=np.array(offsets, dtype=np.int64),
        obs_z=z,
        obs_ids=obs_ids,
        truth_stamps_ns=stamps.copy(),
        truth_poses=truth,
        true_landmark_ids=ids_all,
        true_landmarks=landmarks,
    )
    return cfg, seq


# -- hand-built bags ---------------------------------------------------------------------------
def ts() -> Any:
    from service.ros2_types import typestore

    return typestore()


def header(stamp_ns: int, frame: str) -> Any:
    t = ts().types
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame)


def quat(yaw: float) -> Any:
    return ts().types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def odom_msg(stamp_ns: int, x: float, y: float, yaw: float, twist_var: tuple[float, float, float] = (0.0, 0.0, 0.0), q: Any = None) -> Any:
    t = ts().types
    tcov = np.zeros(36)
    tcov[0], tcov[7], tcov[35] = twist_var
    v3 = t["geometry_msgs/msg/Vector3"]
    return t["nav_msgs/msg/Odometry"](
        header=header(stamp_ns, "odom"),
        child_frame_id="base_link",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=q or quat(yaw)),
            covariance=np.zeros(36),
        ),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=v3(x=0.0, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0)),
            covariance=tcov,
        ),
    )


def pose_msg(stamp_ns: int, x: float, y: float, yaw: float) -> Any:
    t = ts().types
    return t["geometry_msgs/msg/PoseStamped"](
        header=header(stamp_ns, "map"),
        pose=t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=quat(yaw)),
    )


def rb_msg(stamp_ns: int, ranges: list[float], bearings: list[float], ids: list[int] | None = None, covs: list[float] | None = None) -> Any:
    return ts().types["sofastslam_msgs/msg/RangeBearingArray"](
        header=header(stamp_ns, "base_link"),
        ranges=np.array(ranges, dtype=np.float64),
        bearings=np.array(bearings, dtype=np.float64),
        ids=np.array(ids or [], dtype=np.int64),
        covariances=np.array(covs or [], dtype=np.float64),
    )


def write_bag(path: Path, messages: list[tuple[str, str, int, Any]], *, storage: str = "mcap") -> Path:
    """A bag folder of ``(topic, type, log time, message or bytes)``; bytes are written as they are."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns: dict[str, Any] = {}
        for topic, typ, stamp, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts())
            data = msg if isinstance(msg, (bytes, bytearray)) else bytes(ts().serialize_cdr(msg, typ))
            w.write(conns[topic], stamp, data)
    return path


def mcap_of(bag: Path) -> Path:
    """The one ``.mcap`` file of a bag folder."""
    (f,) = sorted(bag.glob("*.mcap"))
    return f
