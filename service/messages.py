"""The message schema, defined once.

Every message that enters or leaves sofastslam is one of these pydantic models: the
MCAP log channels (``service.mcaplog``) and the Zenoh payloads (``service.ingest``)
both use them, as JSON. Each model's JSON Schema is ``Model.json_schema()``.

Units: SI and radians; stamps are integer nanoseconds. See ``docs/design.md`` for the
timing semantics (a control at ``t_k`` acts over ``(t_{k-1}, t_k]``).

Validation rejects NaN/inf, wrong shapes, negative ranges and unknown fields. Use
:func:`parse` to turn bytes into a model: it raises :class:`MessageError`, whose
``reason`` is a short counter key (``malformed_json``, ``non_finite``, ``unknown_field``,
``missing_field``, ``schema``, ``shape``) and whose text names the field and what was
expected.
"""

from __future__ import annotations

import json
import math
import re
from typing import Annotated, Any, Literal, TypeVar, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

__all__ = [
    "MessageError",
    "Bicycle",
    "Unicycle",
    "Odometry",
    "Acfr",
    "MotionModel",
    "SensorModel",
    "InputLimits",
    "RunConfig",
    "Control",
    "Observation",
    "Observations",
    "GroundTruth",
    "TrueLandmark",
    "TrueMap",
    "SCHEMA_NAMES",
    "parse",
    "control_dim",
    "software_version",
    "ROBOT_ID_PATTERN",
    "ROBOT_ID_RE",
    "is_robot_id",
    "MAX_ABS_COORD_M",
]

MAX_OBSERVATIONS_PER_MESSAGE = 1000
MAX_LANDMARKS_IN_MAP = 100_000

ROBOT_ID_PATTERN = r"[A-Za-z0-9_\-]{1,64}"
"""The one robot-id pattern (no anchors): Zenoh key, REST path, file names, ``RunConfig.robot_id``."""
ROBOT_ID_RE = re.compile(ROBOT_ID_PATTERN)
MAX_ABS_COORD_M = 1e8
"""Bound on the absolute value of any input coordinate [m]: initial pose, truth, true map, reset pose."""


def is_robot_id(text: object) -> bool:
    """True when ``text`` is a str that matches :data:`ROBOT_ID_PATTERN` as a whole (``re.fullmatch``)."""
    return isinstance(text, str) and ROBOT_ID_RE.fullmatch(text) is not None


def software_version() -> str:
    """The installed sofastslam version (``0+unknown`` when not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sofastslam")
    except PackageNotFoundError:
        return "0+unknown"


class MessageError(ValueError):
    """A message failed validation. ``reason`` is a short key for counters."""

    def __init__(self, message: str, reason: str = "schema") -> None:
        super().__init__(message)
        self.reason = reason


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    def to_json(self) -> bytes:
        """Compact JSON bytes (the wire and log form)."""
        return self.model_dump_json().encode()

    @classmethod
    def from_json(cls, data: bytes | str):  # noqa: ANN206 - returns cls
        """Parse and validate; raises :class:`MessageError`."""
        return parse(cls, data)

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """The JSON Schema (draft 2020-12) of this message."""
        schema = cls.model_json_schema()
        schema.setdefault("$schema", "https://json-schema.org/draft/2020-12/schema")
        schema.setdefault("title", cls.__name__)
        return schema


Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
StampNs = Annotated[int, Field(ge=0, description="stamp, integer nanoseconds")]
Seq = Annotated[int, Field(ge=0, description="sequence number per channel and source")]


class Bicycle(_Msg):
    """Kinematic bicycle of Bailey's simulator: u = (V [m/s], G steer [rad])."""

    name: Literal["bicycle"] = "bicycle"
    wheelbase_m: Positive = 4.0


class Unicycle(_Msg):
    """Unicycle: u = (v [m/s], omega [rad/s]), midpoint integration."""

    name: Literal["unicycle"] = "unicycle"


class Odometry(_Msg):
    """Body-frame increments: u = (dx [m], dy [m], dtheta [rad]) per control."""

    name: Literal["odometry"] = "odometry"


class Acfr(_Msg):
    """ACFR Victoria Park utility vehicle (``estimators.models.acfr``): u = (v [m/s] rear-left wheel
    encoder speed, steer [rad] front-wheel angle). The estimated pose is the **laser's** (its position,
    the vehicle heading). Defaults: ACFR ``info.txt`` (Victoria Park README)."""

    name: Literal["acfr"] = "acfr"
    wheelbase_m: Positive = Field(default=2.83, description="L: rear axle to front axle")
    encoder_offset_m: NonNeg = Field(default=0.76, description="H: rear-axle centre to the encoder wheel, sideways")
    laser_forward_m: Finite = Field(default=0.95, description="a: laser ahead of the front axle")
    laser_lateral_m: Finite = Field(default=0.50, description="b: laser lateral offset")


MotionModel = Annotated[Union[Bicycle, Unicycle, Odometry, Acfr], Field(discriminator="name")]

