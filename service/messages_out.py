"""Output messages of the live service: Zenoh ``sofastslam/slam/<id>/...``, REST, and the
recording's ``/slam/estimate`` and ``/slam/map`` channels (docs/design.md, "Service internals";
docs/messages.md). Import them from :mod:`service.messages`.

The service builds these from its own state, so their numbers are finite but not bounded like
the inputs' (an estimate may wander beyond any input bound); their stamps come from validated
inputs.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from .messages_base import MAX_LANDMARKS_IN_MAP, Finite, Msg, NonNeg

__all__ = [
    "TrackingState",
    "PoseEstimate",
    "LandmarkEstimate",
    "MapEstimate",
    "Trajectory",
    "SessionStatus",
    "SessionState",
    "EventKind",
    "SessionEvent",
    "OUTPUT_SCHEMA_NAMES",
]

StampNs = Annotated[int, Field(ge=0, description="stamp, integer nanoseconds")]

TrackingState = Literal["tracking", "degraded", "lost"]
Cov3 = Annotated[list[Finite], Field(min_length=9, max_length=9, description="3x3 covariance, row-major")]
Cov2 = Annotated[list[Finite], Field(min_length=4, max_length=4, description="2x2 covariance, row-major")]


class PoseEstimate(Msg):
    """The weighted-mean pose after one processed input (a control or an observation epoch)."""

    robot_id: str
    stamp_ns: StampNs
    update_index: Annotated[int, Field(ge=0, description="number of inputs processed by the session so far")]
    trigger: Literal["control", "observations", "reset"]
    trigger_seq: int | None = None
    x: Finite
    y: Finite
    theta: Finite
    covariance: Cov3 | None = Field(
        default=None, description="pose covariance of the latest full estimate (at covariance_stamp_ns)"
    )
    covariance_stamp_ns: StampNs | None = None
    state: TrackingState = "tracking"
    controls_processed: Annotated[int, Field(ge=0)] = 0
    observations_processed: Annotated[int, Field(ge=0)] = 0


class LandmarkEstimate(Msg):
    """One mapped landmark of the highest-weight particle (world frame)."""

    id: int
    x: Finite
    y: Finite
    covariance: Cov2


class MapEstimate(Msg):
    """The map (highest-weight particle) with the full pose estimate at ``stamp_ns``."""

    robot_id: str
    stamp_ns: StampNs
    update_index: Annotated[int, Field(ge=0)]
    x: Finite
    y: Finite
    theta: Finite
    covariance: Cov3
    n_eff: NonNeg
    particles: Annotated[int, Field(ge=1)]
    landmarks: Annotated[list[LandmarkEstimate], Field(max_length=MAX_LANDMARKS_IN_MAP)]


class Trajectory(Msg):
    """Trajectories of a session: ``path`` is the highest-weight particle's (smoothed) path, one pose per
    observation epoch; ``mean`` is the causal weighted-mean pose after each processed input."""

    robot_id: str
    path_stamps_ns: list[StampNs]
    path: list[tuple[Finite, Finite, Finite]]
    mean_stamps_ns: list[StampNs]
    mean: list[tuple[Finite, Finite, Finite]]
    mean_truncated: bool = Field(default=False, description="True when older mean poses were discarded (memory cap)")


class SessionStatus(Msg):
    """Health and counters of one robot's session."""

    robot_id: str
    estimator: str
    particles: int
    seed: int | None
    default_config: bool = Field(description="True when the robot streamed without a config")
    config_digest: str = Field(default="", description="sha256 prefix of the config as received (see service.session)")
    state: TrackingState
    state_reason: str = ""
    n_eff: NonNeg | None = None
    nis_mean: NonNeg | None = Field(default=None, description="mean NIS per innovation over the recent window")
    nis_bound_99: NonNeg | None = None
    last_control_stamp_ns: StampNs | None = None
    last_observations_stamp_ns: StampNs | None = None
    last_truth_stamp_ns: StampNs | None = None
    last_processed_stamp_ns: StampNs | None = None
    last_control_seq: int | None = Field(default=None, description="highest control seq handled (processed or dropped)")
    last_observations_seq: int | None = Field(default=None, description="highest observations seq handled")
    controls_processed: Annotated[int, Field(ge=0)] = 0
    observations_processed: Annotated[int, Field(ge=0)] = 0
    truth_received: Annotated[int, Field(ge=0)] = 0
    received: Annotated[int, Field(ge=0)] = Field(
        default=0, description="data messages routed to this session, rejected ones included (never a config)"
    )
    samples_received: Annotated[int, Field(ge=0)] = Field(
        default=0, description="samples routed to this session: a single message or a whole batch counts once "
                               "(docs/messages.md, 'Batches'; what a batching publisher waits for)"
    )
    pending: Annotated[int, Field(ge=0)] = Field(default=0, description="messages queued or in the reorder buffer")
    rejected: dict[str, int] = Field(
        default_factory=dict, description="validation failures by reason (docs/messages.md, docs/limits.md)"
    )
    dropped: dict[str, int] = Field(default_factory=dict, description="valid messages not processed, by reason")
    late: dict[str, int] = Field(default_factory=dict, description="messages older than the last processed stamp, by channel")
    seq_gaps: dict[str, int] = Field(default_factory=dict, description="missing sequence numbers, by channel")
    dt_capped: Annotated[int, Field(ge=0)] = 0
    observations_before_control: Annotated[int, Field(ge=0)] = 0
    time_jump_back: bool = Field(default=False, description="a jump back in time was seen; dropping until reset")
    time_jump_back_stamp_ns: StampNs | None = None
    age_s: NonNeg | None = Field(default=None, description="wall seconds since the last processed input")
    started_unix_s: Finite
    recording: str | None = Field(default=None, description="file name of the current recording (no directory)")
    closed: bool = False
    diverged: Annotated[int, Field(ge=0)] = Field(
        default=0, description="times the estimate went non-finite and was restored"
    )
    config_errors: Annotated[int, Field(ge=0)] = Field(
        default=0, description="configs for this robot rejected after parsing (the session kept running)"
    )
    last_config_error: str | None = Field(default=None, description="reason and text of the last config error")
    queue_bytes: Annotated[int, Field(ge=0)] = Field(default=0, description="payload bytes waiting in the input queue")
    truth_maps_received: Annotated[int, Field(ge=0)] = 0
    internal_errors: Annotated[int, Field(ge=0)] = Field(
        default=0, description="output failures (pose, map, a tap) that never undid an update; see the service log")
    crosscheck_verdict: Literal["consistent", "drifting", "diverged"] | None = Field(
        default=None, description="the live cross-check's latest verdict (None: off, or no check yet)")
    crosscheck_checks: Annotated[int, Field(ge=0)] = Field(default=0, description="cross-checks run so far")
    crosscheck_stamp_ns: StampNs | None = Field(default=None, description="stamp of the last input of the latest check")


