"""A sofastslam log (and a filter's estimates) as a ROS 2 bag: ``sofastslam export LOG --rosbag2 DIR`` (docs/rosbag2.md).

The bag is written by rosbags' writer (metadata.yaml + one ``.mcap`` file with ``ros2msg``
schemas and CDR messages, or sqlite3), so ``ros2 bag play``, RViz and Foxglove read it:

inputs: ``/odom`` (``nav_msgs/Odometry``: the controls integrated from the initial pose, one
message at the start and one per control; body twist = increment / dt, its variances those of
the increment / dt^2), ``/landmarks`` (``sofastslam_msgs/RangeBearingArray`` per epoch, the
sensor model as covariances), ``/truth`` (``geometry_msgs/PoseStamped`` in ``map``; a truth pose
without heading has the all-zero quaternion); outputs (with estimates): ``/slam/pose``
(``geometry_msgs/PoseWithCovarianceStamped`` per epoch), ``/slam/path`` (``nav_msgs/Path`` of the
pose after every control, once at the end), ``/slam/landmarks`` (``visualization_msgs/MarkerArray``:
the final map, 95 % ellipses and ids), ``/tf`` (``odom -> base_link`` per odometry message,
``map -> odom`` per epoch). The run config and the true map go into the bag's ``custom_data``
(``sofastslam.run_config``, ``sofastslam.true_map``), so ``import rosbag2`` gives the run back.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.sequence import Sequence
from service.messages import RunConfig, TrueLandmark, TrueMap
from service import ros2_out_msgs as out_msgs
from service.ros2_types import DEFAULT_DISTRO, MARKER_ARRAY, ODOMETRY, PATH, POSE_STAMPED, POSE_WITH_COVARIANCE_STAMPED
from service.ros2_types import RANGE_BEARING_ARRAY, TF_MESSAGE, serialize, typestore
from service.rosbag2_log import CUSTOM_KEY, TRUE_MAP_KEY

from . import rosbag2_messages as rm

__all__ = ["Frames", "Estimates", "filter_estimates", "recorded_estimates", "increment_variances", "write_bag"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Frames:
    """Frame ids (REP 105)."""

    map: str = "map"
    odom: str = "odom"
    base: str = "base_link"


@dataclass(frozen=True)
class Estimates:
    """A filter's estimates to export: per epoch (mean, covariance), per control (mean), the final map."""

    name: str
    epoch_stamps_ns: NDArray[np.int64]
    epoch_means: NDArray[np.float64]  # (E, 3)
    epoch_covs: NDArray[np.float64]  # (E, 3, 3)
    control_stamps_ns: NDArray[np.int64]
    control_means: NDArray[np.float64]  # (N, 3)
    landmark_ids: NDArray[np.int64]
    landmarks: NDArray[np.float64]  # (L, 2)
    landmark_covs: NDArray[np.float64]  # (L, 2, 2)


def filter_estimates(seq: Sequence, estimator: str, particles: int, seed: int) -> Estimates:
    """Run ``estimator`` over ``seq`` as ``sofastslam run`` does and keep what the bag shows."""
    from service.scoring import run_filter_with_moments

    fr = run_filter_with_moments(seq, estimator, particles, seed)
    final = fr.run.final
    return Estimates(
        name=estimator,
        epoch_stamps_ns=seq.epoch_stamps_ns,
        epoch_means=fr.epoch_pose_means,
        epoch_covs=fr.epoch_pose_covs,
        control_stamps_ns=seq.control_stamps_ns,
        control_means=fr.run.mean_poses,
        landmark_ids=np.asarray(final.landmark_ids, dtype=np.int64),
        landmarks=np.asarray(final.landmarks, dtype=np.float64).reshape(-1, 2),
        landmark_covs=np.asarray(final.landmark_covs, dtype=np.float64).reshape(-1, 2, 2),
    )


