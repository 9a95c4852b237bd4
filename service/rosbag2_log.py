"""A ROS 2 bag's mapped topics to a sofastslam run (:class:`RunConfig` + :class:`Sequence`); docs/rosbag2.md.

:class:`BagAssembler` is fed the bag's connections (:meth:`BagAssembler.connection`, which checks
types and hashes) and then its raw CDR messages (:meth:`BagAssembler.add`), in any order, from
any reader: rosbags' for bag folders and sqlite3 files (``clients/importers/rosbag2.py``), the
bounded, CRC-checking MCAP pass for uploads (``service/rosbag2_upload.py``).
:meth:`BagAssembler.finish` builds the run:

- odometry (``nav_msgs/msg/Odometry``): sorted by ``header.stamp``; control k is the body-frame
  increment ``p_{k-1}^-1 * p_k`` (the ``odometry`` motion model) at message k's stamp; the run
  starts at the first message (``start_stamp_ns``), messages whose stamp does not follow the
  previous one are skipped and counted;
- control noise: the option, else the bag's sofastslam run config (an exported bag), else per
  component the median over messages of the twist's std times the time since the previous message;
- landmarks (``sofastslam_msgs/msg/RangeBearingArray``): one epoch per stamp (equal stamps merged);
  ids kept when every observation has one; sensor sigmas from the option, else the run config,
  else the median std of the messages' covariances; epochs before the first odometry are skipped;
- truth (``nav_msgs/msg/Odometry`` or ``geometry_msgs/msg/PoseStamped``): x, y, yaw per stamp.
"""

from __future__ import annotations

import json
import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from estimators.sequence import Sequence

from .mcaplog import sequence_fields
from .messages import MAX_RANGE_M, MessageError, Odometry, RunConfig, SensorModel, TrueMap
from .rosbag2_decode import (
    ODOMETRY,
    ROLE_TYPES,
    BagError,
    check_connection,
    deserialize,
    odometry_pose,
    pose_stamped,
    range_bearing,
)
from .rosbag2_store import ObservationStore, PoseTrack

__all__ = ["BagTopics", "BagOptions", "BagConversion", "BagAssembler", "CUSTOM_KEY", "TRUE_MAP_KEY", "custom_data_from_yaml", "odometry_increments"]

log = logging.getLogger(__name__)

#: rosbag2 ``custom_data`` keys of a bag written by ``sofastslam export --rosbag2``: its run config and true map
CUSTOM_KEY = "sofastslam.run_config"
TRUE_MAP_KEY = "sofastslam.true_map"


@dataclass(frozen=True)
class BagTopics:
    """Which topic plays which role (docs/rosbag2.md); ``truth`` is optional, and with
    ``truth_optional`` a bag without that topic is read without truth."""

    odom: str = "/odom"
    landmarks: str = "/landmarks"
    truth: str | None = None
    truth_optional: bool = False

    def roles(self) -> dict[str, str]:
        out = {self.odom: "odom", self.landmarks: "landmarks"}
        if self.truth:
            out[self.truth] = "truth"
        if len(out) != (3 if self.truth else 2):
            raise BagError(f"topics {self}: expected a different topic for each role")
        return out


@dataclass(frozen=True)
class BagOptions:
    """What a bag may not say (or what to say instead); None: from the bag."""

    robot_id: str | None = None
    control_noise: tuple[float, float, float] | None = None
    sigma_range_m: float | None = None
    sigma_bearing_rad: float | None = None
    max_range_m: float | None = None
    fov_rad: float | None = None
    initial_pose: Literal["odom", "truth"] | tuple[float, float, float] = "odom"
    stamps: Literal["header", "log"] = "header"
    name: str = "bag"  # for the log's source and messages


@dataclass
class BagConversion:
    """The run, with an account of the bag (the same shape as the dataset importers' result)."""

    config: RunConfig
    sequence: Sequence
    read: dict[str, int] = field(default_factory=dict)
    skipped: Counter[str] = field(default_factory=Counter)
    notes: list[str] = field(default_factory=list)


def custom_data_from_yaml(text: str) -> dict[str, str]:
    """``custom_data`` of a rosbag2 ``metadata.yaml`` text (the MCAP ``rosbag2`` metadata record holds one)."""
    from ruamel.yaml import YAML

    try:
        doc = YAML(typ="safe").load(text)
        info = doc.get("rosbag2_bagfile_information", doc) if isinstance(doc, dict) else {}
        custom = info.get("custom_data") or {}
    except Exception as exc:  # ruamel raises many kinds
        raise BagError(f"the bag's rosbag2 metadata is not YAML ({exc}); expected rosbag2 metadata") from None
    return {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}