_CONTROL_DIMS = {"bicycle": 2, "unicycle": 2, "odometry": 3, "acfr": 2}


def control_dim(model_name: str) -> int:
    """Number of control components of a motion model."""
    try:
        return _CONTROL_DIMS[model_name]
    except KeyError:
        raise MessageError(f"unknown motion model {model_name!r}; expected one of {sorted(_CONTROL_DIMS)}") from None


class SensorModel(_Msg):
    """Range-bearing sensor: noise std, maximum range and field of view (centred forward)."""

    sigma_range_m: Positive = 0.1
    sigma_bearing_rad: Positive = math.radians(1.0)
    max_range_m: Positive = 30.0
    fov_rad: Annotated[float, Field(gt=0.0, le=2 * math.pi, allow_inf_nan=False)] = math.pi


class InputLimits(_Msg):
    """Per-run model limits on the input values, checked by the live session (reason ``out_of_range``)."""

    max_abs_control: Annotated[float, Field(gt=0.0, le=1e9, allow_inf_nan=False)] = Field(
        default=1e3, description="bound on each |u_i| of a control, in the control's units"
    )
    max_range_m: Annotated[float, Field(gt=0.0, le=1e9, allow_inf_nan=False)] = Field(
        default=1e4, description="bound on an observation's range [m]"
    )


class RunConfig(_Msg):
    """Configuration of one robot's run: models, noise, and provenance (seed, version)."""

    robot_id: Annotated[str, Field(pattern=f"^{ROBOT_ID_PATTERN}$")] = "robot"
    motion_model: MotionModel = Field(default_factory=Bicycle)
    control_noise: Annotated[list[NonNeg], Field(min_length=1, max_length=6)] = Field(
        default_factory=lambda: [0.3, math.radians(3.0)],
        description="std of each control component, in the control's units",
    )
    sensor: SensorModel = Field(default_factory=SensorModel)
    observations_have_ids: bool = True
    start_stamp_ns: StampNs = 0
    initial_pose: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    estimator: Literal["sofastslam", "fastslam1", "fastslam2", "ufastslam"] = "sofastslam"
    particles: Annotated[int, Field(ge=1, le=100_000)] = 100
    seed: int | None = None
    software_version: str = Field(default_factory=software_version)
    source: str = ""
    limits: InputLimits = Field(default_factory=InputLimits)

    @model_validator(mode="after")
    def _noise_matches_model(self) -> "RunConfig":
        k = _CONTROL_DIMS[self.motion_model.name]
        if len(self.control_noise) != k:
            raise ValueError(
                f"control_noise: expected {k} values for motion model {self.motion_model.name!r}, "
                f"got {len(self.control_noise)}"
            )
        return self


class Control(_Msg):
    """One control, acting over the interval that ends at ``stamp_ns``."""

    stamp_ns: StampNs
    seq: Seq
    u: Annotated[list[Finite], Field(min_length=1, max_length=6)]

    def check_against(self, config: RunConfig) -> None:
        """Raise :class:`MessageError` (reason ``shape``) if ``u`` does not fit the config's model."""
        k = _CONTROL_DIMS[config.motion_model.name]
        if len(self.u) != k:
            raise MessageError(
                f"Control.u: expected {k} values for motion model {config.motion_model.name!r}, got {len(self.u)}",
                reason="shape",
            )


class Observation(_Msg):
    """One range-bearing detection; ``landmark_id`` is None when association is unknown."""

    range_m: NonNeg
    bearing_rad: Annotated[float, Field(ge=-2 * math.pi, le=2 * math.pi, allow_inf_nan=False)]
    landmark_id: Annotated[int, Field(ge=0)] | None = None


class Observations(_Msg):
    """All detections of one sensor epoch."""

    stamp_ns: StampNs
    seq: Seq
    observations: Annotated[list[Observation], Field(max_length=MAX_OBSERVATIONS_PER_MESSAGE)]


class GroundTruth(_Msg):
    """True pose at ``stamp_ns``; ``theta`` is None for position-only truth (e.g. GPS)."""

    stamp_ns: StampNs
    seq: Seq
    x: Finite
    y: Finite
    theta: Finite | None = None
    observed_landmark_ids: Annotated[list[Annotated[int, Field(ge=0)]], Field(max_length=MAX_OBSERVATIONS_PER_MESSAGE)] | None = Field(
        default=None,
        description="true ids of the landmarks in the Observations with the same stamp, in their order",
    )


class TrueLandmark(_Msg):
    id: Annotated[int, Field(ge=0)]
    x: Finite
    y: Finite


class TrueMap(_Msg):
    """The true landmark map, sent once."""

    stamp_ns: StampNs
    landmarks: Annotated[list[TrueLandmark], Field(max_length=MAX_LANDMARKS_IN_MAP)]