class SessionState(Msg):
    """Answer of the ``sofastslam/slam/<id>/state`` queryable and of a session snapshot."""

    status: SessionStatus
    pose: PoseEstimate | None = None
    map: MapEstimate | None = None


EventKind = Literal[
    "session_started", "session_restarted", "config_rejected", "diverged", "recorder_restarted", "limit",
    "crosscheck_verdict", "crosscheck_behind",
]


class SessionEvent(Msg):
    """Something a user of a robot's session should know about (``sofastslam/slam/<id>/events``):
    a session started or restarted, a config was rejected (with its reason), the estimate went
    non-finite and was restored, the recording moved to a new file, a limit was hit."""

    robot_id: str
    time_unix_s: Finite = Field(description="wall time of the event, seconds since the Unix epoch")
    kind: EventKind
    reason: str = Field(default="", description="short counter key, e.g. the rejection reason")
    message: str = Field(description="what happened and what was expected, for people")
    details: dict[str, int | float | str | bool | None] = Field(default_factory=dict)


OUTPUT_SCHEMA_NAMES: dict[type[Msg], str] = {
    SessionEvent: "sofastslam.SessionEvent",
    PoseEstimate: "sofastslam.PoseEstimate",
    MapEstimate: "sofastslam.MapEstimate",
    SessionStatus: "sofastslam.SessionStatus",
    SessionState: "sofastslam.SessionState",
    Trajectory: "sofastslam.Trajectory",
}