def odometry_increments(poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """Body-frame increments ``p_{k-1}^-1 * p_k`` of consecutive poses ``(N + 1, 3)`` -> ``(N, 3)``."""
    d = np.diff(poses[:, :2], axis=0)
    th = poses[:-1, 2]
    c, s = np.cos(th), np.sin(th)
    out = np.empty((poses.shape[0] - 1, 3))
    out[:, 0] = c * d[:, 0] + s * d[:, 1]
    out[:, 1] = -s * d[:, 0] + c * d[:, 1]
    dth = poses[1:, 2] - th
    out[:, 2] = np.arctan2(np.sin(dth), np.cos(dth))
    return out


class BagAssembler:
    """Collects the mapped topics of one bag; :meth:`finish` makes the run. ``label`` names the bag in errors."""

    def __init__(
        self,
        topics: BagTopics,
        label: str,
        *,
        stamps: Literal["header", "log"] = "header",
        mapping_hint: str = "--odom/--landmarks/--truth",
    ) -> None:
        self.topics = topics
        self.label = label
        self.mapping_hint = mapping_hint  # how the user maps topics, named in the missing-topic error
        self.stamps = stamps
        self._roles = topics.roles()
        self._types: dict[str, str] = {}
        self._seen: Counter[str] = Counter()
        self.other_topics: set[str] = set()
        self.other_messages = 0
        self.odom = PoseTrack()
        self.truth = PoseTrack()
        self.obs = ObservationStore()

    def connection(self, topic: str, msgtype: str, **kwargs: Any) -> bool:
        """Register one connection; checks it when the topic is mapped (:func:`check_connection` keywords)."""
        role = self._roles.get(topic)
        if role is None:
            self.other_topics.add(topic)
            return False
        if role == "truth" and self.topics.truth_optional and msgtype not in ROLE_TYPES["truth"]:
            self.other_topics.add(topic)  # a default truth topic of another type: not the truth
            return False
        known = self._types.get(topic)
        if known is not None and known != msgtype:
            raise BagError(f"{self.label}: topic {topic} carries both {known} and {msgtype}; expected one type per topic")
        check_connection(role, topic, msgtype, **kwargs)
        self._types[topic] = msgtype
        return True

    def add(self, topic: str, log_time_ns: int, data: bytes | memoryview) -> None:
        """Decode one message of a connection registered before (other topics are counted and ignored)."""
        role = self._roles.get(topic)
        if role is None or topic not in self._types:
            self.other_messages += 1
            return
        self._seen[topic] += 1
        where = f"{self.label}: message {self._seen[topic]} on {topic}"
        msgtype = self._types[topic]
        msg = deserialize(data, msgtype, where)
        if role == "landmarks":
            self.obs.add(range_bearing(msg, where), log_time_ns if self.stamps == "log" else None)
            return
        unknown_ok = role == "truth"
        if msgtype == ODOMETRY:
            pose = odometry_pose(msg, where, unknown_heading_ok=unknown_ok)
        else:
            pose = pose_stamped(msg, where, unknown_heading_ok=unknown_ok)
        (self.odom if role == "odom" else self.truth).add(pose, log_time_ns if self.stamps == "log" else None)

    # -- the run --------------------------------------------------------------------------------
    def _require_topics(self) -> None:
        for topic, role in self._roles.items():
            if role != "truth" and topic not in self._types:
                found = sorted(self.other_topics | set(self._types))
                raise BagError(
                    f"{self.label}: no topic {topic}; expected {role} on it (topics in the bag: {', '.join(found) or 'none'}; "
                    f"map them with {self.mapping_hint})"
                )
        if self.topics.truth and self.topics.truth not in self._types and not self.topics.truth_optional:
            raise BagError(f"{self.label}: no topic {self.topics.truth}; expected the truth on it")

    def finish(self, options: BagOptions, custom: dict[str, str] | None = None) -> BagConversion:
        """The run; raises :class:`BagError` naming what is missing."""
        self._require_topics()
        skipped: Counter[str] = Counter()
        notes: list[str] = []
        prior = _prior_config(custom or {}, self.label)
        true_ids, true_xy = _true_map(custom or {}, self.label)
        stamps, poses, tvar = self.odom.sorted()
        if stamps.size:
            # a message whose stamp does not follow the last one kept (the stamps are sorted: repeats)
            fresh = np.concatenate(([True], np.diff(stamps) > 0))
            skipped["odometry messages not after the previous one (stamp)"] += int(np.count_nonzero(~fresh))
            stamps, poses, tvar = stamps[fresh], poses[fresh], tvar[fresh]
        if stamps.size < 2:
            raise BagError(
                f"{self.label}: {stamps.size} usable {ODOMETRY} messages on {self.topics.odom}; expected at least 2 (one control)"
            )
        controls = odometry_increments(poses)
        start = int(stamps[0])
        noise = self._control_noise(options, prior, tvar, stamps, notes)

        ep = self.obs.epochs(start)
        skipped["landmark messages before the first odometry message"] += ep.early
        if ep.merged:
            notes.append(f"{ep.merged} landmark messages shared a stamp with the one before; merged into its epoch")
        z, ids = ep.z, ep.ids
        has_ids = bool(ids.size == 0 or np.all(ids >= 0))
        if prior is not None and not prior.observations_have_ids:
            has_ids = False
        if not has_ids and ids.size and np.any(ids >= 0):
            notes.append("some observations have no id; all are treated as without ids (data association by the filter)")
        sensor = self._sensor(options, prior, ep.var, z, notes)

        truth_stamps = truth_poses = None
        if len(self.truth):
            truth_stamps, truth_poses, _ = self.truth.sorted()
        initial = self._initial(options, poses, truth_stamps, truth_poses, start, notes)

        robot = options.robot_id or (prior.robot_id if prior else "rosbag2")
        source = prior.source if prior and prior.source else f"dataset:rosbag2:{options.name}"
        try:
            config = RunConfig(
                robot_id=robot,
                motion_model=Odometry(),
                control_noise=list(noise),
                sensor=sensor,
                observations_have_ids=has_ids,
                start_stamp_ns=start,
                initial_pose=initial,
                source=source,
                **({"estimator": prior.estimator, "particles": prior.particles, "seed": prior.seed} if prior else {}),
            )
        except (MessageError, ValueError) as exc:
            raise BagError(f"{self.label}: the run config built from the bag is invalid: {exc}") from None
        seq = Sequence(
            **sequence_fields(config),
            control_stamps_ns=stamps[1:],
            controls=controls,
            epoch_stamps_ns=ep.stamps,
            obs_offsets=ep.offsets,
            obs_z=z,
            obs_ids=ids if has_ids else np.full(ids.shape, -1, dtype=np.int64),
            truth_stamps_ns=truth_stamps,
            truth_poses=truth_poses,
            true_landmark_ids=true_ids,
            true_landmarks=true_xy,
        )
        read = {f"{self.topics.odom} ({ODOMETRY})": len(self.odom), f"{self.topics.landmarks} (RangeBearingArray)": len(self.obs)}
        if self.topics.truth in self._types:
            read[f"{self.topics.truth} ({self._types[self.topics.truth]})"] = len(self.truth)
        if self.other_messages:
            read["messages on other topics (ignored)"] = self.other_messages
        return BagConversion(config, seq, read, Counter({k: v for k, v in skipped.items() if v}), notes)

    def _control_noise(
        self, options: BagOptions, prior: RunConfig | None, tvar: NDArray[np.float64], stamps: NDArray[np.int64], notes: list[str]
    ) -> tuple[float, float, float]:
        if options.control_noise is not None:
            return tuple(float(v) for v in options.control_noise)  # type: ignore[return-value]
        if prior is not None and prior.motion_model.name == "odometry" and len(prior.control_noise) == 3:
            return tuple(float(v) for v in prior.control_noise)  # type: ignore[return-value]
        dt = np.diff(stamps).astype(np.float64) * 1e-9
        known = np.all(np.isfinite(tvar[1:]), axis=1)
        rows = np.sqrt(tvar[1:][known]) * dt[known, None]
        if not rows.shape[0]:
            raise BagError(
                f"{self.label}: the {ODOMETRY} messages on {self.topics.odom} have no twist covariance; "
                "expected --control-noise DX,DY,DTH (std per control: m, m, rad)"
            )
        noise = tuple(float(v) for v in np.median(rows, axis=0))
        notes.append(
            "control noise from the twist covariance (std x time since the previous message, median): "
            f"dx {noise[0]:.4g} m, dy {noise[1]:.4g} m, dtheta {math.degrees(noise[2]):.4g} deg per control"
        )
        return noise  # type: ignore[return-value]

    def _sensor(
        self, options: BagOptions, prior: RunConfig | None, var: NDArray[np.float64], z: NDArray[np.float64], notes: list[str]
    ) -> SensorModel:
        base = prior.sensor if prior is not None else None
        known = np.all(np.isfinite(var), axis=1)
        med = None
        if np.any(known):
            d = np.sqrt(var[known])
            med = (float(np.median(d[:, 0])), float(np.median(d[:, 1])))

        def pick(given: float | None, from_prior: float | None, from_msgs: float | None, flag: str, what: str) -> float:
            for v in (given, from_prior, from_msgs):
                if v is not None:
                    return float(v)
            raise BagError(
                f"{self.label}: the RangeBearingArray messages on {self.topics.landmarks} have no covariances; "
                f"expected {flag} ({what})"
            )

        sr = pick(options.sigma_range_m, base.sigma_range_m if base else None, med[0] if med else None, "--sigma-range", "m")
        sb = pick(options.sigma_bearing_rad, base.sigma_bearing_rad if base else None, med[1] if med else None, "--sigma-bearing", "rad")
        if options.sigma_range_m is None and base is None and med is not None:
            notes.append(f"sensor sigmas from the messages' covariances (median std): {sr:g} m, {sb:g} rad")
        max_range = options.max_range_m or (base.max_range_m if base else None)
        if max_range is None:
            max_range = min(max(1.0, float(math.ceil(z[:, 0].max())) if z.size else 1.0), MAX_RANGE_M)
            notes.append(f"max range {max_range:g} m (the farthest observation, rounded up; --max-range to set it)")
        fov = options.fov_rad or (base.fov_rad if base else 2 * math.pi)
        try:
            return SensorModel(sigma_range_m=sr, sigma_bearing_rad=sb, max_range_m=max_range, fov_rad=fov)
        except (MessageError, ValueError) as exc:
            raise BagError(f"{self.label}: sensor model from the bag is invalid: {exc}") from None

    def _initial(
        self,
        options: BagOptions,
        poses: NDArray[np.float64],
        truth_stamps: NDArray[np.int64] | None,
        truth_poses: NDArray[np.float64] | None,
        start: int,
        notes: list[str],
    ) -> tuple[float, float, float]:
        if isinstance(options.initial_pose, tuple):
            return tuple(float(v) for v in options.initial_pose)  # type: ignore[return-value]
        if options.initial_pose == "truth":
            if truth_stamps is None or truth_poses is None:
                raise BagError(f"{self.label}: --initial-pose truth needs a truth topic; expected --truth TOPIC")
            i = int(np.argmin(np.abs(truth_stamps - start)))
            notes.append(f"initial pose: the truth at {(int(truth_stamps[i]) - start) * 1e-9:+.3f} s from the start")
            return tuple(float(v) for v in truth_poses[i])  # type: ignore[return-value]
        return tuple(float(v) for v in poses[0])  # type: ignore[return-value]


def _prior_config(custom: dict[str, str], label: str) -> RunConfig | None:
    text = custom.get(CUSTOM_KEY)
    if text is None:
        return None
    try:
        return RunConfig.from_json(text)
    except (MessageError, ValueError, json.JSONDecodeError) as exc:
        raise BagError(f"{label}: custom data {CUSTOM_KEY} is not a valid sofastslam RunConfig ({exc})") from None


def _true_map(custom: dict[str, str], label: str) -> tuple[NDArray[np.int64] | None, NDArray[np.float64] | None]:
    text = custom.get(TRUE_MAP_KEY)
    if text is None:
        return None, None
    try:
        tm = TrueMap.from_json(text)
    except (MessageError, ValueError) as exc:
        raise BagError(f"{label}: custom data {TRUE_MAP_KEY} is not a valid sofastslam TrueMap ({exc})") from None
    if not tm.landmarks:
        return None, None
    ids = np.array([m.id for m in tm.landmarks], dtype=np.int64)
    return ids, np.array([[m.x, m.y] for m in tm.landmarks], dtype=np.float64)