SCHEMA_NAMES: dict[type[_Msg], str] = {
    RunConfig: "sofastslam.RunConfig",
    Control: "sofastslam.Control",
    Observations: "sofastslam.Observations",
    GroundTruth: "sofastslam.GroundTruth",
    TrueMap: "sofastslam.TrueMap",
}

_REASONS = {
    "json_invalid": "malformed_json",
    "json_type": "malformed_json",
    "finite_number": "non_finite",
    "extra_forbidden": "unknown_field",
    "missing": "missing_field",
    "too_short": "shape",
    "too_long": "shape",
}

M = TypeVar("M", bound=_Msg)


def parse(model: type[M], data: bytes | bytearray | str) -> M:
    """Validate JSON ``data`` as ``model``.

    Raises :class:`MessageError` naming the first failing field and what was expected.
    """
    try:
        return model.model_validate_json(data)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        first = errors[0]
        loc = ".".join(str(p) for p in first.get("loc", ()))
        where = f"{model.__name__}.{loc}" if loc else model.__name__
        reason = _REASONS.get(first.get("type", ""), "schema")
        got = first.get("input")
        got_txt = ""
        if reason != "malformed_json" and not isinstance(got, (dict, list)):
            got_txt = f" (got {got!r})"
        more = f" (+{len(errors) - 1} more errors)" if len(errors) > 1 else ""
        raise MessageError(f"{where}: {first.get('msg')}{got_txt}{more}", reason=reason) from None
    except (ValueError, TypeError) as exc:  # e.g. undecodable bytes
        raise MessageError(f"{model.__name__}: expected UTF-8 JSON object: {exc}", reason="malformed_json") from None


def schema_bytes(model: type[_Msg]) -> bytes:
    """The model's JSON Schema as bytes, for MCAP schema records."""
    return json.dumps(model.json_schema(), sort_keys=True).encode()


# ---------------------------------------------------------------------------------------
# Output messages of the live service (Zenoh ``sofastslam/slam/<id>/...``, REST, the
# recording's ``/slam/estimate`` and ``/slam/map`` channels). See docs/design.md,
# "Service internals".
# ---------------------------------------------------------------------------------------

TrackingState = Literal["tracking", "degraded", "lost"]
Cov3 = Annotated[list[Finite], Field(min_length=9, max_length=9, description="3x3 covariance, row-major")]
Cov2 = Annotated[list[Finite], Field(min_length=4, max_length=4, description="2x2 covariance, row-major")]


class PoseEstimate(_Msg):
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


class LandmarkEstimate(_Msg):
    """One mapped landmark of the highest-weight particle (world frame)."""

    id: int
    x: Finite
    y: Finite
    covariance: Cov2


class MapEstimate(_Msg):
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


class Trajectory(_Msg):
    """Trajectories of a session: ``path`` is the highest-weight particle's (smoothed) path, one pose per
    observation epoch; ``mean`` is the causal weighted-mean pose after each processed input."""

    robot_id: str
    path_stamps_ns: list[StampNs]
    path: list[tuple[Finite, Finite, Finite]]
    mean_stamps_ns: list[StampNs]
    mean: list[tuple[Finite, Finite, Finite]]
    mean_truncated: bool = Field(default=False, description="True when older mean poses were discarded (memory cap)")


class SessionStatus(_Msg):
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
    pending: Annotated[int, Field(ge=0)] = Field(default=0, description="messages queued or in the reorder buffer")
    rejected: dict[str, int] = Field(default_factory=dict, description="validation failures by reason")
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


class SessionState(_Msg):
    """Answer of the ``sofastslam/slam/<id>/state`` queryable and of a session snapshot."""

    status: SessionStatus
    pose: PoseEstimate | None = None
    map: MapEstimate | None = None


EventKind = Literal[
    "session_started", "session_restarted", "config_rejected", "diverged", "recorder_restarted", "limit"
]


class SessionEvent(_Msg):
    """Something a user of a robot's session should know about (``sofastslam/slam/<id>/events``):
    a session started or restarted, a config was rejected (with its reason), the estimate went
    non-finite and was restored, the recording moved to a new file, a limit was hit."""

    robot_id: str
    time_unix_s: Finite = Field(description="wall time of the event, seconds since the Unix epoch")
    kind: EventKind
    reason: str = Field(default="", description="short counter key, e.g. the rejection reason")
    message: str = Field(description="what happened and what was expected, for people")
    details: dict[str, int | float | str | bool | None] = Field(default_factory=dict)


SCHEMA_NAMES.update(
    {
        SessionEvent: "sofastslam.SessionEvent",
        PoseEstimate: "sofastslam.PoseEstimate",
        MapEstimate: "sofastslam.MapEstimate",
        SessionStatus: "sofastslam.SessionStatus",
        SessionState: "sofastslam.SessionState",
        Trajectory: "sofastslam.Trajectory",
    }
)
__all__ += [
    "TrackingState",
    "PoseEstimate",
    "LandmarkEstimate",
    "MapEstimate",
    "Trajectory",
    "SessionStatus",
    "SessionState",
    "EventKind",
    "SessionEvent",
]