def recorded_estimates(path: str | Path) -> Estimates | None:
    """The estimates a service recording holds (``/slam/estimate``, the last ``/slam/map``), or None without them."""
    from mcap.reader import make_reader

    from service.messages_out import MapEstimate, PoseEstimate

    epochs: list[tuple[int, list[float], Any]] = []
    controls: list[tuple[int, list[float]]] = []
    last_map: MapEstimate | None = None
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=["/slam/estimate", "/slam/map"], log_time_order=True):
            if channel.topic == "/slam/map":
                last_map = MapEstimate.from_json(message.data)
                continue
            pe = PoseEstimate.from_json(message.data)
            if pe.trigger == "observations":
                epochs.append((pe.stamp_ns, [pe.x, pe.y, pe.theta], pe.covariance))
            elif pe.trigger == "control":
                controls.append((pe.stamp_ns, [pe.x, pe.y, pe.theta]))
    if not epochs and not controls:
        return None
    lms = last_map.landmarks if last_map is not None else []
    return Estimates(
        name="recording",
        epoch_stamps_ns=np.array([t for t, _, _ in epochs], dtype=np.int64),
        epoch_means=np.array([m for _, m, _ in epochs], dtype=np.float64).reshape(-1, 3),
        epoch_covs=np.array([np.full(9, np.nan) if c is None else c for _, _, c in epochs], dtype=np.float64).reshape(-1, 3, 3),
        control_stamps_ns=np.array([t for t, _ in controls], dtype=np.int64),
        control_means=np.array([m for _, m in controls], dtype=np.float64).reshape(-1, 3),
        landmark_ids=np.array([lm.id for lm in lms], dtype=np.int64),
        landmarks=np.array([[lm.x, lm.y] for lm in lms], dtype=np.float64).reshape(-1, 2),
        landmark_covs=np.array([lm.covariance for lm in lms], dtype=np.float64).reshape(-1, 2, 2),
    )


def increment_variances(seq: Sequence, increments: NDArray[np.float64]) -> NDArray[np.float64]:
    """Variances (N, 3) of each control's body-frame increment (dx, dy, dtheta) under the control noise.

    The ``odometry`` model's controls are the increments (variances: the noise squared); other
    models propagate the noise to first order through ``f(0, u, dt)`` (central differences).
    """
    cn2 = np.asarray(seq.control_noise, dtype=np.float64) ** 2
    if seq.motion_model == "odometry":
        return np.broadcast_to(cn2, increments.shape).copy()
    from estimators.models import motion

    u = seq.controls
    dts = seq.dts()  # element-wise models: the stamps' intervals broadcast like the controls
    zero = np.zeros((u.shape[0], 3))
    out = np.zeros((u.shape[0], 3))
    for j in range(u.shape[1]):
        h = 1e-6 * np.maximum(1.0, np.abs(u[:, j]))
        up, dn = u.copy(), u.copy()
        up[:, j] += h
        dn[:, j] -= h
        col = motion(seq.motion_model, zero, up, dts, seq.motion_params) - motion(seq.motion_model, zero, dn, dts, seq.motion_params)
        col[:, 2] = np.arctan2(np.sin(col[:, 2]), np.cos(col[:, 2]))
        out += (col / (2 * h[:, None])) ** 2 * cn2[j]
    return out


def _messages(config: RunConfig, seq: Sequence, est: Estimates | None, frames: Frames) -> list[tuple[int, int, str, Any]]:
    """Every message as ``(stamp, order, topic, object)``; order: odometry, tf, truth, landmarks, estimates."""
    from reference.keyframes import control_increments, dead_reckoning

    ot = out_msgs.types(DEFAULT_DISTRO)  # the live ROS 2 output's builders (docs/ros2.md): the same messages

    inc = control_increments(seq)
    odom = dead_reckoning(seq.initial_pose, inc)  # (N + 1, 3)
    stamps = np.concatenate(([seq.start_stamp_ns], seq.control_stamps_ns)).astype(np.int64)
    dts = np.diff(stamps).astype(np.float64) * 1e-9
    if np.any(dts <= 0):
        k = int(np.flatnonzero(dts <= 0)[0])
        raise ValueError(f"control {k} has the stamp of the one before; expected increasing control stamps for Odometry messages")
    var = increment_variances(seq, inc)
    out: list[tuple[int, int, str, Any]] = []
    for k, t in enumerate(stamps.tolist()):
        twist = inc[k - 1] / dts[k - 1] if k else np.zeros(3)
        tvar = var[k - 1] / dts[k - 1] ** 2 if k else None
        out.append((t, 0, "/odom", rm.odometry(t, odom[k], twist, tvar, frame_id=frames.odom, child_frame_id=frames.base)))
        out.append((t, 1, "/tf", out_msgs.tf_msg(ot, t, frames.odom, frames.base, odom[k])))
    if seq.truth_stamps_ns is not None and seq.truth_poses is not None:
        for t, p in zip(seq.truth_stamps_ns.tolist(), seq.truth_poses):
            out.append((t, 2, "/truth", rm.pose_stamped(t, p, frames.map)))
    for e, t in enumerate(seq.epoch_stamps_ns.tolist()):
        z, ids = seq.epoch(e)
        out.append((t, 3, "/landmarks", rm.range_bearing_array(
            t, z, ids if seq.has_ids else None, seq.sigma_range_m, seq.sigma_bearing_rad, frame_id=frames.base)))
    if est is None:
        return out
    ctrl_idx = np.searchsorted(seq.control_stamps_ns, est.epoch_stamps_ns, side="right")  # controls before each
    for e, t in enumerate(est.epoch_stamps_ns.tolist()):
        mean = est.epoch_means[e]
        if not np.all(np.isfinite(mean)):
            continue
        cov = est.epoch_covs[e]
        out.append((t, 4, "/slam/pose", out_msgs.pose_with_covariance(
            ot, t, frames.map, *mean, cov if np.all(np.isfinite(cov)) else None)))
        map_to_odom = out_msgs.compose(mean, out_msgs.inverse(odom[min(int(ctrl_idx[e]), odom.shape[0] - 1)]))
        out.append((t, 5, "/tf", out_msgs.tf_msg(ot, t, frames.map, frames.odom, map_to_odom)))
    end = int(max(stamps[-1], seq.epoch_stamps_ns[-1] if seq.n_epochs else stamps[-1]))
    ok = np.all(np.isfinite(est.control_means), axis=1)
    if np.any(ok):
        out.append((end, 6, "/slam/path", out_msgs.path_msg(
            ot, end, frames.map, est.control_means[ok], est.control_stamps_ns[ok].tolist())))
    lms = [_Landmark(int(i), float(x), float(y), c.reshape(4).tolist())
           for i, (x, y), c in zip(est.landmark_ids, est.landmarks, est.landmark_covs)]
    out.append((end, 7, "/slam/landmarks", out_msgs.markers_msg(ot, end, frames.map, lms)))
    return out


@dataclass(frozen=True)
class _Landmark:
    id: int
    x: float
    y: float
    covariance: list[float]  # 2x2 row-major


TOPIC_TYPES: dict[str, str] = {
    "/odom": ODOMETRY,
    "/tf": TF_MESSAGE,
    "/truth": POSE_STAMPED,
    "/landmarks": RANGE_BEARING_ARRAY,
    "/slam/pose": POSE_WITH_COVARIANCE_STAMPED,
    "/slam/path": PATH,
    "/slam/landmarks": MARKER_ARRAY,
}


def _true_map_json(seq: Sequence) -> str | None:
    if seq.true_landmarks is None or seq.true_landmark_ids is None:
        return None
    lms = [TrueLandmark(id=int(i), x=float(x), y=float(y)) for i, (x, y) in zip(seq.true_landmark_ids, seq.true_landmarks)]
    return TrueMap(stamp_ns=seq.start_stamp_ns, landmarks=lms).model_dump_json()


def write_bag(
    dest: str | Path,
    config: RunConfig,
    seq: Sequence,
    estimates: Estimates | None = None,
    *,
    storage: str = "mcap",
    frames: Frames | None = None,
) -> dict[str, int]:
    """Write the bag folder ``dest`` (which must not exist; complete or absent); messages per topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    out = Path(dest)
    if out.exists():
        raise FileExistsError(f"{out}: already exists; expected a new folder for the bag")
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}.get(storage)
    if plugin is None:
        raise ValueError(f"storage {storage!r}: expected 'mcap' or 'sqlite3'")
    items = _messages(config, seq, estimates, frames or Frames())
    items.sort(key=lambda it: (it[0], it[1]))
    ts = typestore()
    parent = out.parent if str(out.parent) else Path(".")
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=parent))
    counts: dict[str, int] = {}
    try:
        tmp = work / out.name
        with Writer(tmp, version=9, storage_plugin=plugin) as w:
            w.set_custom_data(CUSTOM_KEY, config.model_dump_json())
            true_map = _true_map_json(seq)
            if true_map is not None:
                w.set_custom_data(TRUE_MAP_KEY, true_map)
            conns = {}
            for _, _, topic, _ in items:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, TOPIC_TYPES[topic], typestore=ts)
            for stamp, _, topic, msg in items:
                w.write(conns[topic], stamp, serialize(msg, TOPIC_TYPES[topic]))
                counts[topic] = counts.get(topic, 0) + 1
        tmp.rename(out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    log.info("wrote %s: %s", out, counts)
    return counts
